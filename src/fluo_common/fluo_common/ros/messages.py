"""Every conversion between ROS messages and the cores' plain types, in one module.

Metres on the wire, millimetres in the cores; stamps are integer nanoseconds in the cores. The
acquisition frame index travels in ``frame_id`` (see :mod:`fluo_common.frames`).
"""

from __future__ import annotations

import functools
import math
import struct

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
    "image_cdr_header",
    "image_cdr_restamp",
    "image_to_cdr",
    "image_to_msg",
    "intrinsics_to_camera_info",
    "markers_from_cdr",
    "markers_to_cdr",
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


# ---------------------------------------------------------------- markers, serialised (CDR)
# /mocap/markers runs at 100 Hz: building the MarkerArray objects and letting rclpy serialise them costs
# ~2-3 ms a frame, and every subscriber pays ~3 ms more to deserialise ~40 nested Marker objects. These
# two functions write and read the CDR bytes of the same MarkerArray directly (publish the bytes with
# ``publisher.publish(data)``; subscribe with ``raw=True``). Byte-for-byte what rclpy writes for
# :func:`markers_to_msg` (tests/test_replay_nodes.py checks it); they parse any MarkerArray.
# Layout: XCDR1 little endian (encapsulation 00 01 00 00), each primitive aligned to its size counted
# from the end of the 4-byte encapsulation header, strings as uint32 length (with the NUL) + bytes + NUL.

_CDR_LE = b"\x00\x01\x00\x00"
_U32 = struct.Struct("<I")
_I32x3 = struct.Struct("<iii")
_STAMP = struct.Struct("<iI")
_POSE_TO_FLAG = struct.Struct("<10d4fiI?")  # pose (7), scale (3), color (4 f32), lifetime, frame_locked
_POS = struct.Struct("<3d")
_MARKER_COLOR = (0.1, 0.8, 0.2, 1.0)


def _cdr_string(text: str) -> bytes:
    """uint32 length + bytes + NUL, padded to 4 (callers keep 4-byte alignment; only right when the
    next field is 4-byte aligned)."""
    b = text.encode()
    out = _U32.pack(len(b) + 1) + b + b"\x00"
    return out + b"\x00" * (-len(out) % 4)


def _marker_tail() -> bytes:
    """The fields after ``frame_locked`` for a marker with every later field empty (markers_to_msg's),
    starting 1 byte past a 4-byte boundary (true: the fixed block starts 8-aligned and is 105 bytes)."""
    empty = _cdr_string("")
    zero = _U32.pack(0)
    return (b"\x00" * 3 + zero + zero + empty          # pad, points[], colors[], texture_resource
            + _STAMP.pack(0, 0) + empty + empty + zero   # texture: header, format, data[]
            + zero + empty + empty                       # uv_coordinates[], text, mesh_resource
            + empty + zero                               # mesh_file: filename, data[]
            + b"\x00")                                   # mesh_use_embedded_materials


_TAIL = _marker_tail()
_TYPE_ACTION = (Marker.SPHERE, Marker.ADD)


def markers_to_cdr(
    markers_mm: dict[str, np.ndarray], stamp_ns: int, *, frame: str = MOCAP, index: int | None = None
) -> bytes:
    """The serialised (CDR) ``markers_to_msg(markers_mm, stamp_ns, frame=, index=)``, ~15x faster.

    Returns bytes that rclpy's ``deserialize_message`` reads as that message (publish them as they
    are; padding bytes are zero where rclpy leaves them undefined).
    """
    stamp = ns_to_time(stamp_ns)
    head = _STAMP.pack(stamp.sec, stamp.nanosec) + _cdr_string(join_frame_id(frame, index))
    parts = [_CDR_LE, b""]
    n = 0
    off = 4  # bytes after the encapsulation header once the count is written
    pack, d, isfinite = _POSE_TO_FLAG.pack, MARKER_DIAMETER_M, math.isfinite
    for i, (label, xyz) in enumerate(markers_mm.items()):
        x, y, z = (float(v) for v in np.asarray(xyz, dtype=float).reshape(3))
        if not (isfinite(x) and isfinite(y) and isfinite(z)):
            continue
        pre = b"\x00" * (-off % 4) + head + _label_block(label, i)
        off += len(pre)
        pad8 = b"\x00" * (-off % 8)
        parts.append(b"".join((pre, pad8, pack(x / MM_PER_M, y / MM_PER_M, z / MM_PER_M, 0.0, 0.0, 0.0, 1.0,
                                                d, d, d, *_MARKER_COLOR, 0, 0, False), _TAIL)))
        off += len(pad8) + _POSE_TO_FLAG.size + len(_TAIL)
        n += 1
    parts[1] = _U32.pack(n)
    return b"".join(parts)


