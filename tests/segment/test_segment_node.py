"""SegmentationNode with real rclpy: messages fed by hand (CLASSICAL BASELINE method, no model needed;
the nnU-Net method is exercised in test_segment_train.py)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

import fluo_common.ros  # noqa: F401  (AMENT_PREFIX_PATH)

rclpy = pytest.importorskip("rclpy")

from geometry_msgs.msg import TransformStamped  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import CameraInfo, Image  # noqa: E402
from visualization_msgs.msg import MarkerArray  # noqa: E402

from fluo_common.camera import Intrinsics  # noqa: E402
from fluo_common.frames import CAM, MOCAP, XRAY_DETECTOR  # noqa: E402
from fluo_common.ros.messages import (  # noqa: E402
    image_to_msg,
    intrinsics_to_camera_info,
    markers_to_msg,
    msg_to_image,
    transform_to_transform_msg,
)
from fluo_common.ros.qos import qos_for  # noqa: E402
from fluo_common.transforms import RigidTransform  # noqa: E402
from fluo_segment.evaluate import dice  # noqa: E402
from fluo_segment.synthetic import synthetic_frame  # noqa: E402

pytestmark = pytest.mark.ros

SIZE = 128
INTR = Intrinsics.from_sid(sid_mm=1000.0, pixel_spacing_mm=1.0, width_px=SIZE, height_px=SIZE)
DEPTH_MM = 800.0


def _point_at(uv) -> np.ndarray:
    """A 3-D point (cam = mocap frame here) that projects to pixel ``uv`` at depth DEPTH_MM."""
    u, v = uv
    return np.array([(u - INTR.cx_px) / INTR.fx_px * DEPTH_MM, DEPTH_MM, -(v - INTR.cy_px) / INTR.fy_px * DEPTH_MM])


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    root = tmp_path_factory.mktemp("walk")
    (root / "bone").mkdir()
    (root / "bone" / "femur.nii.gz").write_bytes(b"")
    (root / "trial.c3d").write_bytes(b"")
    (root / "fluoro").mkdir()
    (root / "session.yaml").write_text(
        "format: fluo-session/1\nkind: walk\nsubject: P001\ntrial: walk01\nleg: left\nview: lateral\n"
        "sid_mm: 1000.0\npixel_spacing_mm: 1.0\npulse_channel: XRAY_SYNC\n"
        "files: {c3d: trial.c3d, fluoro: fluoro, bone: bone/femur.nii.gz}\n")
    return root


def _spin_until(ex, cond, timeout_s=15.0) -> bool:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if cond():
            return True
        ex.spin_once(timeout_sec=0.02)
    return cond()


def _node(ctx, session, **params):
    from fluo_segment.nodes.segmentation_node import SegmentationNode

    overrides = [Parameter("session", value=str(session)), Parameter("method", value="baseline")]
    overrides += [Parameter(k, value=v) for k, v in params.items()]
    return SegmentationNode(context=ctx, parameter_overrides=overrides)


def test_node_segments_isolates_and_keeps_the_frame_index(ctx, session):
    node = _node(ctx, session)
    io = rclpy.create_node("segment_test_io", context=ctx)
    got: list[Image] = []
    io.create_subscription(Image, "/segment/mask", got.append, qos_for("/segment/mask"))
    pub_img = io.create_publisher(Image, "/sync/image", qos_for("/sync/image"))
    pub_mk = io.create_publisher(MarkerArray, "/sync/markers", qos_for("/sync/markers"))
    pub_cam = io.create_publisher(TransformStamped, "/calib/camera", qos_for("/calib/camera"))
    pub_info = io.create_publisher(CameraInfo, "/calib/camera_info", qos_for("/calib/camera_info"))
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    ex.add_node(io)
    try:
        T_mocap_from_cam = RigidTransform.identity(MOCAP, CAM)
        pub_cam.publish(transform_to_transform_msg(T_mocap_from_cam, 0))
        pub_info.publish(intrinsics_to_camera_info(INTR))
        assert _spin_until(ex, lambda: node._intrinsics is not None and node._T_cam_from_mocap is not None)
        frame = synthetic_frame(SIZE, seed=5, contralateral=True, markers=True)
        knee = _point_at(frame.knee_uv)
        markers = {"LKNE": knee + np.array([0.0, 0.0, 0.0]), "LKNM": knee, "RKNE": _point_at((5.0, 5.0))}
        stamp = 1_234_567_890
        pub_mk.publish(markers_to_msg(markers, stamp, index=17))
        pub_img.publish(image_to_msg(frame.image, stamp, frame=XRAY_DETECTOR, index=17))
        assert _spin_until(ex, lambda: len(got) == 1)
        mask, st, idx = msg_to_image(got[0])
        assert (st, idx) == (stamp, 17)
        assert got[0].encoding == "mono8" and got[0].header.frame_id == "xray_detector#17"
        assert set(np.unique(mask)) <= {0, 255}
        assert dice(mask > 0, frame.mask) > 0.7
        assert not np.any((mask > 0) & frame.other_mask)  # the contralateral femur is not in it
        s = node.summary()
        assert s["method"] == "baseline" and s["received"] == 1 and s["published"] == 1
        assert s["isolated"] == 1 and s["dropped"] == 0
    finally:
        node.close()
        ex.shutdown()
        node.destroy_node()
        io.destroy_node()


def test_queue_is_bounded_and_drops_are_counted(ctx, session):
    node = _node(ctx, session, queue_size=2, isolate=False)
    gate = threading.Event()
    slow = node._segment

    def gated(image, index):
        gate.wait(5.0)
        return slow(image, index)

    node._segment = gated
    try:
        frame = synthetic_frame(64, seed=1)
        for i in range(8):
            node._on_image(image_to_msg(frame.image, 1000 + i, frame=XRAY_DETECTOR, index=i))
        time.sleep(0.1)
        gate.set()
        t_end = time.monotonic() + 10
        while time.monotonic() < t_end and (node.pending() or node.counts["segmented"] + node.counts["dropped"] < 8):
            time.sleep(0.05)
        s = node.summary()
        assert s["received"] == 8
        assert s["dropped"] >= 5 and s["segmented"] + s["dropped"] == 8
        assert s["max_queue"] <= 2 and len(s["dropped_indices"]) == s["dropped"]
        assert s["dropped_indices"] == sorted(s["dropped_indices"])  # oldest dropped first
    finally:
        node.close()
        node.destroy_node()


def test_worker_split_and_bad_parameters(ctx, session, monkeypatch):
    monkeypatch.delenv("FLUO_SEGMENT_MODEL", raising=False)
    node = _node(ctx, session, worker_index=1, worker_count=2)
    try:
        frame = synthetic_frame(32, seed=1)
        for i in range(4):
            node._on_image(image_to_msg(frame.image, 1000 + i, frame=XRAY_DETECTOR, index=i))
        assert node.counts["skipped_other_worker"] == 2
    finally:
        node.close()
        node.destroy_node()
    with pytest.raises(ValueError, match="method"):
        _node(ctx, session, method="magic")
    with pytest.raises(ValueError, match="model"):
        _node(ctx, session, method="nnunet")
