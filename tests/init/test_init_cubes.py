"""Reference cubes (thesis 2.2.4): bone cube with left/right handling, MoCap cube, shaft axis."""

from __future__ import annotations

import numpy as np
import pytest

from fluo_common.frames import BONE, MOCAP
from fluo_common.transforms import RigidTransform
from fluo_init.cubes import (
    MissingMarkersError,
    bone_cube,
    build_cube,
    cube_anchors,
    epicondyles_from_points,
    mocap_cube,
    mocap_shaft_direction,
    required_markers,
)
from fluo_init.shaft_axis import bone_shaft_axis
from fluo_init.synthetic import place_markers, synthetic_femur

TOL_MM = 1e-9


@pytest.fixture(scope="module")
def femurs():
    return {leg: synthetic_femur(leg=leg, spacing_mm=1.0) for leg in ("left", "right")}


@pytest.mark.parametrize("leg", ["left", "right"])
def test_medial_epicondyle_is_on_the_medial_side(femurs, leg):
    f = femurs[leg]
    medial, lateral = epicondyles_from_points(f.points_mm, leg=leg)
    # medial condyle is at +x for a left femur (RAS: x to the patient's right), at -x for a right one
    assert np.sign(medial[0]) == np.sign(f.medial_centre_mm[0])
    assert np.sign(lateral[0]) == np.sign(f.lateral_centre_mm[0])
    # the top 1 % of x extremes sit near the outer surface of each condyle (15 mm semi-axis)
    assert abs(abs(medial[0]) - (22.0 + 15.0)) < 3.0
    assert abs(medial[2] - f.medial_centre_mm[2]) < 2.0


def test_left_and_right_are_mirror_images(femurs):
    ml, ll = epicondyles_from_points(femurs["left"].points_mm, leg="left")
    mr, lr = epicondyles_from_points(femurs["right"].points_mm, leg="right")
    mirror = np.array([-1.0, 1.0, 1.0])
    np.testing.assert_allclose(mr, ml * mirror, atol=1e-9)
    np.testing.assert_allclose(lr, ll * mirror, atol=1e-9)
    # the same points read with the wrong leg swap medial and lateral
    mw, lw = epicondyles_from_points(femurs["left"].points_mm, leg="right")
    np.testing.assert_allclose(mw, ll)
    np.testing.assert_allclose(lw, ml)


def test_epicondyle_input_errors(femurs):
    with pytest.raises(ValueError, match="leg"):
        epicondyles_from_points(femurs["left"].points_mm, leg="L")
    with pytest.raises(ValueError, match="band"):
        epicondyles_from_points(femurs["left"].points_mm, leg="left", band_centre_y_mm=500.0)


