"""CalibrationNode with real rclpy: latched camera at start, tube-cluster updates, refusals."""

from __future__ import annotations

import numpy as np
import pytest
import yaml

import fluo_common.ros  # noqa: F401  (AMENT_PREFIX_PATH)

rclpy = pytest.importorskip("rclpy")

from _ros import spin_until  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from geometry_msgs.msg import TransformStamped  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import CameraInfo  # noqa: E402
from visualization_msgs.msg import MarkerArray  # noqa: E402

from fluo_calib.calibration_file import Calibration, save_calibration  # noqa: E402
from fluo_calib.nodes.calibration_node import CalibrationNode  # noqa: E402
from fluo_calib.synthetic import camera, tube_cluster  # noqa: E402
from fluo_common.ros.messages import camera_info_to_intrinsics, markers_to_msg, transform_msg_to_transform  # noqa: E402
from fluo_common.ros.qos import qos_for  # noqa: E402
from fluo_common.transforms import RigidTransform, matrix_from_euler_zyx  # noqa: E402

pytestmark = pytest.mark.ros


def _session(root, *, with_calibration=True, sid_mm=1200.0):
    intr, T0 = camera()
    (root / "trial.c3d").write_bytes(b"")  # not read: initial_from_c3d is off
    (root / "fluoro").mkdir()
    tube = tube_cluster(T0)
    cal = Calibration(intr.with_sid(sid_mm=1339.0, pixel_spacing_mm=0.3), T0, 1300.0, 1339.0, (0.3, 0.3),
                      tuple(tube), tube)
    save_calibration(cal, root / "calibration.yaml")
    sess = {"format": "fluo-session/1", "kind": "pendulum", "subject": "P1", "trial": "t1", "leg": "left",
            "view": "lateral", "sid_mm": sid_mm, "pixel_spacing_mm": 0.3, "pulse_channel": "XRAY_SYNC",
            "files": {"c3d": "trial.c3d", "fluoro": "fluoro"},
            "calibration": {"tube_markers": list(tube)}}
    if with_calibration:
        sess["calibration"]["file"] = "calibration.yaml"
    (root / "session.yaml").write_text(yaml.safe_dump(sess))
    return intr, T0, tube



def _moved(T0):
    M = RigidTransform(matrix_from_euler_zyx(0.02, 0.01, -0.01), [40.0, -10.0, 5.0], "mocap", "mocap")
    return (M @ T0.inverse()).inverse()


def test_node_publishes_updates_and_refuses(ctx, tmp_path):
    _, T0, _ = _session(tmp_path)
    node = CalibrationNode(context=ctx, parameter_overrides=[
        Parameter("session", value=str(tmp_path)), Parameter("initial_from_c3d", value=False),
        Parameter("window", value=1)])
    probe = rclpy.create_node("probe", context=ctx)
    cams, infos, status = [], [], []
    probe.create_subscription(TransformStamped, "/calib/camera", cams.append, qos_for("/calib/camera"))
    probe.create_subscription(CameraInfo, "/calib/camera_info", infos.append, qos_for("/calib/camera_info"))
    probe.create_subscription(DiagnosticArray, "/fluo/status", status.append, qos_for("/fluo/status"))
    pub = probe.create_publisher(MarkerArray, "/mocap/markers", qos_for("/mocap/markers"))
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    ex.add_node(probe)
    try:
        # latched at start: the calibration camera and the intrinsics for this session's SID (1200 mm)
        assert spin_until(ex, lambda: cams and infos)
        T, _ = transform_msg_to_transform(cams[0])
        assert (T.to_frame, T.from_frame) == ("mocap", "cam")
        assert T.distance_to(T0.inverse())[0] < 1e-3
        got = camera_info_to_intrinsics(infos[0])
        assert got.fx_px == pytest.approx(1200.0 * 1339.0 / 1300.0 / 0.3, rel=1e-9)
        # the tube moved: a new camera
        T1 = _moved(T0)
        assert spin_until(ex, lambda: pub.get_subscription_count() > 0)
        pub.publish(markers_to_msg(tube_cluster(T1), 5_000_000_000))
        assert spin_until(ex, lambda: len(cams) >= 2)
        T, stamp = transform_msg_to_transform(cams[-1])
        assert T.distance_to(T1.inverse())[0] < 0.01 and stamp == 5_000_000_000
        # a tube marker missing: refused, the last good camera stays, the status says so
        partial = tube_cluster(_moved(T1))
        del partial["XR_TUBE2"]
        pub.publish(markers_to_msg(partial, 5_010_000_000))
        assert spin_until(ex, lambda: node.tracker.refusals == 1)
        node.status.publish()
        assert spin_until(ex, lambda: any(s.message and "XR_TUBE2" in s.message for a in status for s in a.status))
        assert len(cams) == 2
        summ = node.summary()
        assert summ["refusals"] == 1 and summ["published"]["/calib/camera"] == 2
        assert np.allclose(summ["camera_position_mm"], T1.inverse().t_mm, atol=0.01)
    finally:
        ex.shutdown()
        node.destroy_node()
        probe.destroy_node()


def test_mocap_frames_that_never_arrive_are_counted_lost(ctx, tmp_path):
    """--fast does not wait for this node: C3D frame numbers missing between two it took are ``dropped``."""
    _, T0, _ = _session(tmp_path)
    node = CalibrationNode(context=ctx, parameter_overrides=[
        Parameter("session", value=str(tmp_path)), Parameter("initial_from_c3d", value=False)])
    try:
        from rclpy.serialization import serialize_message

        for k in (10, 11, 14, 15):
            node._on_markers(serialize_message(markers_to_msg(tube_cluster(T0), 5_000_000_000 + k, index=k)))
        summ = node.summary()
        assert summ["mocap_frames"] == 4 and summ["dropped"] == 2  # frames 12 and 13
    finally:
        node.destroy_node()


def test_node_without_calibration_says_so(ctx, tmp_path):
    _session(tmp_path, with_calibration=False)
    node = CalibrationNode(context=ctx, parameter_overrides=[Parameter("session", value=str(tmp_path))])
    try:
        assert node.tracker is None and "no calibration" in node.problems[0]
        assert node.summary()["published"]["/calib/camera"] == 0
    finally:
        node.destroy_node()


def test_node_requires_session(ctx):
    with pytest.raises(ValueError, match="session"):
        CalibrationNode(context=ctx)
