"""Every conversion between ROS messages and the cores' plain types, in one module.

Metres on the wire, millimetres in the cores; stamps are integer nanoseconds in the cores. The
acquisition frame index travels in ``frame_id`` (see :mod:`fluo_common.frames`).
"""

from __future__ import annotations

import ctypes
import functools
import struct
import sys

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import PoseStamped, TransformStamped
from sensor_msgs.msg import CameraInfo, Image, TimeReference
from visualization_msgs.msg import Marker, MarkerArray

from fluo_common.camera import Intrinsics
from fluo_common.constants import MM_PER_M, NS_PER_S
from fluo_common.frames import CAM, MOCAP, join_frame_id, split_frame_id
from fluo_common.transforms import RigidTransform

__all__ = [
    "MARKER_DIAMETER_M",
    "ImageCdr",
    "camera_from_msg",
    "camera_info_to_intrinsics",
    "camera_to_msg",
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

MARKER_DIAMETER_M = 0.014
_ENCODINGS = {"mono8": np.uint8, "mono16": np.uint16}


def ns_to_time(stamp_ns: int) -> Time:
    """Integer nanoseconds -> ``builtin_interfaces/Time`` (negative stamps are refused)."""
    stamp_ns = int(stamp_ns)
    if stamp_ns < 0:
        raise ValueError(f"ROS time cannot be negative: {stamp_ns} ns")
    return Time(sec=stamp_ns // NS_PER_S, nanosec=stamp_ns % NS_PER_S)


def time_to_ns(t: Time) -> int:
    return int(t.sec) * NS_PER_S + int(t.nanosec)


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
# :func:`markers_to_msg` (tests/bringup/test_replay_nodes.py checks it); they parse any MarkerArray.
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
    are; padding bytes are zero where rclpy leaves them undefined). The bytes of a frame are a cached
    template for its labels, visibility and ``frame_id`` length (:func:`_encoder_layout`) with the
    stamp, ``frame_id`` and positions written in by three vectorised assignments: at 100 Hz only those
    change from frame to frame.
    """
    stamp = ns_to_time(stamp_ns)
    fid = join_frame_id(frame, index).encode()
    labels = tuple(markers_mm)
    try:
        xyz = np.array(list(markers_mm.values()), dtype=float).reshape(len(labels), 3)
    except ValueError:  # ragged values: each must still hold 3 numbers (the same error as markers_to_msg)
        xyz = np.array([np.asarray(v, dtype=float).reshape(3) for v in markers_mm.values()]).reshape(-1, 3)
    finite = np.isfinite(xyz).all(axis=1)
    lay = _encoder_layout(labels, finite.tobytes(), len(fid))
    buf = bytearray(lay.template)
    if lay.n:
        i32 = np.frombuffer(buf, dtype="<i4", count=len(buf) // 4)
        i32[lay.sec_word] = stamp.sec
        i32[lay.sec_word + 1] = stamp.nanosec  # < 1e9: fits the int32 view of the uint32 field
        np.frombuffer(buf, dtype=np.uint8)[lay.fid_byte] = np.frombuffer(fid, dtype=np.uint8)
        f64 = np.frombuffer(buf, dtype="<f8", offset=4, count=(len(buf) - 4) // 8)
        f64[lay.xyz_word] = xyz[finite] / MM_PER_M
    return bytes(buf)


class _EncoderLayout:
    """A MarkerArray's CDR bytes with zeros where the per-frame fields go, and where they go:
    ``sec_word`` (n,) int32 words of ``header.stamp.sec`` (``nanosec`` is the next word),
    ``fid_byte`` (n, L) bytes of ``header.frame_id``, ``xyz_word`` (n, 3) float64 words (counted from
    byte 4, the CDR origin) of ``pose.position``."""

    __slots__ = ("fid_byte", "n", "sec_word", "template", "xyz_word")

    def __init__(self, template: bytes, sec: list[int], fid: list[int], fid_len: int, xyz: list[int]):
        self.template = template
        self.n = len(sec)
        self.sec_word = np.asarray(sec, dtype=np.intp) // 4
        self.fid_byte = np.asarray(fid, dtype=np.intp).reshape(-1, 1) + np.arange(fid_len)
        self.xyz_word = (np.asarray(xyz, dtype=np.intp).reshape(-1, 1) - 4) // 8 + np.arange(3)


@functools.lru_cache(maxsize=512)
def _encoder_layout(labels: tuple[str, ...], finite: bytes, fid_len: int) -> _EncoderLayout:
    """The template of :func:`markers_to_cdr` for markers ``labels`` of which those flagged in
    ``finite`` (a bool array's bytes) are visible, with a ``frame_id`` of ``fid_len`` bytes. Marker
    ``id`` is the label's position in ``labels`` (occluded ones included), as in markers_to_msg."""
    visible = [(i, lb) for i, (lb, ok) in enumerate(zip(labels, finite, strict=True)) if ok]
    out = bytearray(_CDR_LE) + _U32.pack(len(visible))
    fid_string = _cdr_string("x" * fid_len)
    d = MARKER_DIAMETER_M
    fixed = _POSE_TO_FLAG.pack(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, d, d, d, *_MARKER_COLOR, 0, 0, False)
    sec, fid, xyz = [], [], []
    for i, label in visible:
        out += b"\x00" * (-(len(out) - 4) % 4)  # alignment counts from the end of the encapsulation
        sec.append(len(out))
        fid.append(len(out) + 12)  # after sec, nanosec and the string's length
        out += _STAMP.pack(0, 0) + fid_string + _label_block(label, i)
        out += b"\x00" * (-(len(out) - 4) % 8)
        xyz.append(len(out))
        out += fixed + _TAIL
    return _EncoderLayout(bytes(out), sec, fid, fid_len, xyz)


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

    A stream repeats its layout (the same markers, the same ``frame_id`` length): after one full parse
    the layout is kept by message length (:class:`_DecoderLayout`), and a message whose layout bytes
    (marker count, string lengths, labels, actions, the empty trailing fields) are the kept ones is
    read by two vectorised look-ups. Anything else is parsed field by field.
    """
    if not isinstance(data, bytes):
        data = bytes(data)
    if len(data) < 8 or data[:4] != _CDR_LE:
        from rclpy.serialization import deserialize_message

        return msg_to_markers(deserialize_message(data, MarkerArray))
    lay = _DECODER_LAYOUTS.get(len(data))
    if lay is not None and np.array_equal(np.frombuffer(data, dtype=np.uint8)[lay.check_byte], lay.check_value):
        return lay.read(data)
    out, last, lay = _parse_markers(data)
    if lay is not None:
        if len(_DECODER_LAYOUTS) >= _MAX_DECODER_LAYOUTS:
            _DECODER_LAYOUTS.pop(next(iter(_DECODER_LAYOUTS)), None)
        _DECODER_LAYOUTS[len(data)] = lay
    if last is None:
        return out, None, None
    return out, int(last[0]) * NS_PER_S + int(last[1]), _frame_index(last[2])


def _frame_index(frame_id: bytes) -> int | None:
    try:
        text = frame_id.decode()
    except UnicodeDecodeError as exc:
        raise ValueError(f"malformed MarkerArray CDR: frame_id {exc}") from None
    return split_frame_id(text)[1]


def _parse_markers(data: bytes):
    """The field-by-field parse of :func:`markers_from_cdr`: (markers, (sec, nanosec, frame_id bytes)
    of the last ADD marker or None, a :class:`_DecoderLayout` of this message or None when some
    marker carries trailing fields of its own)."""
    out: dict[str, np.ndarray] = {}
    last = None  # (sec, nanosec, frame_id bytes) of the last ADD marker
    head, u32, i3, pos3 = _HEAD.unpack_from, _U32.unpack_from, _I32x3.unpack_from, _POS.unpack_from
    tail = _TAIL[3:]  # our own encoding after the 3 padding bytes: skipped by one comparison
    n_tail = len(_TAIL)
    block = _POSE_TO_FLAG.size
    add = Marker.ADD
    checks = [(4, 4)]  # (offset, length) of the bytes that fix the layout: count, lengths, labels, ...
    adds = []  # (offset of header.stamp, of frame_id, its length, of pose.position) of ADD markers
    plain = True
    try:
        pos = 8
        for _ in range(u32(data, 4)[0]):
            pos += -(pos - 4) % 4
            sec, nsec, n = head(data, pos)
            frame_id = data[pos + 12:pos + 11 + n]
            at_stamp, at_fid, n_fid = pos, pos + 12, n - 1
            checks.append((pos + 8, 4))
            pos += 12 + n
            pos += -(pos - 4) % 4
            n = u32(data, pos)[0]
            ns = data[pos + 4:pos + 3 + n]
            checks.append((pos, 4 + n))
            pos += 4 + n
            pos += -(pos - 4) % 4
            action = i3(data, pos)[2]
            checks.append((pos + 8, 4))
            pos += 12
            pos += -(pos - 4) % 8
            xyz = pos3(data, pos)
            at_xyz = pos
            pos += block
            if data[pos + 3:pos + n_tail] == tail:
                checks.append((pos + 3, n_tail - 3))
                pos += n_tail
            else:
                plain = False
                pos = _skip_marker_tail(data, pos)
            if action != add:
                continue
            label = ns.decode()
            if label in out:
                raise ValueError(f"MarkerArray holds label {label!r} twice")
            out[label] = np.array(xyz) * MM_PER_M
            last = (sec, nsec, frame_id)
            adds.append((at_stamp, at_fid, n_fid, at_xyz))
    except (struct.error, UnicodeDecodeError) as exc:
        raise ValueError(f"malformed MarkerArray CDR ({len(data)} bytes): {exc}") from None
    if pos > len(data):
        raise ValueError(f"malformed MarkerArray CDR: {len(data)} bytes, fields need {pos}")
    lay = _DecoderLayout(data, checks, list(out), adds) if plain else None
    return out, last, lay


class _DecoderLayout:
    """Where :func:`markers_from_cdr` finds the per-frame fields of messages laid out like one it has
    parsed: ``check_byte`` / ``check_value`` the layout bytes and their values; ``labels`` of the ADD
    markers in message order, ``xyz_word`` (n, 3) their float64 position words (from the CDR origin,
    byte 4); the last ADD marker's stamp offset, ``frame_id`` offset and length."""

    __slots__ = ("check_byte", "check_value", "fid", "labels", "n_fid", "stamp", "xyz_word")

    def __init__(self, data: bytes, checks: list[tuple[int, int]], labels: list[str], adds: list[tuple]):
        self.check_byte = np.concatenate([np.arange(o, o + n, dtype=np.intp) for o, n in checks])
        self.check_value = np.frombuffer(data, dtype=np.uint8)[self.check_byte].copy()
        self.labels = tuple(labels)
        at_xyz = np.asarray([a[3] for a in adds], dtype=np.intp).reshape(-1, 1)
        self.xyz_word = (at_xyz - 4) // 8 + np.arange(3)
        self.stamp, self.fid, self.n_fid = adds[-1][:3] if adds else (None, None, 0)

    def read(self, data: bytes) -> tuple[dict[str, np.ndarray], int | None, int | None]:
        if self.stamp is None:
            return {}, None, None
        f64 = np.frombuffer(data, dtype="<f8", offset=4, count=(len(data) - 4) // 8)
        xyz = f64[self.xyz_word] * MM_PER_M
        sec, nsec = _STAMP.unpack_from(data, self.stamp)
        index = _frame_index(data[self.fid:self.fid + self.n_fid])
        return dict(zip(self.labels, xyz, strict=True)), int(sec) * NS_PER_S + int(nsec), index


_DECODER_LAYOUTS: dict[int, _DecoderLayout] = {}  # by message length
_MAX_DECODER_LAYOUTS = 64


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
    head = _image_cdr_head(a.shape, enc, a.itemsize, stamp_ns, frame, index)
    return b"".join((head, memoryview(a).cast("B")))


def _image_cdr_head(shape: tuple[int, int], enc: str, itemsize: int, stamp_ns: int, frame: str,
                    index: int | None) -> bytes:
    """Every byte of a serialised Image before its pixels."""
    stamp = ns_to_time(stamp_ns)
    head = _CDR_LE + _STAMP.pack(stamp.sec, stamp.nanosec) + _cdr_string(join_frame_id(frame, index))
    rows, cols = shape
    # height, width, encoding (no padding: a uint8 follows), is_bigendian, padding, step, data length
    e = enc.encode()
    rest = _U32.pack(rows) + _U32.pack(cols) + _U32.pack(len(e) + 1) + e + b"\x00\x00"
    rest += b"\x00" * (-(len(head) + len(rest) - 4) % 4)
    rest += _U32.pack(cols * itemsize) + _U32.pack(rows * cols * itemsize)
    return head + rest


class ImageCdr:
    """A serialised ``sensor_msgs/Image`` (mono8/mono16) made before its pixels are known.

    Write the frame into :attr:`pixels` (read it from its file straight there), then publish
    :meth:`data`: the pixels are copied once, where :func:`image_to_cdr` copies an array that already
    holds them. On CPython the bytes object is made the way its C API lets a new one be filled
    (``PyBytes_FromStringAndSize(NULL, n)``, then written through ``PyBytes_AsString`` before anyone
    else sees it) and :meth:`data` returns it as it is; elsewhere, or on a big-endian machine,
    :attr:`pixels` is an ordinary array and :meth:`data` copies it.

    Parameters
    ----------
    shape : (rows, columns)
    dtype : uint8 or uint16
    stamp_ns, frame, index
        As :func:`image_to_cdr`.

    Attributes
    ----------
    pixels : ndarray, shape (rows, columns), writable
    """

    __slots__ = ("_data", "_head", "pixels")

    def __init__(self, shape: tuple[int, int], dtype, stamp_ns: int, *, frame: str, index: int | None = None):
        rows, cols = (int(v) for v in shape)
        dt = np.dtype(dtype)
        if dt not in (np.dtype(np.uint8), np.dtype(np.uint16)):
            raise ValueError(f"image dtype must be uint8 or uint16, got {dt}")
        head = _image_cdr_head((rows, cols), "mono8" if dt.itemsize == 1 else "mono16", dt.itemsize,
                               stamp_ns, frame, index)
        n = len(head) + rows * cols * dt.itemsize
        if _NEW_BYTES is None or sys.byteorder != "little":
            self._data, self._head = None, head
            self.pixels = np.empty((rows, cols), dtype=dt)
            return
        new, as_string = _NEW_BYTES
        self._data = new(None, n)
        buf = np.frombuffer((ctypes.c_ubyte * n).from_address(as_string(self._data)), dtype=np.uint8)
        buf[:len(head)] = np.frombuffer(head, dtype=np.uint8)
        self._head = None
        self.pixels = buf[len(head):].view(dt).reshape(rows, cols)

    def data(self) -> bytes:
        """The message, once :attr:`pixels` holds the frame."""
        if self._data is None:
            return self._head + self.pixels.astype(self.pixels.dtype.newbyteorder("<"), copy=False).tobytes()
        return self._data


def _load_new_bytes():
    """CPython's ``PyBytes_FromStringAndSize`` and ``PyBytes_AsString`` through ctypes, or None."""
    try:
        new = ctypes.pythonapi.PyBytes_FromStringAndSize
        new.argtypes = [ctypes.c_void_p, ctypes.c_ssize_t]
        new.restype = ctypes.py_object
        as_string = ctypes.pythonapi.PyBytes_AsString
        as_string.argtypes = [ctypes.py_object]
        as_string.restype = ctypes.c_void_p
        return new, as_string
    except (AttributeError, OSError):
        return None


_NEW_BYTES = _load_new_bytes()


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
    return int(sec) * NS_PER_S + int(nsec), frame_id, end


def image_cdr_restamp(data, stamp_ns: int, frame_id: str) -> bytes:
    """A serialised ``sensor_msgs/Image`` with a new ``header`` (stamp, frame_id), the rest as is.

    Everything after the header is at most 4-byte aligned, so the body moves unchanged (one copy)."""
    _, _, end = image_cdr_header(data)
    stamp = ns_to_time(stamp_ns)
    head = _CDR_LE + _STAMP.pack(stamp.sec, stamp.nanosec) + _cdr_string(frame_id)
    if type(data) is not bytes or _NEW_BYTES is None:
        return b"".join((head, memoryview(data)[end:]))
    # a new bytes object filled by memmove: a foreign call, so the 3 MB copy runs without the GIL
    new, as_string = _NEW_BYTES
    n = len(data) - end
    out = new(None, len(head) + n)
    dst = as_string(out)
    ctypes.memmove(dst, head, len(head))
    ctypes.memmove(dst + len(head), as_string(data) + end, n)
    return out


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
    """TransformStamped -> (``T_{frame_id}_from_{child_frame_id}`` in mm, stamp_ns)."""
    tr, r = msg.transform.translation, msg.transform.rotation
    T = RigidTransform.from_quaternion(
        [r.x, r.y, r.z, r.w], np.array([tr.x, tr.y, tr.z]) * MM_PER_M,
        to_frame=msg.header.frame_id, from_frame=msg.child_frame_id,
    )
    return T, time_to_ns(msg.header.stamp)


# ---------------------------------------------------------------- the calibrated camera (/calib/camera)
def camera_to_msg(T_cam_from_mocap: RigidTransform, stamp_ns: int) -> TransformStamped:
    """The calibrated camera ``T_cam_from_mocap`` (mm, as the cores hold it) -> ``/calib/camera``.

    Parameters
    ----------
    T_cam_from_mocap : RigidTransform
        MoCap -> camera frame (``to_frame`` ``cam``, ``from_frame`` ``mocap``), translation in mm.
    stamp_ns : int
        Stamp in integer nanoseconds (negative stamps, e.g. before a replay's clock, become 0).

    Returns
    -------
    TransformStamped
        The camera pose in the MoCap frame, ``T_mocap_from_cam``: ``frame_id`` ``mocap``,
        ``child_frame_id`` ``cam``, translation in metres (tf's meaning: it maps camera-frame
        points into the MoCap frame, and its translation is the X-ray source position).

    Notes
    -----
    The one place where the calibration's direction is flipped for the wire; :func:`camera_from_msg`
    flips it back (round trip tested in tests/common/test_messages.py).
    """
    if (T_cam_from_mocap.to_frame, T_cam_from_mocap.from_frame) != (CAM, MOCAP):
        raise ValueError(f"the calibrated camera must be T_{CAM}_from_{MOCAP}, got {T_cam_from_mocap.name}")
    return transform_to_transform_msg(T_cam_from_mocap.inverse(), max(int(stamp_ns), 0))


def camera_from_msg(msg: TransformStamped) -> tuple[RigidTransform, int]:
    """``/calib/camera`` -> (``T_cam_from_mocap`` in mm, stamp_ns): the inverse of :func:`camera_to_msg`.

    Raises
    ------
    ValueError
        When the message is not ``T_mocap_from_cam`` (``frame_id`` ``mocap``, ``child_frame_id``
        ``cam``), or its rotation is not a quaternion.
    """
    if (msg.header.frame_id, msg.child_frame_id) != (MOCAP, CAM):
        raise ValueError(f"/calib/camera must carry T_{MOCAP}_from_{CAM} (frame_id {MOCAP!r}, child_frame_id "
                         f"{CAM!r}), got frame_id {msg.header.frame_id!r}, child_frame_id {msg.child_frame_id!r}")
    T_mocap_from_cam, stamp_ns = transform_msg_to_transform(msg)
    return T_mocap_from_cam.inverse(), stamp_ns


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
