"""Round trips of every ROS message conversion in fluo_common.ros.messages (metres <-> mm, ns stamps)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fluo_common.camera import Intrinsics
from fluo_common.ros.messages import (
    camera_from_msg,
    camera_info_to_intrinsics,
    camera_to_msg,
    image_to_msg,
    intrinsics_to_camera_info,
    markers_to_msg,
    msg_to_image,
    msg_to_markers,
    ns_to_time,
    pose_msg_to_transform,
    time_reference_to_msg,
    time_reference_to_ns,
    time_to_ns,
    transform_msg_to_transform,
    transform_to_pose_msg,
    transform_to_transform_msg,
)
from fluo_common.topics import TOPICS, topic
from fluo_common.transforms import RigidTransform


def test_time_round_trip():
    for ns in (0, 1, 999_999_999, 1_000_000_000, 1_734_000_123_456_789):
        assert time_to_ns(ns_to_time(ns)) == ns
    with pytest.raises(ValueError, match="negative"):
        ns_to_time(-1)


def test_markers_round_trip_metres_on_the_wire_and_occlusion_absent():
    markers = {"LKNE": np.array([100.0, 200.0, 500.0]), "LKNM": np.array([np.nan] * 3),
               "LTHI": np.array([-1.5, 0.25, 700.0])}
    msg = markers_to_msg(markers, 1_500_000_000, index=42)
    assert [m.ns for m in msg.markers] == ["LKNE", "LTHI"]  # occluded marker is absent, never (0, 0, 0)
    assert msg.markers[0].pose.position.z == pytest.approx(0.5)
    assert msg.markers[0].header.frame_id == "mocap#42"
    back, stamp, index = msg_to_markers(msg)
    assert stamp == 1_500_000_000 and index == 42
    assert set(back) == {"LKNE", "LTHI"}
    for k in back:
        assert np.allclose(back[k], markers[k], atol=1e-9)


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_image_round_trip(dtype):
    a = (np.arange(12 * 7).reshape(12, 7) * 997 % np.iinfo(dtype).max).astype(dtype)
    msg = image_to_msg(a, 123, frame="xray_detector", index=5)
    assert msg.encoding == ("mono8" if dtype == np.uint8 else "mono16")
    assert msg.step == 7 * a.itemsize
    back, stamp, index = msg_to_image(msg)
    assert back.dtype == dtype and np.array_equal(back, a) and stamp == 123 and index == 5


def test_image_refuses_bad_input():
    with pytest.raises(ValueError, match="2-D"):
        image_to_msg(np.zeros((2, 2, 3), np.uint8), 0, frame="x")
    with pytest.raises(ValueError, match="dtype"):
        image_to_msg(np.zeros((2, 2), np.float32), 0, frame="x")
    msg = image_to_msg(np.zeros((4, 4), np.uint16), 0, frame="x")
    msg.data = bytes(10)
    with pytest.raises(ValueError, match="bytes"):
        msg_to_image(msg)
    msg.encoding = "rgb8"
    with pytest.raises(ValueError, match="encoding"):
        msg_to_image(msg)


def test_pose_and_transform_round_trip():
    rng = np.random.default_rng(7)
    T = RigidTransform(Rotation.random(random_state=rng).as_matrix(), [12.5, 1100.0, -30.25], "cam", "bone")
    pm = transform_to_pose_msg(T, 77, index=3)
    assert pm.header.frame_id == "cam#3" and pm.pose.position.y == pytest.approx(1.1)
    T2, stamp, idx = pose_msg_to_transform(pm, child_frame="bone")
    assert (stamp, idx) == (77, 3)
    assert np.allclose(T2.as_matrix(), T.as_matrix(), atol=1e-9)
    tm = transform_to_transform_msg(T.inverse().relabel(to_frame="mocap"), 88)
    assert (tm.header.frame_id, tm.child_frame_id) == ("mocap", "cam")
    T3, stamp3 = transform_msg_to_transform(tm)
    assert stamp3 == 88 and T3.name == "T_mocap_from_cam"
    assert np.allclose(T3.as_matrix(), T.inverse().as_matrix(), atol=1e-9)


def test_calibrated_camera_round_trip_carries_the_pose_in_metres():
    rng = np.random.default_rng(11)
    R = Rotation.random(random_state=rng).as_matrix()
    source_mm = np.array([1250.0, -340.5, 980.25])  # X-ray source in the MoCap frame
    T_mocap_from_cam = RigidTransform(R, source_mm, "mocap", "cam")
    T_cam_from_mocap = T_mocap_from_cam.inverse()
    msg = camera_to_msg(T_cam_from_mocap, 5_000_000_007)
    # on the wire: the camera pose in the MoCap frame (tf's meaning), metres
    assert (msg.header.frame_id, msg.child_frame_id) == ("mocap", "cam")
    tr = msg.transform.translation
    np.testing.assert_allclose([tr.x, tr.y, tr.z], source_mm / 1000.0, atol=1e-12)
    back, stamp = camera_from_msg(msg)
    assert stamp == 5_000_000_007 and back.name == "T_cam_from_mocap"
    np.testing.assert_allclose(back.as_matrix(), T_cam_from_mocap.as_matrix(), atol=1e-9)
    p_mocap = np.array([100.0, 200.0, 300.0])
    np.testing.assert_allclose(back.apply(p_mocap), T_cam_from_mocap.apply(p_mocap), atol=1e-9)
    assert time_to_ns(camera_to_msg(T_cam_from_mocap, -5).header.stamp) == 0  # before the clock: 0


def test_calibrated_camera_refuses_other_frames():
    T = RigidTransform.identity("cam", "mocap")
    with pytest.raises(ValueError, match="T_cam_from_mocap"):
        camera_to_msg(T.inverse(), 0)
    msg = camera_to_msg(T, 0)
    msg.header.frame_id = "world"
    with pytest.raises(ValueError, match="frame_id 'world'"):
        camera_from_msg(msg)


def test_time_reference_round_trip():
    msg = time_reference_to_msg(5_000_000_123, time_ref_ns=4_000_000_000, source="pulse#3")
    assert time_reference_to_ns(msg) == (5_000_000_123, 4_000_000_000, "pulse#3")


def test_camera_info_round_trip():
    intr = Intrinsics.from_sid(sid_mm=1400.0, pixel_spacing_mm=0.32, width_px=324, height_px=332)
    msg = intrinsics_to_camera_info(intr, 10)
    assert msg.width == 324 and msg.k[0] == pytest.approx(4375.0)
    assert camera_info_to_intrinsics(msg) == intr
    msg.d = [0.1, 0.0, 0.0, 0.0, 0.0]
    with pytest.raises(ValueError, match="distortion"):
        camera_info_to_intrinsics(msg)


def test_contract_types_exist_and_lookup_errors_list_topics():
    import importlib

    for spec in TOPICS.values():
        pkg, kind, name = spec.type_name.split("/")
        assert kind == "msg"
        assert hasattr(importlib.import_module(f"{pkg}.msg"), name), spec.type_name
    assert topic("/sync/image").rate_hz == 15.0
    assert topic("/calib/camera").qos.durability == "transient_local"
    with pytest.raises(KeyError, match="/mocap/markers"):
        topic("/nope")


# ---------------------------------------------------------------- serialised images made before their pixels
@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
@pytest.mark.parametrize("index", [None, 7, 123456])
def test_image_cdr_is_image_to_cdr_once_filled(dtype, index):
    from fluo_common.ros.messages import ImageCdr, image_to_cdr

    rng = np.random.default_rng(3)
    img = rng.integers(0, np.iinfo(dtype).max, size=(13, 11), dtype=dtype)
    m = ImageCdr(img.shape, dtype, 5_000_000_123, frame="xray_detector", index=index)
    assert m.pixels.shape == img.shape and m.pixels.dtype == img.dtype and m.pixels.flags.writeable
    m.pixels[:] = img
    data = m.data()
    assert type(data) is bytes and data == image_to_cdr(img, 5_000_000_123, frame="xray_detector", index=index)
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import Image

    back, stamp, idx = msg_to_image(deserialize_message(data, Image))
    assert np.array_equal(back, img) and stamp == 5_000_000_123 and idx == index


def test_image_cdr_without_the_c_api_builds_the_bytes_from_an_array(monkeypatch):
    import fluo_common.ros.messages as messages

    monkeypatch.setattr(messages, "_NEW_BYTES", None)
    img = np.arange(12, dtype=np.uint16).reshape(3, 4)
    m = messages.ImageCdr(img.shape, np.uint16, 9, frame="a", index=2)
    m.pixels[:] = img
    assert m.data() == messages.image_to_cdr(img, 9, frame="a", index=2)
    with pytest.raises(ValueError, match="uint8 or uint16"):
        messages.ImageCdr((2, 2), np.int16, 0, frame="a")
