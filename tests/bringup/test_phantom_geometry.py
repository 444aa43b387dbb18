"""Phantom core: ray geometry, path lengths, pulse logic, ideal markers (no files, fast)."""

from __future__ import annotations

import numpy as np
import pytest

from fluo_common.camera import Intrinsics, project_points
from fluo_common.transforms import RigidTransform
from fluo_mocap_bringup.phantom import lab
from fluo_mocap_bringup.phantom.anatomy import Primitive, build_leg, inside
from fluo_mocap_bringup.phantom.bone import build_bone_model, epicondyle_landmarks
from fluo_mocap_bringup.phantom.gait import FOURIER_DEG, fourier_curve
from fluo_mocap_bringup.phantom.markers import ideal_femur_markers
from fluo_mocap_bringup.phantom.xray import _intervals, _union_length, ray_directions, render_paths

FULL = Intrinsics.from_sid(sid_mm=1400.0, pixel_spacing_mm=0.32, width_px=1296, height_px=1328)


def _T(t):
    T = np.eye(4)
    T[:3, 3] = t
    return T


def test_ray_directions_match_project_points():
    rng = np.random.default_rng(0)
    P = np.column_stack([rng.uniform(-150, 150, 50), rng.uniform(900, 1200, 50), rng.uniform(-150, 150, 50)])
    uv = project_points(P, FULL, RigidTransform.identity("cam", "cam"))
    d = ray_directions(FULL, uv[:, 1], uv[:, 0])
    np.testing.assert_allclose(d, P / np.linalg.norm(P, axis=1, keepdims=True), atol=1e-12)


def test_sphere_chord_and_miss():
    s = Primitive("ellipsoid", "x", "marker", "m", np.zeros(3), [10.0, 10.0, 10.0])
    d = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
    lo, hi = _intervals(s, _T([0, 1000.0, 0]), d)
    assert hi[0] - lo[0] == pytest.approx(20.0, abs=1e-9)
    assert hi[1] < lo[1]


def test_cylinder_and_cuboid_path_lengths():
    cyl = Primitive("cylinder", "x", "bone", "b", np.zeros(3), [5.0, 5.0, 50.0])
    box = Primitive("cuboid", "x", "pmma", "p", np.zeros(3), [20.0, 30.0, 40.0])
    d = np.array([[0.0, 1.0, 0.0]])
    lo, hi = _intervals(cyl, _T([0, 800.0, 0]), d)
    assert hi[0] - lo[0] == pytest.approx(10.0, abs=1e-9)
    lo, hi = _intervals(box, _T([0, 800.0, 0]), d)
    assert hi[0] - lo[0] == pytest.approx(60.0, abs=1e-9)


def test_union_length_counts_overlap_once():
    s = np.array([[0.0, 5.0, 1e9], [2.0, 20.0, 1e9]])
    e = np.array([[10.0, 8.0, -1e9], [4.0, 25.0, -1e9]])
    # ray 0: [0,10] U [2,4] = 10; ray 1: [5,8] U [20,25] = 8; ray 2: nothing
    np.testing.assert_allclose(_union_length(s, e), [10.0, 8.0, 0.0])


def test_bead_disc_centroid_matches_projection_at_full_resolution():
    """A 3.5 mm bead rendered at scale 1 (only its small crop is computed) is centred on project_points."""
    rng = np.random.default_rng(3)
    bead = Primitive("ellipsoid", "m", "marker", "marker", np.zeros(3), [3.5, 3.5, 3.5])
    for _ in range(5):
        p = np.array([rng.uniform(-150, 150), rng.uniform(1000, 1150), rng.uniform(-150, 150)])
        paths = render_paths(FULL, [(bead, _T(p))])
        L = paths["marker"].astype(float)
        vv, uu = np.nonzero(L > 0)
        w = L[vv, uu]
        c = np.array([(w * uu).sum() / w.sum(), (w * vv).sum() / w.sum()])
        uv = project_points(p[None], FULL, RigidTransform.identity("cam", "cam"))[0]
        assert np.linalg.norm(c - uv) < 0.05


