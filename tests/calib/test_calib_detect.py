"""Marker-disc detection, sub-pixel centres and matching without clicks."""

from __future__ import annotations

import numpy as np
import pytest

from fluo_calib.detect import detect_discs, match_to_markers, nearest_disc, refine_centre
from fluo_calib.pnp import solve_pnp
from fluo_calib.synthetic import box_markers, camera, render_beads
from fluo_common.camera import project_points

CENTRE_TOL_PX = 0.3


@pytest.fixture(scope="module")
def box_scene():
    intr, T = camera()
    m = box_markers(T, depth_mm=300.0, n=12, seed=1)
    P = np.array(list(m.values()))
    img = render_beads(P, intr, T, seed=1)
    return intr, T, m, P, img


def test_detects_every_bead_with_subpixel_centres(box_scene):
    intr, T, _m, P, img = box_scene
    uv = project_points(P, intr, T)
    d = detect_discs(img, min_radius_px=8, max_radius_px=40)
    assert len(d) == len(P)
    err = [np.min(np.linalg.norm(d.centres_px - q, axis=1)) for q in uv]
    assert max(err) < CENTRE_TOL_PX
    assert np.all(d.contrast < 0)  # dark beads
    assert len(detect_discs(img, min_radius_px=8, max_radius_px=40, polarity="bright")) == 0


def test_bright_polarity_and_roi():
    intr, T = camera(width_px=256, height_px=256)
    P = T.inverse().apply(np.array([[0.0, 800.0, 0.0], [12.0, 800.0, 6.0]]))
    img = render_beads(P, intr, T, contrast=+1200.0, bead_diameter_mm=7.0)
    d = detect_discs(img, min_radius_px=8, max_radius_px=40, polarity="bright")
    assert len(d) == 2 and np.all(d.contrast > 0)
    uv = project_points(P, intr, T)
    roi = (int(uv[0, 0]) - 30, int(uv[0, 1]) - 30, int(uv[0, 0]) + 30, int(uv[0, 1]) + 30)
    d1 = detect_discs(img, min_radius_px=8, max_radius_px=40, roi=roi)
    assert len(d1) == 1 and np.linalg.norm(d1.centres_px[0] - uv[0]) < CENTRE_TOL_PX
    assert nearest_disc(d1, uv[0], gate_px=2.0) == 0 and nearest_disc(d1, uv[1], gate_px=2.0) is None
    with pytest.raises(ValueError, match="polarity"):
        detect_discs(img, polarity="grey")


def test_refine_centre_beats_integer_start(box_scene):
    intr, T, _m, P, img = box_scene
    uv = project_points(P, intr, T)[0]
    c, k = refine_centre(img, [*np.round(uv), 1.0, -1.0], 20.0)
    assert np.linalg.norm(c - uv) < CENTRE_TOL_PX and k < 0


def test_auto_matching_gives_the_annotation_pose(box_scene):
    intr, T, m, P, img = box_scene
    d = detect_discs(img, min_radius_px=8, max_radius_px=40)
    # nominal SID 3 % long: matching must still work with the wrong focal length
    nominal = intr.with_sid(sid_mm=1339.0, pixel_spacing_mm=0.3)
    res = match_to_markers(m, d, nominal, gate_px=12.0)
    assert res.ok and res.n_matched == len(m) and not res.ambiguous
    uv = dict(zip(m, project_points(P, intr, T), strict=True))
    assert all(np.linalg.norm(res.pairs[k] - uv[k]) < CENTRE_TOL_PX for k in m)
    labels = list(res.pairs)
    auto = solve_pnp(np.array([m[k] for k in labels]), np.array([res.pairs[k] for k in labels]), intr)
    pos = np.linalg.norm(auto.T_cam_from_mocap.inverse().t_mm - T.inverse().t_mm)
    assert pos < 1.0 and auto.T_cam_from_mocap.distance_to(T)[1] < 0.2


def test_matching_with_a_missing_and_a_spurious_detection(box_scene):
    intr, _T, m, _P, img = box_scene
    d = detect_discs(img, min_radius_px=8, max_radius_px=40)
    det = np.vstack([d.centres_px[1:], [[30.0, 40.0]]])
    res = match_to_markers(m, det, intr, gate_px=6.0)
    assert res.ok and res.n_matched == len(m) - 1


def test_matching_refuses_too_few():
    intr, _T = camera()
    res = match_to_markers({"A": np.zeros(3)}, np.zeros((5, 2)), intr)
    assert not res.ok and "at least 4" in res.reason
