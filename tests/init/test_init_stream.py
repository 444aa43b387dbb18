"""The initializer's per-frame stream logic (ROS-free): camera wait queue, refusals, bias pairing."""

from __future__ import annotations

import numpy as np
import pytest

from fluo_common.frames import BONE, CAM, MOCAP
from fluo_common.transforms import RigidTransform
from fluo_init.pose import BoneModel, InitConfig, Initializer
from fluo_init.stream import InitStream, StreamConfig
from fluo_init.synthetic import place_markers, synthetic_femur

T_CAM_FROM_MOCAP = RigidTransform.from_rotvec([0.0, 0.0, 1.5], [-100.0, 1100.0, 0.0], to_frame=CAM,
                                              from_frame=MOCAP)


@pytest.fixture(scope="module")
def setup():
    f = synthetic_femur(leg="right", shaft_length_mm=120.0)
    cfg = InitConfig(leg="right")
    bone = BoneModel.from_points(f.points_mm, cfg)
    truth = [RigidTransform.from_rotvec([0.1 * k, 0.2, 1.4], [5.0 * k, 1000.0, 20.0], to_frame=CAM,
                                        from_frame=BONE) for k in range(6)]
    markers = [place_markers(bone.cube, T_CAM_FROM_MOCAP.inverse() @ T, prefix="R", skin_mm=10.0)
               for T in truth]
    return Initializer(bone, cfg), truth, markers


def test_frames_wait_for_the_camera_then_flow(setup):
    init, truth, markers = setup
    s = InitStream(init, StreamConfig(pending_max=2))
    assert s.add_markers(0, 10, markers[0]) is None
    assert s.add_markers(1, 20, markers[1]) is None
    assert s.add_markers(2, 30, markers[2]) is None  # pushes frame 0 out
    assert s.counts["dropped_no_camera"] == 1
    with pytest.raises(ValueError, match="T_cam_from_mocap"):
        s.set_camera(T_CAM_FROM_MOCAP.inverse())
    outs = s.set_camera(T_CAM_FROM_MOCAP)
    assert [o.index for o in outs] == [1, 2] and all(o.ok for o in outs)
    assert outs[0].T_cam_from_bone.distance_to(truth[1])[0] < 1e-6
    out = s.add_markers(3, 40, markers[3])
    assert out.ok and out.stamp_ns == 40 and out.T_cam_from_bone.distance_to(truth[3])[0] < 1e-6


def test_frames_still_waiting_at_the_end_are_refused_with_a_reason(setup):
    """Never left without an answer (issue 15): the run counts a frame with neither a pose nor a reason lost."""
    init, _, markers = setup
    s = InitStream(init, StreamConfig(pending_max=2))
    assert s.add_markers(0, 10, markers[0]) is None and s.add_markers(1, 20, markers[1]) is None
    assert s.refuse_pending() == 2 and s.pending == 0
    assert s.summary()["answered_frames"] == {"0": "no camera pose (/calib/camera) by the end of the run",
                                              "1": "no camera pose (/calib/camera) by the end of the run"}
    assert s.counts["dropped_no_camera"] == 2 and s.refuse_pending() == 0
    out = s.refuse(7, "no marker visible at the exposure (empty marker set)")
    assert not out.ok and out.index == 7 and s.summary()["answered_frames"]["7"].startswith("no marker visible")
    assert s.counts["refused"] == 1 and s.counts["frames_in"] == 2


def test_missing_markers_refuse_the_frame_and_are_counted(setup):
    init, _, markers = setup
    s = InitStream(init)
    s.set_camera(T_CAM_FROM_MOCAP)
    m = dict(markers[0])
    del m["RKNM"]
    out = s.add_markers(7, 70, m)
    assert not out.ok and out.missing == ("RKNM",)
    assert "frame 7" in out.reason and "RKNM" in out.reason
    assert s.summary()["missing_markers"] == {"RKNM": 1}


def test_registered_poses_correct_the_following_frames(setup):
    init, truth, markers = setup
    s = InitStream(init, StreamConfig(bias_mode="camera"))
    s.set_camera(T_CAM_FROM_MOCAP)
    offset = np.array([0.0, -35.0, 5.0])
    out0 = s.add_markers(0, 0, markers[0])
    # the "registration" says the bone is 35 mm nearer the source and 5 mm higher than the init
    reg = RigidTransform(out0.T_cam_from_bone.R, out0.T_cam_from_bone.t_mm + offset, "cam", "bone")
    assert s.add_registered(0, reg)
    assert not s.add_registered(99, reg)  # no initial pose of frame 99 to pair with
    out1 = s.add_markers(1, 66_000_000, markers[1])
    np.testing.assert_allclose(out1.T_cam_from_bone.t_mm - truth[1].t_mm, offset, atol=1e-6)
    assert s.summary()["bias_pairs"] == 1
    with pytest.raises(ValueError, match="bias_mode"):
        StreamConfig(bias_mode="thesis")