@functools.lru_cache(maxsize=4096)
def _label_block(label: str, i: int) -> bytes:
    """``ns`` (the label), ``id``, ``type``, ``action`` of marker ``i``: the same in every frame."""
    return _cdr_string(label) + _I32x3.pack(i, *_TYPE_ACTION)


_HEAD = struct.Struct("<iII")  # header.stamp (sec, nanosec), then the length of header.frame_id


def _skip_marker_tail(buf, pos: int) -> int:
    """Position after the fields that follow ``frame_locked`` (any content), from ``pos`` just past it."""
    u32 = _U32.unpack_from

    def seq(pos: int, item: int, align: int) -> int:
        pos += -(pos - 4) % 4
        n = u32(buf, pos)[0]
        pos += 4
        if n:
            pos += -(pos - 4) % align
            pos += n * item
        return pos

    def string(pos: int) -> int:
        pos += -(pos - 4) % 4
        return pos + 4 + u32(buf, pos)[0]

    pos = seq(pos, 24, 8)          # points: Point (3 float64)
    pos = seq(pos, 16, 4)          # colors: ColorRGBA (4 float32)
    pos = string(pos)              # texture_resource
    pos += -(pos - 4) % 4
    pos = string(pos + 8)          # texture.header: stamp, frame_id
    pos = string(pos)              # texture.format
    pos = seq(pos, 1, 1)           # texture.data
    pos = seq(pos, 8, 4)           # uv_coordinates: (u, v) float32
    pos = string(pos)              # text
    pos = string(pos)              # mesh_resource
    pos = string(pos)              # mesh_file.filename
    pos = seq(pos, 1, 1)           # mesh_file.data
    return pos + 1                 # mesh_use_embedded_materials


def markers_from_cdr(data) -> tuple[dict[str, np.ndarray], int | None, int | None]:
    """:func:`msg_to_markers` of the serialised MarkerArray ``data`` (bytes from a ``raw=True``
    subscription), without building the message objects.

    Same results and errors as ``msg_to_markers(deserialize_message(data, MarkerArray))``; data that
    is not little-endian XCDR1 (rare) goes through rclpy's deserialiser.
    """
    if not isinstance(data, bytes):
        data = bytes(data)
    if len(data) < 8 or data[:4] != _CDR_LE:
        from rclpy.serialization import deserialize_message

        return msg_to_markers(deserialize_message(data, MarkerArray))
    out: dict[str, np.ndarray] = {}
    last = None  # (sec, nanosec, frame_id bytes) of the last ADD marker
    head, u32, i3, pos3 = _HEAD.unpack_from, _U32.unpack_from, _I32x3.unpack_from, _POS.unpack_from
    tail = _TAIL[3:]  # our own encoding after the 3 padding bytes: skipped by one comparison
    n_tail = len(_TAIL)
    block = _POSE_TO_FLAG.size
    add = Marker.ADD
    try:
        pos = 8
        for _ in range(u32(data, 4)[0]):
            pos += -(pos - 4) % 4
            sec, nsec, n = head(data, pos)
            frame_id = data[pos + 12:pos + 11 + n]
            pos += 12 + n
            pos += -(pos - 4) % 4
            n = u32(data, pos)[0]
            ns = data[pos + 4:pos + 3 + n]
            pos += 4 + n
            pos += -(pos - 4) % 4
            action = i3(data, pos)[2]
            pos += 12
            pos += -(pos - 4) % 8
            xyz = pos3(data, pos)
            pos += block
            if data[pos + 3:pos + n_tail] == tail:
                pos += n_tail
            else:
                pos = _skip_marker_tail(data, pos)
            if action != add:
                continue
            label = ns.decode()
            if label in out:
                raise ValueError(f"MarkerArray holds label {label!r} twice")
            out[label] = np.array(xyz) * MM_PER_M
            last = (sec, nsec, frame_id)
    except (struct.error, UnicodeDecodeError) as exc:
        raise ValueError(f"malformed MarkerArray CDR ({len(data)} bytes): {exc}") from None
    if pos > len(data):
        raise ValueError(f"malformed MarkerArray CDR: {len(data)} bytes, fields need {pos}")
    if last is None:
        return out, None, None
    try:
        frame_id = last[2].decode()
    except UnicodeDecodeError as exc:
        raise ValueError(f"malformed MarkerArray CDR: frame_id {exc}") from None
    return out, int(last[0]) * 1_000_000_000 + int(last[1]), split_frame_id(frame_id)[1]


