"""Frame names and where the acquisition frame index travels.

The acquisition frame index of a fluoroscopy frame is kept from replay to every output. On the wire
it travels in ``header.frame_id`` after a ``#``: ``"xray_detector#17"``, ``"cam#17"``, and in every
Marker header of a MarkerArray (``"mocap#17"``). For ``/mocap/markers`` the number is the C3D frame
number; on ``/fluoro/exposure`` the pulse index is written in ``source`` as ``"pulse#12"``; on
``/sync/*`` and later topics it is the fluoroscopy acquisition index. A frame id without ``#`` has no
index.
"""

from __future__ import annotations

__all__ = [
    "BONE",
    "CAM",
    "CAM_CV",
    "MOCAP",
    "XRAY_DETECTOR",
    "join_frame_id",
    "split_frame_id",
]

MOCAP = "mocap"
CAM = "cam"
CAM_CV = "cam_cv"
BONE = "bone"
XRAY_DETECTOR = "xray_detector"


def join_frame_id(frame: str, index: int | None) -> str:
    """``"frame#index"``, or just ``frame`` when ``index`` is None."""
    if "#" in frame:
        raise ValueError(f"frame name {frame!r} must not contain '#'")
    if index is None:
        return frame
    if int(index) != index or index < 0:
        raise ValueError(f"frame index must be a non-negative integer, got {index!r}")
    return f"{frame}#{int(index)}"


def split_frame_id(frame_id: str) -> tuple[str, int | None]:
    """Inverse of :func:`join_frame_id`."""
    frame, sep, idx = frame_id.partition("#")
    if not sep:
        return frame, None
    if not idx.isdigit():
        raise ValueError(f"frame id {frame_id!r} has a malformed index after '#'")
    return frame, int(idx)
