"""Initial pose chain (thesis 2.2): cube fit, camera chaining, 6-DoF, bias correction, smoothing."""

from __future__ import annotations

import numpy as np
import pytest

from fluo_common.frames import BONE, CAM, MOCAP
from fluo_common.transforms import Pose6, RigidTransform
from fluo_init.bias import DepthBiasCorrector, estimate_bias
from fluo_init.pose import BoneModel, InitConfig, Initializer, align_cubes, chain_camera
from fluo_init.smoothing import ExponentialPoseSmoother, smooth_poses
from fluo_init.synthetic import place_markers, synthetic_femur

TOL_MM = 1e-6
TOL_DEG = 1e-4  # arccos of a trace near 3 resolves about 1e-6 deg

# A lateral view: the beam (camera y) runs along the femur's medio-lateral axis (bone x).
T_CAM_FROM_MOCAP = RigidTransform.from_rotvec([0.02, -0.03, 1.55], [-120.0, 1150.0, 40.0],
                                              to_frame=CAM, from_frame=MOCAP)


def lateral_pose(flexion_deg: float = 0.0, shift=(0.0, 0.0, 0.0)) -> RigidTransform:
    """T_cam_from_bone of a lateral view: bone x (medio-lateral) along the beam (cam y), bone z up."""
    # columns = bone axes in the camera frame: x (R) against the beam, y (A) along cam x, z (S) up
    R0 = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    a = np.radians(flexion_deg)
    Rflex = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])  # about bone x
    return RigidTransform(R0 @ Rflex, np.array([10.0, 1050.0, -30.0]) + np.asarray(shift), CAM, BONE)


@pytest.fixture(scope="module")
def models():
    out = {}
    for leg in ("left", "right"):
        f = synthetic_femur(leg=leg, shaft_length_mm=150.0, tilt_deg=5.0)
        for construction in ("midpoint", "thesis"):
            cfg = InitConfig(leg=leg, construction=construction)
            out[leg, construction] = (f, cfg, BoneModel.from_points(f.points_mm, cfg))
    return out


def markers_for(model: BoneModel, T_cam_from_bone: RigidTransform, prefix: str, **kw):
    T_mocap_from_bone = T_CAM_FROM_MOCAP.inverse() @ T_cam_from_bone
    # markers sit on the anatomical (midpoint-anchored) frame whatever the construction
    return place_markers(model.cube, T_mocap_from_bone, prefix=prefix, **kw)


@pytest.mark.parametrize("leg", ["left", "right"])
@pytest.mark.parametrize("method", ["AD_AP", "THI"])
def test_ideal_markers_give_the_true_pose(models, leg, method):
    _f, cfg, bone = models[leg, "midpoint"]
    assert bone.shaft.method == "pca_shaft"
    init = Initializer(bone, cfg)
    T_true = lateral_pose(12.0)
    res = init.estimate(markers_for(bone, T_true, cfg.prefix, skin_mm=15.0), T_CAM_FROM_MOCAP,
                        shaft_method=method)
    assert res.ok, res.reason
    dt, dr = res.T_cam_from_bone.distance_to(T_true)
    assert dt < TOL_MM and dr < TOL_DEG
    assert res.cube_rms_mm < 1e-6
    true6 = Pose6.from_T_cam_from_bone(T_true).as_array()
    np.testing.assert_allclose(res.pose6.as_array(), true6, atol=1e-9)
    # the inverse handed to the renderer is the camera in the bone frame
    dt, dr = res.pose6.T_bone_from_cam().distance_to(T_true.inverse())
    assert dt < TOL_MM and dr < TOL_DEG


def test_thesis_construction_moves_the_bone_by_half_the_width_along_the_beam(models):
    _f, _cfg, bone_mid = models["left", "midpoint"]
    _, cfg_t, bone_th = models["left", "thesis"]
    T_true = lateral_pose(0.0)
    markers = markers_for(bone_mid, T_true, "L")
    res = Initializer(bone_th, cfg_t).estimate(markers, T_CAM_FROM_MOCAP)
    assert res.ok
    err = Pose6.from_T_cam_from_bone(res.T_cam_from_bone).translation_mm - \
        Pose6.from_T_cam_from_bone(T_true).translation_mm
    L = bone_mid.cube.length_mm
    # the offset is L/2 along the epicondylar axis, which the lateral view puts on the beam (cam y)
    assert np.linalg.norm(err) == pytest.approx(L / 2, abs=1e-6)
    assert abs(err[1]) == pytest.approx(L / 2, abs=1e-6)
    assert abs(err[0]) < 1e-6 and abs(err[2]) < 1e-6


def test_missing_markers_are_refused_with_their_names(models):
    _, cfg, bone = models["left", "midpoint"]
    init = Initializer(bone, cfg)
    markers = markers_for(bone, lateral_pose(), "L")
    del markers["LTHAP"]
    markers["LKNE"] = np.array([np.nan, 0.0, 0.0])
    res = init.estimate(markers, T_CAM_FROM_MOCAP)
    assert not res.ok and res.T_cam_from_bone is None
    assert res.missing == ("LKNE", "LTHAP")
    assert "LKNE" in res.reason and "LTHAP" in res.reason
    # THI does not need THAP
    res_thi = init.estimate({k: v for k, v in markers.items() if k != "LKNE"} | {
        "LKNE": markers_for(bone, lateral_pose(), "L")["LKNE"]}, T_CAM_FROM_MOCAP, shaft_method="THI")
    assert res_thi.ok


