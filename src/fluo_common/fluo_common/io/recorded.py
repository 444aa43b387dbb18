"""What a recording holds, read back without ROS: the graph's segmentation masks.

One reader for every stage that scores or draws the masks the graph published (``fluo eval register --masks``,
the report of ``fluo demo``): ``/segment/mask`` of an MCAP file recorded by ``fluo run --record``, decoded by
the ``mcap_ros2`` reader (pure Python, no rclpy), by acquisition index (``frame_id`` ``<frame>#<index>``).
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np

from fluo_common.frames import split_frame_id

__all__ = ["MASK_TOPIC", "segment_masks_from_bag"]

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