# ---------------------------------------------------------------- images
def _mono_image(image: np.ndarray) -> tuple[np.ndarray, str]:
    """A 2-D uint8/uint16 array as contiguous little-endian pixels and its encoding."""
    a = np.asarray(image)
    if a.ndim != 2:
        raise ValueError(f"image must be 2-D (rows, columns), got shape {a.shape}")
    if a.dtype == np.uint8:
        enc = "mono8"
    elif a.dtype == np.uint16:
        enc = "mono16"
    else:
        raise ValueError(f"image dtype must be uint8 or uint16, got {a.dtype}")
    return np.ascontiguousarray(a, dtype=a.dtype.newbyteorder("<")), enc


def image_to_msg(image: np.ndarray, stamp_ns: int, *, frame: str, index: int | None = None) -> Image:
    """2-D uint8/uint16 array -> ``sensor_msgs/Image`` (mono8/mono16, little endian).

    Built from ``bytes`` (assigning an ndarray to ``data`` is ~60x slower, ENVIRONMENT.md).
    """
    a, enc = _mono_image(image)
    msg = Image()
    msg.header.stamp = ns_to_time(stamp_ns)
    msg.header.frame_id = join_frame_id(frame, index)
    msg.height, msg.width = a.shape
    msg.encoding = enc
    msg.is_bigendian = 0
    msg.step = a.shape[1] * a.itemsize
    msg.data = a.tobytes()
    return msg


def image_to_cdr(image: np.ndarray, stamp_ns: int, *, frame: str, index: int | None = None) -> bytes:
    """The serialised (CDR) ``image_to_msg(image, stamp_ns, frame=, index=)``: one copy of the pixels
    (a 1296x1328 mono16 frame: ~0.5 ms instead of ~5 ms to build the message and let rclpy serialise
    it). Publish the bytes with ``publisher.publish(data)``."""
    a, enc = _mono_image(image)
    stamp = ns_to_time(stamp_ns)
    head = _CDR_LE + _STAMP.pack(stamp.sec, stamp.nanosec) + _cdr_string(join_frame_id(frame, index))
    rows, cols = a.shape
    # height, width, encoding (no padding: a uint8 follows), is_bigendian, padding, step, data length
    e = enc.encode()
    rest = _U32.pack(rows) + _U32.pack(cols) + _U32.pack(len(e) + 1) + e + b"\x00\x00"
    rest += b"\x00" * (-(len(head) + len(rest) - 4) % 4) + _U32.pack(cols * a.itemsize) + _U32.pack(a.nbytes)
    return b"".join((head, rest, memoryview(a).cast("B")))


def image_cdr_header(data) -> tuple[int, str, int]:
    """(stamp_ns, frame_id, header length in bytes) of a serialised ``sensor_msgs/Image``, read
    without copying the pixels. Raises ValueError on data that is not little-endian XCDR1."""
    buf = memoryview(data)
    if len(buf) < 16 or bytes(buf[:4]) != _CDR_LE:
        raise ValueError("not a little-endian CDR sensor_msgs/Image")
    sec, nsec = _STAMP.unpack_from(buf, 4)
    n = _U32.unpack_from(buf, 12)[0]
    end = 16 + n
    if n < 1 or end > len(buf):
        raise ValueError(f"malformed sensor_msgs/Image CDR: frame_id of {n} bytes in {len(buf)}")
    frame_id = bytes(buf[16:end - 1]).decode()
    end += -(end - 4) % 4
    return int(sec) * 1_000_000_000 + int(nsec), frame_id, end


def image_cdr_restamp(data, stamp_ns: int, frame_id: str) -> bytes:
    """A serialised ``sensor_msgs/Image`` with a new ``header`` (stamp, frame_id), the rest as is.

    Everything after the header is at most 4-byte aligned, so the body moves unchanged (one copy)."""
    _, _, end = image_cdr_header(data)
    stamp = ns_to_time(stamp_ns)
    head = _CDR_LE + _STAMP.pack(stamp.sec, stamp.nanosec) + _cdr_string(frame_id)
    return b"".join((head, memoryview(data)[end:]))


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