def test_align_and_chain_check_frames(models):
    _, _, bone = models["left", "midpoint"]
    with pytest.raises(ValueError, match="'mocap' cube"):
        align_cubes(bone.cube, bone.cube)
    with pytest.raises(ValueError, match="T_cam_from_mocap"):
        chain_camera(RigidTransform.identity(BONE, MOCAP), T_CAM_FROM_MOCAP.inverse())
    with pytest.raises(ValueError, match="shaft_method"):
        InitConfig(shaft_method="PCA")


def test_bone_model_from_volume_like_object():
    f = synthetic_femur(leg="right", shaft_length_mm=20.0)
    bm = BoneModel.from_volume(f, InitConfig(leg="right"))
    assert bm.shaft.method == "ras_superior" and bm.shaft.reason
    assert bm.cube.medial_mm[0] < bm.cube.lateral_mm[0]  # right femur: medial at smaller x
    np.testing.assert_allclose(bm.cube.v, [0, 0, 1], atol=0.02)


def test_round_trip_through_diffdrr_convert():
    """DiffDRR 0.6.1 is a pinned test dependency: imported here, not at collection (its torchio imports
    SimpleITK, after which ezc3d cannot write a C3D in this process)."""
    import torch
    from diffdrr.pose import convert

    T = lateral_pose(20.0)
    p6 = Pose6.from_T_cam_from_bone(T)
    rot, xyz, convention = p6.diffdrr_convert_args()
    assert convention == "ZXY"
    pose = convert(torch.tensor(rot[None]), torch.tensor(xyz[None]), parameterization="euler_angles",
                   convention=convention)
    M = pose.matrix[0].numpy()
    np.testing.assert_allclose(M[:3, :3], T.inverse().R, atol=1e-6)
    np.testing.assert_allclose(M[:3, 3], T.inverse().t_mm, atol=1e-4)


# ---------------------------------------------------------------- bias
def test_camera_bias_removes_a_constant_camera_offset():
    rng = np.random.default_rng(1)
    truth = [lateral_pose(a) for a in np.linspace(-10, 30, 12)]
    d = np.array([2.0, -36.4, 7.5])
    init = [RigidTransform(T.R, T.t_mm - d + rng.normal(0, 0.1, 3), CAM, BONE) for T in truth]
    est = estimate_bias(init[:3], truth[:3], mode="camera")
    np.testing.assert_allclose(est.offset_cam_mm, d, atol=0.2)
    for i, t in zip(init[3:], truth[3:], strict=True):
        assert est.apply(i).distance_to(t)[0] < 0.5


def test_rigid_bias_removes_a_bone_frame_offset_while_the_bone_rotates():
    truth = [lateral_pose(a) for a in np.linspace(-20, 40, 10)]
    C = RigidTransform.from_rotvec([0.05, 0.1, -0.04], [40.0, 3.0, -5.0], to_frame=BONE, from_frame=BONE)
    init = [T @ C.inverse() for T in truth]
    rigid = estimate_bias(init[:1], truth[:1], mode="rigid")
    cam = estimate_bias(init[:1], truth[:1], mode="camera")
    worst_rigid = max(rigid.apply(i).distance_to(t)[0] for i, t in zip(init, truth, strict=True))
    worst_cam = max(cam.apply(i).distance_to(t)[0] for i, t in zip(init, truth, strict=True))
    assert worst_rigid < 1e-6
    assert worst_cam > 1.0  # a camera translation cannot follow a rotating bone-frame offset


def test_camera_bias_at_the_knee_is_not_the_rotation_error_times_the_lever_arm():
    """Initial poses 8 deg off about the bone's x axis at a point 62 mm below the origin (the realistic
    phantom's case, fluo_init.bias): the origin's offset moves the knee by the lever arm; measured at the
    knee, the correction leaves the knee where it belongs, and both agree for a pure translation."""
    from scipy.spatial.transform import Rotation

    knee = np.array([-1.0, 1.7, -62.1])
    truth = [lateral_pose(a) for a in np.linspace(-10, 30, 8)]
    R = Rotation.from_euler("x", 8.0, degrees=True).as_matrix()
    turn = RigidTransform(R, knee - R @ knee, BONE, BONE)  # 8 deg about the bone's x axis, at the knee
    init = [T @ turn for T in truth]  # the knee itself is where it belongs; the rest turns about it
    assert max(np.linalg.norm(i.apply(knee) - t.apply(knee)) for i, t in zip(init, truth, strict=True)) < 1e-9
    at_origin = estimate_bias(init[:4], truth[:4], mode="camera")
    at_knee = estimate_bias(init[:4], truth[:4], mode="camera", pivot_mm=knee)
    moved = [np.linalg.norm(b.apply(i).apply(knee) - t.apply(knee)) for b in (at_origin, at_knee)
             for i, t in [(init[6], truth[6])]]
    assert moved[0] > 5.0 and moved[1] < 1e-9, moved  # 62 mm x sin 8 deg = 8.6 mm of lever arm
    d = np.array([2.0, -36.4, 7.5])
    shifted = [RigidTransform(T.R, T.t_mm - d, CAM, BONE) for T in truth]
    for pivot in (None, knee):
        np.testing.assert_allclose(estimate_bias(shifted, truth, pivot_mm=pivot).offset_cam_mm, d, atol=1e-9)
    corrector = DepthBiasCorrector(pivot_mm=knee)
    corrector.add_pair(init[0], truth[0])
    assert np.linalg.norm(corrector.estimate.offset_cam_mm) < 1e-9
    # depth (the node's default): the same offset, only its depth (camera y) applied
    depth = estimate_bias(shifted, truth, mode="depth", pivot_mm=knee)
    np.testing.assert_allclose(depth.offset_cam_mm, d, atol=1e-9)
    np.testing.assert_allclose(depth.apply(shifted[0]).t_mm - shifted[0].t_mm, [0.0, d[1], 0.0], atol=1e-12)