def test_fourier_key_points_of_knee_curve():
    a0, h = FOURIER_DEG["knee_flexion"]
    p = np.linspace(0, 1, 1001)
    k = fourier_curve(p, a0, h)
    assert 50 < k.max() < 70 and 0.6 < p[np.argmax(k)] < 0.8
    assert k.min() < 12


def test_pulse_train_drops_extras_and_mapping():
    rng = np.random.default_rng(1)
    tr = lab.pulse_train(n_frames=40, first_exposure_s=1.0, rate_hz=15.0, drift_ppm=100.0, offset_ms=12.0,
                         latency_ms=0.5, jitter_ms=0.1, drop_pulses=3, extra_pulses=2, window_s=(0.5, 4.0),
                         rng=rng, fluoro_t0_ns=0)
    assert tr.pulse_ns.size == 40 - 3 + 2
    assert np.sum(tr.pulse_of_exposure < 0) == 3 and tr.spurious.size == 2
    ok = tr.pulse_of_exposure >= 0
    dt = (tr.pulse_ns[tr.pulse_of_exposure[ok]] - tr.exposure_ns[ok]) * 1e-6
    assert np.all(np.abs(dt - 0.5) < 1.0)
    assert np.all(np.diff(tr.pulse_ns) > 0)
    # drift: MoCap period shorter by the drift fraction
    period = np.diff(tr.exposure_ns).mean()
    assert period == pytest.approx(1e9 / 15 / (1 + 100e-6), rel=1e-9)


def test_ideal_markers_make_both_cube_axes_exact():
    leg = build_leg(side=-1)
    model = build_bone_model(leg, voxel_mm=1.0)
    p_med, p_lat = epicondyle_landmarks(model.data, model.voxel_mm, side=-1)
    assert p_lat[0] < p_med[0]  # left leg: lateral is -x in RAS
    m = ideal_femur_markers(p_med, p_lat, femur_length_mm=leg.femur_length_mm)
    u = (p_lat - p_med) / np.linalg.norm(p_lat - p_med)
    v = np.array([0, 0, 1.0]) - u[2] * u
    v /= np.linalg.norm(v)
    q = m["KNE"] - m["KNM"]
    np.testing.assert_allclose(q / np.linalg.norm(q), u, atol=1e-12)
    np.testing.assert_allclose(0.5 * (m["KNE"] + m["KNM"]), 0.5 * (p_med + p_lat), atol=1e-12)
    s1 = m["THAP"] - m["THAD"]
    np.testing.assert_allclose(s1 / np.linalg.norm(s1), v, atol=1e-12)
    foot = m["KNM"] + ((m["THI"] - m["KNM"]) @ u) * u
    s2 = m["THI"] - foot
    np.testing.assert_allclose(s2 / np.linalg.norm(s2), v, atol=1e-12)


def test_bone_model_matches_analytic_femur():
    leg = build_leg(side=1)
    model = build_bone_model(leg, voxel_mm=1.0)
    assert 0.0 <= model.data.min() and model.data.max() <= 1.0
    assert np.any((model.data > 0.05) & (model.data < 0.95))  # partial-volume edges
    ijk = np.argwhere(model.data >= 0.99)[::50]
    pts_femur = model.voxel_to_bone(ijk) + model.femur_from_bone_t_mm
    hit = np.zeros(len(pts_femur), bool)
    for p in leg.femur_primitives(tissue="bone"):
        hit |= inside(p, pts_femur)
    assert hit.mean() > 0.99


def test_camera_pose_lateral_beam_through_aim():
    aim = np.array([-95.0, 0.0, 480.0])
    T = lab.camera_pose("lateral", leg_side=-1, aim_mocap_mm=aim, source_distance_mm=1100.0)
    p = T.apply(aim)
    np.testing.assert_allclose(p, [0, 1100.0, 0], atol=1e-9)
    # the beam goes from medial (+x) to lateral (-x) for the left knee; image up = mocap up
    np.testing.assert_allclose(T.R @ [-1.0, 0, 0], [0, 1.0, 0], atol=1e-12)
    np.testing.assert_allclose(T.R @ [0, 0, 1.0], [0, 0, 1.0], atol=1e-12)
