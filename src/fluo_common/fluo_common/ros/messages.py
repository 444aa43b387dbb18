"""Every conversion between ROS messages and the cores' plain types, in one module.

Metres on the wire, millimetres in the cores; stamps are integer nanoseconds in the cores. The
acquisition frame index travels in ``frame_id`` (see :mod:`fluo_common.frames`).
"""

from __future__ import annotations

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import PoseStamped, TransformStamped
from sensor_msgs.msg import CameraInfo, Image, TimeReference
from visualization_msgs.msg import Marker, MarkerArray

from fluo_common.camera import Intrinsics
from fluo_common.frames import MOCAP, join_frame_id, split_frame_id
from fluo_common.transforms import RigidTransform

__all__ = [
    "MARKER_DIAMETER_M",
    "camera_info_to_intrinsics",
    "image_to_msg",
    "intrinsics_to_camera_info",
    "markers_to_msg",
    "msg_to_image",
    "msg_to_markers",
    "ns_to_time",
    "pose_msg_to_transform",
    "time_reference_to_msg",
    "time_reference_to_ns",
    "time_to_ns",
    "transform_msg_to_transform",
    "transform_to_pose_msg",
    "transform_to_transform_msg",
]

MM_PER_M = 1000.0
MARKER_DIAMETER_M = 0.014
_ENCODINGS = {"mono8": np.uint8, "mono16": np.uint16}


def ns_to_time(stamp_ns: int) -> Time:
    """Integer nanoseconds -> ``builtin_interfaces/Time`` (negative stamps are refused)."""
    stamp_ns = int(stamp_ns)
    if stamp_ns < 0:
        raise ValueError(f"ROS time cannot be negative: {stamp_ns} ns")
    return Time(sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000)


def time_to_ns(t: Time) -> int:
    return int(t.sec) * 1_000_000_000 + int(t.nanosec)


# ---------------------------------------------------------------- markers
def markers_to_msg(
    markers_mm: dict[str, np.ndarray], stamp_ns: int, *, frame: str = MOCAP, index: int | None = None
) -> MarkerArray:
    """``{label: xyz mm}`` -> MarkerArray (one SPHERE per visible marker, ``ns`` = label, metres).

    Markers whose position contains NaN are occluded and left out: never sent as zeros.
    """
    stamp = ns_to_time(stamp_ns)
    frame_id = join_frame_id(frame, index)
    out = MarkerArray()
    for i, (label, xyz) in enumerate(markers_mm.items()):
        p = np.asarray(xyz, dtype=float).reshape(3)
        if not np.all(np.isfinite(p)):
            continue
        m = Marker()
        m.header.stamp = stamp
        m.header.frame_id = frame_id
        m.ns = label
        m.id = i
        m.type = Marker.SPHERE
        m.action = Marker.ADD
        m.pose.position.x, m.pose.position.y, m.pose.position.z = (float(v) / MM_PER_M for v in p)
        m.pose.orientation.w = 1.0
        m.scale.x = m.scale.y = m.scale.z = MARKER_DIAMETER_M
        m.color.r, m.color.g, m.color.b, m.color.a = 0.1, 0.8, 0.2, 1.0
        m.frame_locked = False
        out.markers.append(m)
    return out


def msg_to_markers(msg: MarkerArray) -> tuple[dict[str, np.ndarray], int | None, int | None]:
    """MarkerArray -> (``{label: xyz mm}``, stamp_ns, frame index). Stamp/index are None for an
    empty array. Duplicate labels are an error (a marker cannot be in two places)."""
    out: dict[str, np.ndarray] = {}
    stamp = index = None
    for m in msg.markers:
        if m.action != Marker.ADD:
            continue
        if m.ns in out:
            raise ValueError(f"MarkerArray holds label {m.ns!r} twice")
        p = m.pose.position
        out[m.ns] = np.array([p.x, p.y, p.z]) * MM_PER_M
        stamp = time_to_ns(m.header.stamp)
        index = split_frame_id(m.header.frame_id)[1]
    return out, stamp, index


# ---------------------------------------------------------------- images
def image_to_msg(image: np.ndarray, stamp_ns: int, *, frame: str, index: int | None = None) -> Image:
    """2-D uint8/uint16 array -> ``sensor_msgs/Image`` (mono8/mono16, little endian).

    Built from ``bytes`` (assigning an ndarray to ``data`` is ~60x slower, ENVIRONMENT.md).
    """
    a = np.asarray(image)
    if a.ndim != 2:
        raise ValueError(f"image must be 2-D (rows, columns), got shape {a.shape}")
    if a.dtype == np.uint8:
        enc = "mono8"
    elif a.dtype == np.uint16:
        enc = "mono16"
    else:
        raise ValueError(f"image dtype must be uint8 or uint16, got {a.dtype}")
    a = np.ascontiguousarray(a, dtype=a.dtype.newbyteorder("<"))
    msg = Image()
    msg.header.stamp = ns_to_time(stamp_ns)
    msg.header.frame_id = join_frame_id(frame, index)
    msg.height, msg.width = a.shape
    msg.encoding = enc
    msg.is_bigendian = 0
    msg.step = a.shape[1] * a.itemsize
    msg.data = a.tobytes()
    return msg


