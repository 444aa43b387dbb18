"""What a recording holds, read back without ROS: the graph's segmentation masks and bone poses.

One reader for every stage that scores or draws what the graph published (``fluo eval register --masks``
and ``--bag``, the report of ``fluo demo``): ``/segment/mask``, ``/init/pose`` and ``/register/pose`` of an
MCAP file recorded by ``fluo run --record``, decoded by the ``mcap_ros2`` reader (pure Python, no rclpy), by
acquisition index (``frame_id`` ``<frame>#<index>``).
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np

from fluo_common.constants import MM_PER_M, NS_PER_S
from fluo_common.frames import split_frame_id
from fluo_common.transforms import RigidTransform

__all__ = ["MASK_TOPIC", "poses_from_bag", "segment_masks_from_bag"]

#: The graph's segmentation masks (mono8, nonzero = femur).
MASK_TOPIC = "/segment/mask"


def segment_masks_from_bag(path: str | Path, indices: Iterable[int] | None = None) -> dict[int, np.ndarray]:
    """The ``/segment/mask`` messages of a recording, by acquisition index.

    Parameters
    ----------
    path : str or Path
        An MCAP file recorded by ``fluo run --record``.
    indices : iterable of int, optional
        Acquisition indices wanted (default: all); messages of other frames, without an index or not
        ``mono8`` are skipped.

    Returns
    -------
    dict of int -> ndarray of bool, shape (rows, cols)
        Empty when the recording has no such message.

    Raises
    ------
    ValueError
        The file is not a readable MCAP recording (named in the message).
    """
    from mcap_ros2.reader import read_ros2_messages

    want = None if indices is None else {int(i) for i in indices}
    out: dict[int, np.ndarray] = {}
    try:
        for m in read_ros2_messages(str(path), topics=[MASK_TOPIC]):
            msg = m.ros_msg
            _, index = split_frame_id(msg.header.frame_id)
            if index is None or msg.encoding != "mono8" or (want is not None and int(index) not in want):
                continue
            a = np.frombuffer(bytes(msg.data), np.uint8).reshape(msg.height, msg.step)[:, :msg.width]
            out[int(index)] = a > 0
    except Exception as exc:  # a truncated or foreign file
        raise ValueError(f"{path}: not a readable MCAP recording ({exc.__class__.__name__}: {exc})") from None
    return out


def poses_from_bag(path: str | Path, topic: str) -> dict[int, tuple[int, RigidTransform]]:
    """The ``geometry_msgs/PoseStamped`` messages of one topic (``/init/pose``, ``/register/pose``), by
    acquisition index.

    Parameters
    ----------
    path : str or Path
        An MCAP file recorded by ``fluo run --record``.
    topic : str

    Returns
    -------
    dict of int -> (int, RigidTransform)
        The stamp (ns) and ``T_{frame}_from_bone`` (mm; the frame is the message's, ``cam`` for the
        graph's poses). Messages without an index are skipped; a frame published twice keeps the last.

    Raises
    ------
    ValueError
        The file is not a readable MCAP recording (named in the message).
    """
    from mcap_ros2.reader import read_ros2_messages

    out: dict[int, tuple[int, RigidTransform]] = {}
    try:
        for m in read_ros2_messages(str(path), topics=[topic]):
            msg = m.ros_msg
            frame, index = split_frame_id(msg.header.frame_id)
            if index is None:
                continue
            p, o = msg.pose.position, msg.pose.orientation
            stamp = int(msg.header.stamp.sec) * NS_PER_S + int(msg.header.stamp.nanosec)
            out[int(index)] = (stamp, RigidTransform.from_quaternion(
                [o.x, o.y, o.z, o.w], np.array([p.x, p.y, p.z]) * MM_PER_M, to_frame=frame, from_frame="bone"))
    except Exception as exc:  # a truncated or foreign file
        raise ValueError(f"{path}: not a readable MCAP recording ({exc.__class__.__name__}: {exc})") from None
    return out