def test_build_cube_axes_and_vertices():
    m, lat = np.array([10.0, 2.0, 3.0]), np.array([-70.0, 5.0, 1.0])
    c = build_cube(m, lat, [0.1, 0.2, 1.0], frame=BONE)
    np.testing.assert_allclose(c.axes @ c.axes.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(c.w, -np.cross(c.u, c.v), atol=1e-12)
    np.testing.assert_allclose(c.u, (lat - m) / np.linalg.norm(lat - m))
    assert c.length_mm == pytest.approx(np.linalg.norm(lat - m))
    V = c.vertices()
    assert V.shape == (8, 3)
    np.testing.assert_allclose(V[0], 0.5 * (m + lat))
    d = np.linalg.norm(V[:, None] - V[None], axis=-1)
    # edges L, face diagonals L sqrt 2, body diagonals L sqrt 3
    vals = np.unique(np.round(d[d > 0] / c.length_mm, 6))
    np.testing.assert_allclose(vals, [1.0, np.sqrt(2), np.sqrt(3)], atol=1e-6)
    medial_anchor = build_cube(m, lat, [0.1, 0.2, 1.0], frame=BONE, anchor="medial")
    np.testing.assert_allclose(c.vertices() - medial_anchor.vertices(),
                               np.tile(0.5 * c.length_mm * c.u, (8, 1)), atol=1e-9)


def test_build_cube_refuses_degenerate_input():
    with pytest.raises(ValueError, match="epicondylar axis"):
        build_cube(np.zeros(3), np.zeros(3), [0, 0, 1], frame=BONE)
    with pytest.raises(ValueError, match="within 5 deg"):
        build_cube(np.zeros(3), np.array([80.0, 0, 0]), [1, 0, 0.01], frame=BONE)
    with pytest.raises(ValueError, match="anchor"):
        build_cube(np.zeros(3), np.array([80.0, 0, 0]), [0, 0, 1], frame=BONE, anchor="p1")
    with pytest.raises(ValueError, match="construction"):
        cube_anchors("both")
    assert cube_anchors("thesis") == ("medial", "midpoint")


@pytest.mark.parametrize("leg", ["left", "right"])
@pytest.mark.parametrize("method", ["AD_AP", "THI"])
def test_ideal_markers_reproduce_the_bone_cube(femurs, leg, method):
    f = femurs[leg]
    prefix = "L" if leg == "left" else "R"
    bc = bone_cube(f.points_mm, leg=leg)
    T = RigidTransform.from_rotvec([0.3, -0.2, 1.1], [100.0, 250.0, 900.0], to_frame=MOCAP, from_frame=BONE)
    markers = place_markers(bc, T, prefix=prefix, skin_mm=12.0)
    mc = mocap_cube(markers, prefix=prefix, method=method, length_mm=bc.length_mm)
    # skin offsets are symmetric: midpoint and orientation are those of the bone cube, mapped by T
    np.testing.assert_allclose(mc.vertices(), T.apply(bc.vertices()), atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(mc.lateral_mm - mc.medial_mm), bc.length_mm + 24.0)


def test_thi_shaft_is_perpendicular_to_the_epicondylar_axis():
    q1, q2 = np.array([0.0, 0, 0]), np.array([90.0, 10, 0])
    markers = {"LTHI": np.array([130.0, 20.0, 200.0])}
    h = mocap_shaft_direction(q1, q2, markers, method="THI", prefix="L")
    assert abs(h @ (q2 - q1)) < 1e-9
    h2 = mocap_shaft_direction(q1, q2, {"LTHAD": np.zeros(3), "LTHAP": np.array([1.0, 2, 3])},
                               method="AD_AP", prefix="L")
    np.testing.assert_allclose(h2, [1, 2, 3])


def test_missing_markers_are_named():
    markers = {"LKNM": np.zeros(3), "LKNE": np.array([90.0, 0, 0]), "LTHAD": np.array([np.nan, 0, 0])}
    with pytest.raises(MissingMarkersError) as exc:
        mocap_cube(markers, prefix="L", method="AD_AP", length_mm=80.0)
    assert exc.value.labels == ("LTHAD", "LTHAP")
    assert "LTHAD" in str(exc.value) and "LTHAP" in str(exc.value)
    assert required_markers("THI", "R") == ("RKNM", "RKNE", "RTHI")
    with pytest.raises(ValueError, match="AD_AP, THI"):
        required_markers("PCA", "L")


def test_shaft_axis_principal_axis_and_fallback():
    long_f = synthetic_femur(leg="left", shaft_length_mm=150.0, tilt_deg=6.0, spacing_mm=1.0)
    ax = bone_shaft_axis(long_f.points_mm)
    assert ax.method == "pca_shaft" and ax.reason == ""
    angle = np.degrees(np.arccos(np.clip(ax.direction @ long_f.shaft_direction, -1, 1)))
    assert angle < 0.5
    assert ax.tilt_deg == pytest.approx(6.0, abs=0.5)
    short = synthetic_femur(leg="left", shaft_length_mm=20.0, tilt_deg=6.0, spacing_mm=1.0)
    fb = bone_shaft_axis(short.points_mm)
    assert fb.method == "ras_superior" and "long" in fb.reason
    np.testing.assert_allclose(fb.direction, [0, 0, 1])


def test_float32_voxel_size_does_not_move_the_epicondyles():
    # 0.8 mm voxels put centres exactly on the |y| = 10 mm band edge; a NIfTI stores 0.8 as 0.80000001
    f = synthetic_femur(leg="left", spacing_mm=0.8, shaft_length_mm=20.0)
    a = epicondyles_from_points(f.points_mm, leg="left")
    b = epicondyles_from_points(f.points_mm * np.float32(0.8) / 0.8, leg="left")
    np.testing.assert_allclose(a, b, atol=1e-5)


def test_epicondyles_are_searched_on_the_distal_block():
    """A femur whose shaft flares further lateral than the lateral epicondyle, 50 mm above it (as on one
    realistic phantom femur, 26 mm there): the thesis' whole band takes the flare, the distal block the
    epicondyle."""
    g = np.mgrid[-44:45:2, -8:9:2, -80:121:2].reshape(3, -1).T.astype(float)
    condyles = g[(g[:, 2] <= -40) & (np.abs(g[:, 0]) <= 38)]           # distal block, 76 mm wide
    shaft = g[(g[:, 2] > -40) & (np.abs(g[:, 0] + 4) <= 14)]            # the shaft, off-centre
    flare = g[(np.abs(g[:, 2] + 10) <= 6) & (g[:, 0] <= -40)]           # lateral, 50 mm above the epicondyle
    pts = np.concatenate([condyles, shaft, flare])
    _, l_all = epicondyles_from_points(pts, leg="left", distal_mm=None)
    m, lat = epicondyles_from_points(pts, leg="left")  # default: the distal DISTAL_MM
    assert l_all[0] < -39 and l_all[2] > -20  # the flare
    assert lat[0] == pytest.approx(-38) and lat[2] == pytest.approx(-60) and m[0] == pytest.approx(38)
    assert m[2] == pytest.approx(lat[2])  # the epicondylar axis level in the frontal plane
    with pytest.raises(ValueError, match="distal_mm"):
        epicondyles_from_points(pts, leg="left", distal_mm=0.0)
