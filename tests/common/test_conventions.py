"""Round trips of every numeric convention in fluo_common (transforms, Euler, DiffDRR 6-DoF, camera)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fluo_common.camera import (
    R_CAM_FROM_CV,
    Intrinsics,
    T_cam_cv_from_cam,
    T_cam_from_cam_cv,
    project_points,
)
from fluo_common.frames import join_frame_id, split_frame_id
from fluo_common.transforms import (
    DEFAULT_EULER_ORDER,
    EULER_ORDERS,
    Pose6,
    RigidTransform,
    euler_from_matrix,
    euler_zyx_from_matrix,
    kabsch,
    matrix_from_euler,
    matrix_from_euler_zyx,
)

TOL_MM = 1e-9
TOL_RAD = 1e-10


def _random_T(rng, to_frame="a", from_frame="b") -> RigidTransform:
    return RigidTransform(Rotation.random(random_state=rng).as_matrix(), rng.normal(0, 300, 3), to_frame, from_frame)


def test_inverse_and_composition_round_trip():
    rng = np.random.default_rng(1)
    T = _random_T(rng, "cam", "mocap")
    p = rng.normal(0, 500, (20, 3))
    assert np.allclose(T.inverse().apply(T.apply(p)), p, atol=TOL_MM)
    ident = T @ T.inverse()
    assert ident.name == "T_cam_from_cam"
    assert np.allclose(ident.as_matrix(), np.eye(4), atol=1e-12)
    U = _random_T(rng, "mocap", "bone")
    assert np.allclose((T @ U).apply(p), T.apply(U.apply(p)), atol=TOL_MM)


def test_composition_refuses_frames_that_do_not_chain():
    rng = np.random.default_rng(2)
    with pytest.raises(ValueError, match="do not chain"):
        _ = _random_T(rng, "cam", "mocap") @ _random_T(rng, "cam", "bone")


def test_matrix_quaternion_rotvec_round_trips():
    rng = np.random.default_rng(3)
    T = _random_T(rng, "cam", "bone")
    assert np.allclose(RigidTransform.from_matrix(T.as_matrix(), to_frame="cam", from_frame="bone").R, T.R)
    q = T.as_quaternion()
    assert q[3] >= 0
    T2 = RigidTransform.from_quaternion(q, T.t_mm, to_frame="cam", from_frame="bone")
    assert np.allclose(T2.as_matrix(), T.as_matrix(), atol=1e-12)
    T3 = RigidTransform.from_rotvec(T.as_rotvec(), T.t_mm, to_frame="cam", from_frame="bone")
    assert np.allclose(T3.as_matrix(), T.as_matrix(), atol=1e-12)


def test_rigid_transform_rejects_bad_input():
    with pytest.raises(ValueError, match="orthonormal"):
        RigidTransform(np.diag([1.0, 1.0, -1.0]), np.zeros(3), "a", "b")
    with pytest.raises(ValueError, match="3 elements"):
        RigidTransform(np.eye(3), np.zeros(2), "a", "b")
    with pytest.raises(ValueError, match="last row"):
        RigidTransform.from_matrix(np.ones((4, 4)), to_frame="a", from_frame="b")


@pytest.mark.parametrize("with_scale", [False, True])
def test_kabsch_recovers_transform_and_reports_residuals(with_scale):
    rng = np.random.default_rng(4)
    T = _random_T(rng, "bone", "mocap")
    src = rng.normal(0, 50, (8, 3))
    s = 1.3 if with_scale else 1.0
    dst = s * src @ T.R.T + T.t_mm
    res = kabsch(src, dst, to_frame="bone", from_frame="mocap", with_scale=with_scale)
    assert res.ok and res.transform.name == "T_bone_from_mocap"
    assert np.allclose(res.transform.as_matrix(), T.as_matrix(), atol=1e-8)
    assert res.scale == pytest.approx(s)
    assert res.rms_mm < 1e-9
    noisy = dst + rng.normal(0, 0.5, dst.shape)
    res2 = kabsch(src, noisy, to_frame="bone", from_frame="mocap", with_scale=with_scale)
    assert 0.1 < res2.rms_mm < 1.0
    assert res2.residuals_mm.shape == (8,)


def test_kabsch_refuses_degenerate_sets():
    pts = np.array([[0.0, 0, 0], [1, 1, 1], [2, 2, 2], [3, 3, 3]])
    res = kabsch(pts, pts, to_frame="a", from_frame="b")
    assert not res and "collinear" in res.reason
    res = kabsch(pts[:2], pts[:2], to_frame="a", from_frame="b")
    assert not res and "at least 3" in res.reason
    bad = pts.copy()
    bad[1, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        kabsch(bad, pts, to_frame="a", from_frame="b")


def test_euler_zyx_is_rz_ry_rx_and_round_trips():
    a, b, g = 0.3, -0.4, 1.1
    Rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    Ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
    Rx = np.array([[1, 0, 0], [0, np.cos(g), -np.sin(g)], [0, np.sin(g), np.cos(g)]])
    R = matrix_from_euler_zyx(a, b, g)
    assert np.allclose(R, Rz @ Ry @ Rx, atol=1e-12)
    assert np.allclose(euler_zyx_from_matrix(R), [a, b, g], atol=TOL_RAD)


def _axis_matrices(a, b, g):
    Rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    Rx = np.array([[1, 0, 0], [0, np.cos(b), -np.sin(b)], [0, np.sin(b), np.cos(b)]])
    Ry = np.array([[np.cos(g), 0, np.sin(g)], [0, 1, 0], [-np.sin(g), 0, np.cos(g)]])
    return Rz, Rx, Ry


def test_euler_zxy_is_rz_rx_ry_the_default_and_round_trips():
    a, b, g = 0.3, -0.4, 1.1
    Rz, Rx, Ry = _axis_matrices(a, b, g)
    assert DEFAULT_EULER_ORDER == "ZXY" and set(EULER_ORDERS) == {"ZXY", "ZYX"}
    R = matrix_from_euler((a, b, g))
    assert np.allclose(R, Rz @ Rx @ Ry, atol=1e-12)
    assert np.allclose(euler_from_matrix(R), [a, b, g], atol=TOL_RAD)
    assert np.allclose(matrix_from_euler((a, b, g), "ZYX"), matrix_from_euler_zyx(a, b, g), atol=1e-12)
    with pytest.raises(ValueError, match="ZXY, ZYX"):
        matrix_from_euler((a, b, g), "XYZ")


def test_pose6_order_is_named_and_converts():
    rng = np.random.default_rng(11)
    T = _random_T(rng, "cam", "bone")
    zxy = Pose6.from_T_cam_from_bone(T)
    zyx = Pose6.from_T_cam_from_bone(T, order="ZYX")
    assert zxy.order == "ZXY" and zyx.order == "ZYX"
    assert not np.allclose(zxy.rotation_rad, zyx.rotation_rad)
    for p in (zxy, zyx, zxy.with_order("ZYX"), zyx.with_order("ZXY")):
        assert np.allclose(p.T_cam_from_bone().as_matrix(), T.as_matrix(), atol=1e-9)
    assert np.allclose(zxy.with_order("ZYX").rotation_rad, zyx.rotation_rad, atol=TOL_RAD)
    back = Pose6.from_array(zyx.as_array(), order="ZYX")
    assert np.allclose(back.T_cam_from_bone().as_matrix(), T.as_matrix(), atol=1e-9)


def test_thesis_table_3_1_pattern_is_zxy():
    """Thesis Table 3.1, lateral trials: (96.3, -1.1, 14.7), (93.0, -3.3, -23.0), (91.3, -3.2, -18.2)
    deg. Read as ZXY, the three poses differ by a rotation about the beam (camera y: the thigh's
    in-plane tilt, which swings with gait) equal to the third angle, and the bone's long axis stays in
    the image plane; read as ZYX, the same numbers tilt the long axis out of the plane."""
    rows = np.radians([[96.29, -1.07, 14.73], [93.03, -3.32, -22.96], [91.30, -3.19, -18.18]])
    for order in ("ZXY", "ZYX"):
        long_axes = []
        for r in rows:
            R_bone_from_cam = matrix_from_euler(r, order)
            long_axes.append(R_bone_from_cam.T @ np.array([0.0, 0.0, 1.0]))  # bone S axis in cam
        beam = np.array([abs(a[1]) for a in long_axes])
        if order == "ZXY":
            assert beam.max() < 0.07       # long axis within 4 deg of the image plane (measured 0.058)
            tilt = np.degrees([np.arctan2(a[0], a[2]) for a in long_axes])
            # the in-plane tilt of the long axis is -gamma (measured to 0.01 deg on all three rows)
            assert np.allclose(tilt, -np.degrees(rows[:, 2]), atol=0.1)
        else:
            assert beam.min() > 0.2        # z-y-x tilts it 15-23 deg out of the plane (measured 0.254)


def test_pose6_follows_thesis_t_used():
    """Thesis 2.2.4: T_bone_from_cam = [R | t], t_used = -R^T t = bone origin in the camera frame."""
    rng = np.random.default_rng(5)
    T_cam_from_bone = _random_T(rng, "cam", "bone")
    p = Pose6.from_T_cam_from_bone(T_cam_from_bone)
    # the bone origin seen from the camera is exactly the translation of T_cam_from_bone
    assert np.allclose(p.translation_mm, T_cam_from_bone.apply(np.zeros(3)), atol=TOL_MM)
    R = p.T_bone_from_cam().R
    assert np.allclose(R, T_cam_from_bone.R.T, atol=1e-12)
    back = Pose6.from_array(p.as_array()).T_cam_from_bone()
    assert np.allclose(back.as_matrix(), T_cam_from_bone.as_matrix(), atol=1e-9)
    rot, trans, convention = p.diffdrr_convert_args()
    assert convention == p.order == "ZXY"
    # DiffDRR's convert builds [R | R x]; with x = -t_used that is T_bone_from_cam
    assert np.allclose(matrix_from_euler(rot, convention) @ trans, p.T_bone_from_cam().t_mm, atol=TOL_MM)
    with pytest.raises(ValueError, match="expected T_bone_from_cam"):
        Pose6.from_T_bone_from_cam(T_cam_from_bone)


def test_camera_frames_round_trip_and_axes():
    assert np.allclose(R_CAM_FROM_CV @ R_CAM_FROM_CV.T, np.eye(3))
    assert np.linalg.det(R_CAM_FROM_CV) == pytest.approx(1.0)
    # OpenCV z (beam) is thesis y; OpenCV y (image down) is thesis -z (image up)
    assert np.allclose(T_cam_from_cam_cv().apply([0, 0, 1]), [0, 1, 0])
    assert np.allclose(T_cam_from_cam_cv().apply([0, 1, 0]), [0, 0, -1])
    p = np.random.default_rng(6).normal(size=(5, 3))
    assert np.allclose(T_cam_cv_from_cam().apply(T_cam_from_cam_cv().apply(p)), p)


def test_intrinsics_from_sid_and_projection():
    intr = Intrinsics.from_sid(sid_mm=1400.0, pixel_spacing_mm=0.32, width_px=1296, height_px=1328)
    assert intr.fx_px == pytest.approx(4375.0)
    assert (intr.cx_px, intr.cy_px) == (647.5, 663.5)
    T = RigidTransform.identity("cam", "mocap")
    # a point on the beam axis lands on the principal point; +z (up) lands above it (smaller row)
    uv = project_points(np.array([[0, 1000.0, 0], [0, 1000.0, 10.0], [10.0, 1000.0, 0], [0, -5.0, 0]]), intr, T)
    assert np.allclose(uv[0], [647.5, 663.5])
    assert uv[1, 1] < 663.5 and uv[1, 0] == pytest.approx(647.5)
    assert uv[2, 0] == pytest.approx(647.5 + 43.75)
    assert np.all(np.isnan(uv[3]))
    # a point on the detector plane at SID moves by 1 pixel spacing per pixel
    uv_det = project_points(np.array([[0.32, 1400.0, 0]]), intr, T)
    assert uv_det[0, 0] - 647.5 == pytest.approx(1.0)
    longer = intr.with_sid(sid_mm=2000.0, pixel_spacing_mm=0.32)
    assert longer.fx_px == pytest.approx(6250.0) and longer.cx_px == intr.cx_px
    K_back = Intrinsics.from_K(intr.K, width_px=1296, height_px=1328)
    assert K_back == intr
    with pytest.raises(ValueError, match="sid_mm"):
        Intrinsics.from_sid(sid_mm=None, pixel_spacing_mm=0.32, width_px=10, height_px=10)


def test_intrinsics_scaling_keeps_projection_consistent():
    intr = Intrinsics.from_sid(sid_mm=1400.0, pixel_spacing_mm=0.32, width_px=1296, height_px=1328)
    small = intr.scaled(0.25)
    assert (small.width_px, small.height_px) == (324, 332)
    T = RigidTransform.identity("cam", "mocap")
    p = np.array([[30.0, 1100.0, -40.0]])
    uv, uv_s = project_points(p, intr, T)[0], project_points(p, small, T)[0]
    assert np.allclose((uv_s + 0.5), (uv + 0.5) * 0.25, atol=1e-9)


def test_frame_id_index_round_trip():
    assert split_frame_id(join_frame_id("cam", 17)) == ("cam", 17)
    assert split_frame_id(join_frame_id("mocap", None)) == ("mocap", None)
    with pytest.raises(ValueError):
        join_frame_id("cam#1", 2)
    with pytest.raises(ValueError):
        split_frame_id("cam#x")
