"""``fluo_common.io.recorded``: the graph's masks read back from an MCAP recording (one reader for the
registration's ``--masks`` and the demo report)."""

from __future__ import annotations

import numpy as np
import pytest

import fluo_common.ros  # noqa: F401  (AMENT_PREFIX_PATH for the message definitions)
from fluo_common.io.recorded import segment_masks_from_bag
from fluo_common.ros.messages import image_to_cdr


def _bag(path, masks: dict[int, np.ndarray]):
    from fluo_mocap_bringup.bag.schema import msg_definition, share_dirs_from_env
    from fluo_mocap_bringup.bag.writer import BagWriter, WriterConfig

    w = BagWriter(path, WriterConfig())
    t = "sensor_msgs/msg/Image"
    w.add_topic("/segment/mask", t, msg_definition(t, share_dirs_from_env()))
    w.add_topic("/fluoro/image", t, msg_definition(t, share_dirs_from_env()))
    for k, (i, m) in enumerate(sorted(masks.items())):
        stamp = 1_000_000_000 + k * 66_666_667
        w.write("/segment/mask", image_to_cdr(m.astype(np.uint8) * 255, stamp, frame="xray_detector", index=i), stamp)
        w.write("/fluoro/image", image_to_cdr(np.full(m.shape, 7, np.uint16), stamp, frame="xray_detector", index=i),
                stamp)
    w.close()
    return path


def test_masks_by_acquisition_index_and_only_those_asked(tmp_path):
    rng = np.random.default_rng(1)
    masks = {i: rng.random((9, 13)) > 0.5 for i in (3, 4, 8)}
    bag = _bag(tmp_path / "r.mcap", masks)
    got = segment_masks_from_bag(bag)
    assert sorted(got) == [3, 4, 8]
    for i, m in masks.items():
        assert got[i].dtype == bool and got[i].shape == (9, 13) and np.array_equal(got[i], m)
    assert sorted(segment_masks_from_bag(bag, [4, 5])) == [4]


def test_a_file_that_is_not_a_recording_is_named(tmp_path):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file at all")
    with pytest.raises(ValueError, match=r"bad\.mcap: not a readable MCAP recording"):
        segment_masks_from_bag(bad)


def test_poses_by_acquisition_index_in_millimetres(tmp_path):
    from rclpy.serialization import serialize_message

    from fluo_common.io.recorded import poses_from_bag
    from fluo_common.ros.messages import transform_to_pose_msg
    from fluo_common.transforms import RigidTransform
    from fluo_mocap_bringup.bag.schema import msg_definition, share_dirs_from_env
    from fluo_mocap_bringup.bag.writer import BagWriter, WriterConfig

    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    poses = {k: RigidTransform(R, np.array([10.0 * k, 1100.0, -5.5]), "cam", "bone") for k in (2, 7)}
    bag = tmp_path / "p.mcap"
    w = BagWriter(bag, WriterConfig())
    t = "geometry_msgs/msg/PoseStamped"
    w.add_topic("/register/pose", t, msg_definition(t, share_dirs_from_env()))
    w.add_topic("/init/pose", t, msg_definition(t, share_dirs_from_env()))
    for k, T in poses.items():
        stamp = 1_000_000_000 + k * 66_666_667
        w.write("/register/pose", serialize_message(transform_to_pose_msg(T, stamp, index=k)), stamp)
    w.write("/init/pose", serialize_message(transform_to_pose_msg(poses[2], 5, index=2)), 5)
    w.close()
    got = poses_from_bag(bag, "/register/pose")
    assert sorted(got) == [2, 7]
    for k, T in poses.items():
        stamp, back = got[k]
        assert stamp == 1_000_000_000 + k * 66_666_667 and back.to_frame == "cam" and back.from_frame == "bone"
        dt, dr = back.distance_to(T)
        assert dt < 1e-9 and dr < 1e-9  # metres on the wire, mm back
    assert sorted(poses_from_bag(bag, "/init/pose")) == [2] and poses_from_bag(bag, "/calib/camera") == {}
    (tmp_path / "junk.mcap").write_bytes(b"no")
    with pytest.raises(ValueError, match="not a readable MCAP recording"):
        poses_from_bag(tmp_path / "junk.mcap", "/register/pose")
