"""InitializerNode with real rclpy: messages fed by hand (camera latched, markers, registration)."""

from __future__ import annotations

import numpy as np
import pytest

import fluo_common.io.volume
import fluo_common.ros  # noqa: F401  (AMENT_PREFIX_PATH)

rclpy = pytest.importorskip("rclpy")
nib = pytest.importorskip("nibabel")

from _ros import spin_until  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from geometry_msgs.msg import PoseStamped, TransformStamped  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from visualization_msgs.msg import MarkerArray  # noqa: E402

from fluo_common.frames import BONE, CAM, MOCAP  # noqa: E402
from fluo_common.ros.messages import (  # noqa: E402
    markers_to_msg,
    pose_msg_to_transform,
    transform_to_pose_msg,
    transform_to_transform_msg,
)
from fluo_common.ros.qos import qos_for  # noqa: E402
from fluo_common.transforms import RigidTransform  # noqa: E402
from fluo_init.pose import BoneModel, InitConfig  # noqa: E402
from fluo_init.synthetic import place_markers, synthetic_femur  # noqa: E402

pytestmark = pytest.mark.ros

T_CAM_FROM_MOCAP = RigidTransform.from_rotvec([0.01, 0.02, 1.5], [-90.0, 1120.0, 15.0], to_frame=CAM,
                                              from_frame=MOCAP)


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    root = tmp_path_factory.mktemp("walk")
    f = synthetic_femur(leg="left", shaft_length_mm=100.0, spacing_mm=1.0)
    (root / "bone").mkdir()
    nib.save(nib.Nifti1Image(f.mask.astype(np.uint8), np.diag([1.0, 1.0, 1.0, 1.0])),
             str(root / "bone" / "femur.nii.gz"))
    (root / "trial.c3d").write_bytes(b"")  # the initializer reads neither of these
    (root / "fluoro").mkdir()
    (root / "session.yaml").write_text(
        "format: fluo-session/1\nkind: walk\nsubject: P001\ntrial: walk01\nleg: left\nview: lateral\n"
        "sid_mm: 1300.0\npixel_spacing_mm: 0.3\npulse_channel: XRAY_SYNC\n"
        "files: {c3d: trial.c3d, fluoro: fluoro, bone: bone/femur.nii.gz}\n")
    return root, f



def test_initializer_node_publishes_refuses_and_corrects(ctx, session):
    from fluo_init.nodes.initializer_node import InitializerNode

    root, femur = session
    node = InitializerNode(context=ctx, parameter_overrides=[Parameter("session", value=str(root))])
    src = rclpy.create_node("feeder", context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    ex.add_node(src)
    got: list[PoseStamped] = []
    status: list[str] = []
    try:
        src.create_subscription(PoseStamped, "/init/pose", got.append, qos_for("/init/pose"))
        src.create_subscription(DiagnosticArray, "/fluo/status",
                                lambda m: status.extend(s.message for s in m.status if s.name == "initializer"),
                                qos_for("/fluo/status"))
        p_cam = src.create_publisher(TransformStamped, "/calib/camera", qos_for("/calib/camera"))
        p_mk = src.create_publisher(MarkerArray, "/sync/markers", qos_for("/sync/markers"))
        p_reg = src.create_publisher(PoseStamped, "/register/pose", qos_for("/register/pose"))
        assert spin_until(ex, lambda: p_mk.get_subscription_count() > 0 and p_reg.get_subscription_count() > 0)

        # the bone model the node built from the NIfTI equals the one from the same points
        bone = BoneModel.from_points(femur.points_mm, InitConfig(leg="left"))
        assert np.allclose(node.stream.initializer.bone.cube.vertices(), bone.cube.vertices(), atol=1e-9)
        truth = [RigidTransform.from_rotvec([0.0, 0.1 * k, 1.45], [3.0 * k, 1000.0, -20.0], to_frame=CAM,
                                            from_frame=BONE) for k in range(4)]
        markers = [place_markers(bone.cube, T_CAM_FROM_MOCAP.inverse() @ T, prefix="L", skin_mm=12.0)
                   for T in truth]
        t0 = 5_000_000_000
        # frame 10 arrives before the camera: it waits, then flows once the latched camera arrives
        p_mk.publish(markers_to_msg(markers[0], t0, index=10))
        assert spin_until(ex, lambda: node.stream.pending == 1)
        p_cam.publish(transform_to_transform_msg(T_CAM_FROM_MOCAP.inverse(), 0))
        assert spin_until(ex, lambda: len(got) == 1)
        T0, stamp0, idx0 = pose_msg_to_transform(got[0], child_frame=BONE)
        assert idx0 == 10 and stamp0 == t0 and got[0].header.frame_id == "cam#10"
        assert T0.distance_to(truth[0])[0] < 1e-3 and T0.distance_to(truth[0])[1] < 1e-3

        # a frame without LKNM is refused and named on /fluo/status
        bad = {k: v for k, v in markers[1].items() if k != "LKNM"}
        p_mk.publish(markers_to_msg(bad, t0 + 66_666_667, index=11))
        assert spin_until(ex, lambda: any("LKNM" in s for s in status), 5.0)
        assert len(got) == 1

        # a registration of frame 10 that is 30 mm deeper shifts the following frames
        reg = RigidTransform(T0.R, T0.t_mm + np.array([0.0, 30.0, 0.0]), CAM, BONE)
        p_reg.publish(transform_to_pose_msg(reg, t0, index=10))
        assert spin_until(ex, lambda: node.stream.summary()["bias_pairs"] == 1)
        p_mk.publish(markers_to_msg(markers[2], t0 + 133_333_333, index=12))
        assert spin_until(ex, lambda: len(got) == 2)
        T2, _, idx2 = pose_msg_to_transform(got[1], child_frame=BONE)
        assert idx2 == 12
        assert np.allclose(T2.t_mm - truth[2].t_mm, [0.0, 30.0, 0.0], atol=1e-3)
        s = node.summary()
        assert s["counts"]["published"] == 2 and s["counts"]["refused"] == 1
        assert s["missing_markers"] == {"LKNM": 1}
    finally:
        ex.remove_node(node)
        ex.remove_node(src)
        node.destroy_node()
        src.destroy_node()