def test_median_rigid_bias_ignores_a_few_wrong_registrations():
    """Three of twelve "registered" poses are wrong (15 mm, 7 deg off, as a registration in a false
    minimum): the median offset stays within 0.1 mm / 0.1 deg of the true bone-frame offset, the mean
    does not (fluo_init.bias, "Averaging")."""
    truth = [lateral_pose(a) for a in np.linspace(-20, 40, 12)]
    C = RigidTransform.from_rotvec(np.radians([-7.0, -4.0, 0.5]), [12.0, -3.0, 4.0], to_frame=BONE,
                                   from_frame=BONE)
    init = [T @ C.inverse() for T in truth]
    wrong = RigidTransform.from_rotvec(np.radians([7.0, 0.0, 0.0]), [0.0, 15.0, 0.0], to_frame=BONE,
                                       from_frame=BONE)
    registered = [T @ wrong if k in (2, 5, 9) else T for k, T in enumerate(truth)]
    med = estimate_bias(init, registered, mode="rigid", average="median")
    mean = estimate_bias(init, registered, mode="rigid")
    for est, worst in ((med, 0.1), (mean, 1.0)):
        dt, dr = est.correction.distance_to(C)
        assert (dt < worst and dr < worst) is (est is med), (est.mode, dt, dr)
    for i, t in zip(init, truth, strict=True):
        dt, dr = med.apply(i).distance_to(t)
        assert dt < 0.1 and dr < 0.1
    with pytest.raises(ValueError, match="mean, median"):
        estimate_bias(init, truth, average="trimmed")


def test_depth_bias_corrector_keeps_first_or_last():
    truth = [lateral_pose(0.0, (0, 0, 0))] * 4
    init = [RigidTransform(truth[0].R, truth[0].t_mm - [0, d, 0], CAM, BONE) for d in (30, 40, 50, 60)]
    first = DepthBiasCorrector(max_pairs=1, keep="first")
    last = DepthBiasCorrector(max_pairs=2, keep="last")
    assert first.correct(init[0]) is init[0]
    for i, t in zip(init, truth, strict=True):
        first.add_pair(i, t)
        last.add_pair(i, t)
    assert first.n_pairs == 1 and first.estimate.offset_cam_mm[1] == pytest.approx(30.0)
    assert last.n_pairs == 2 and last.estimate.offset_cam_mm[1] == pytest.approx(55.0)
    with pytest.raises(ValueError, match="camera, rigid, depth"):
        DepthBiasCorrector(mode="thesis")


# ---------------------------------------------------------------- smoothing
def test_smoothing_reduces_jitter_and_keeps_a_constant_pose():
    rng = np.random.default_rng(0)
    t_ns = (np.arange(30) * 1e9 / 15).astype(np.int64)
    truth = lateral_pose(10.0)
    noisy = [RigidTransform(truth.R, truth.t_mm + rng.normal(0, 2.0, 3), CAM, BONE) for _ in t_ns]
    sm = smooth_poses(t_ns, noisy, sigma_s=0.1)
    err_raw = np.mean([n.distance_to(truth)[0] for n in noisy])
    err_sm = np.mean([s.distance_to(truth)[0] for s in sm])
    assert err_sm < 0.6 * err_raw
    same = smooth_poses(t_ns, [truth] * len(t_ns))
    assert max(s.distance_to(truth)[0] for s in same) < 1e-9
    ex = ExponentialPoseSmoother(time_constant_s=0.1)
    outs = [ex.update(int(t), p) for t, p in zip(t_ns, noisy, strict=True)]
    assert np.mean([o.distance_to(truth)[0] for o in outs[5:]]) < err_raw
    # a gap restarts the filter at the new pose
    jump = RigidTransform(truth.R, truth.t_mm + 100.0, CAM, BONE)
    assert ex.update(int(t_ns[-1] + 1e9), jump) is jump
    assert ExponentialPoseSmoother(time_constant_s=0.0).update(0, jump) is jump