def msg_to_image(msg: Image) -> tuple[np.ndarray, int, int | None]:
    """``sensor_msgs/Image`` (mono8/mono16) -> (array (rows, columns), stamp_ns, frame index)."""
    if msg.encoding not in _ENCODINGS:
        raise ValueError(f"image encoding must be one of {', '.join(_ENCODINGS)}, got {msg.encoding!r}")
    dt = np.dtype(_ENCODINGS[msg.encoding]).newbyteorder(">" if msg.is_bigendian else "<")
    row_bytes = msg.width * dt.itemsize
    if msg.step < row_bytes or len(msg.data) != msg.step * msg.height:
        raise ValueError(
            f"image data has {len(msg.data)} bytes, expected step*height = {msg.step}*{msg.height}"
        )
    buf = np.frombuffer(bytes(msg.data) if not isinstance(msg.data, (bytes, bytearray, memoryview))
                        else msg.data, dtype=np.uint8).reshape(msg.height, msg.step)[:, :row_bytes]
    arr = np.ascontiguousarray(buf).view(dt).reshape(msg.height, msg.width).astype(dt.newbyteorder("="))
    return arr, time_to_ns(msg.header.stamp), split_frame_id(msg.header.frame_id)[1]


# ---------------------------------------------------------------- poses
def transform_to_pose_msg(T: RigidTransform, stamp_ns: int, *, index: int | None = None) -> PoseStamped:
    """``T_a_from_b`` -> PoseStamped in frame ``a``: the pose of frame ``b`` expressed in ``a``, metres."""
    msg = PoseStamped()
    msg.header.stamp = ns_to_time(stamp_ns)
    msg.header.frame_id = join_frame_id(T.to_frame, index)
    p = T.t_mm / MM_PER_M
    msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = (float(v) for v in p)
    q = T.as_quaternion()
    o = msg.pose.orientation
    o.x, o.y, o.z, o.w = (float(v) for v in q)
    return msg


def pose_msg_to_transform(msg: PoseStamped, *, child_frame: str) -> tuple[RigidTransform, int, int | None]:
    """PoseStamped -> (``T_{frame}_from_{child_frame}``, stamp_ns, index)."""
    frame, index = split_frame_id(msg.header.frame_id)
    p, o = msg.pose.position, msg.pose.orientation
    T = RigidTransform.from_quaternion(
        [o.x, o.y, o.z, o.w], np.array([p.x, p.y, p.z]) * MM_PER_M, to_frame=frame, from_frame=child_frame
    )
    return T, time_to_ns(msg.header.stamp), index


def transform_to_transform_msg(T: RigidTransform, stamp_ns: int) -> TransformStamped:
    """``T_a_from_b`` -> TransformStamped with ``frame_id = a``, ``child_frame_id = b`` (tf's meaning)."""
    msg = TransformStamped()
    msg.header.stamp = ns_to_time(stamp_ns)
    msg.header.frame_id = T.to_frame
    msg.child_frame_id = T.from_frame
    tr = msg.transform.translation
    tr.x, tr.y, tr.z = (float(v) for v in T.t_mm / MM_PER_M)
    r = msg.transform.rotation
    r.x, r.y, r.z, r.w = (float(v) for v in T.as_quaternion())
    return msg


def transform_msg_to_transform(msg: TransformStamped) -> tuple[RigidTransform, int]:
    tr, r = msg.transform.translation, msg.transform.rotation
    T = RigidTransform.from_quaternion(
        [r.x, r.y, r.z, r.w], np.array([tr.x, tr.y, tr.z]) * MM_PER_M,
        to_frame=msg.header.frame_id, from_frame=msg.child_frame_id,
    )
    return T, time_to_ns(msg.header.stamp)


# ---------------------------------------------------------------- time references
def time_reference_to_msg(
    stamp_ns: int, *, time_ref_ns: int | None = None, source: str = "", frame: str = ""
) -> TimeReference:
    """An event at ``stamp_ns`` (``header.stamp``); ``time_ref`` defaults to the same instant."""
    msg = TimeReference()
    msg.header.stamp = ns_to_time(stamp_ns)
    msg.header.frame_id = frame
    msg.time_ref = ns_to_time(stamp_ns if time_ref_ns is None else time_ref_ns)
    msg.source = source
    return msg


def time_reference_to_ns(msg: TimeReference) -> tuple[int, int, str]:
    """-> (header stamp ns, time_ref ns, source)."""
    return time_to_ns(msg.header.stamp), time_to_ns(msg.time_ref), msg.source


# ---------------------------------------------------------------- camera info
def intrinsics_to_camera_info(
    intr: Intrinsics, stamp_ns: int = 0, *, frame: str = "xray_detector"
) -> CameraInfo:
    """Intrinsics -> CameraInfo (zero distortion, flat panel, thesis 2.1.3)."""
    msg = CameraInfo()
    msg.header.stamp = ns_to_time(stamp_ns)
    msg.header.frame_id = frame
    msg.width, msg.height = int(intr.width_px), int(intr.height_px)
    msg.distortion_model = "plumb_bob"
    msg.d = [0.0] * 5
    msg.k = [float(v) for v in intr.K.reshape(-1)]
    msg.r = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    P = np.zeros((3, 4))
    P[:, :3] = intr.K
    msg.p = [float(v) for v in P.reshape(-1)]
    return msg


def camera_info_to_intrinsics(msg: CameraInfo) -> Intrinsics:
    """CameraInfo -> Intrinsics; refuses non-zero distortion (our model has none)."""
    if any(abs(float(v)) > 1e-12 for v in msg.d):
        raise ValueError(f"CameraInfo carries distortion {list(msg.d)}; the X-ray model has none")
    K = np.asarray(msg.k, dtype=float).reshape(3, 3)
    return Intrinsics.from_K(K, width_px=msg.width, height_px=msg.height)
