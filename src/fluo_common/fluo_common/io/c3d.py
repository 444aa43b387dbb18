"""C3D motion-capture trials (ezc3d): marker trajectories in mm with an occlusion mask, analog channels.

The MoCap clock
---------------
The motion-capture system is the master clock of a session. ezc3d reports the first frame of a trial
counting from 0 (the C3D header counts from 1), so point frame ``i`` of a trial whose ezc3d first frame is
``first_frame`` was captured at::

    t_i = (first_frame + i) / point_rate_hz          [s]

and analog sample ``j`` (the analog channels start with the first point frame) at::

    t_j = first_frame / point_rate_hz + j / analog_rate_hz   [s]

Both are returned as int64 nanoseconds (:meth:`C3DTrial.frame_times_ns`, :meth:`C3DTrial.analog_times_ns`).
An analog-only trial (no points, POINT:RATE 0, e.g. a force-plate recording) still has C3D frames: its frame
rate is ``ANALOG:RATE / samples per frame`` (:attr:`C3DTrial.frame_rate_hz`), and ``point_rate_hz`` is 0.

How many frames
---------------
A C3D file states its frame count twice: the header's first/last-frame words and POINT:FRAMES. Both are
read from the file as written (ezc3d rewrites its own copies to the frames it managed to read, which would
make a truncated file look complete). The bytes of the data section decide between them: with ``B`` bytes
per frame (``(4 * points + analog samples per frame) * 2`` for integer data, ``* 4`` for float) and the data
starting at block ``DATA_START``, the file holds::

    frames_in_file = floor((file size - 512 * (DATA_START - 1)) / B)

frames (a C3D file is padded to whole 512-byte blocks, so a few bytes may be left over).

* Header and POINT:FRAMES agree: that count; a file holding fewer frames is truncated and refused.
* They disagree: the count the bytes support is trusted (of two that both fit, the one that leaves only
  the padding of the last block); :attr:`C3DTrial.frames_source` says which, :attr:`C3DTrial.warnings` why.
* Both announce more frames than the file holds, and the data end on a whole frame (nothing after it, or
  under 512 zero bytes of block padding): the whole frames are read, ``frames_source`` is
  ``"data section"`` and a warning says what was announced. The Optotrak file of the ezc3d test collection
  is such a file: header and POINT:FRAMES say 1149, the data stop after exactly 29 frames. A file that
  ends inside a frame is truncated and refused.

Occlusion
---------
A C3D file marks a gap with a negative residual; some writers also leave the coordinates at exactly
``(0, 0, 0)`` and others store NaN. All three become NaN in :attr:`C3DTrial.points_mm` and ``False`` in
:attr:`C3DTrial.visible`: a gap is never passed on as a zero position.
"""

from __future__ import annotations

import functools
import os
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fluo_common.constants import NS_PER_S

__all__ = ["AnalogOnlyC3DError", "C3DTrial", "ChannelNotFoundError", "point_kinds", "read_c3d",
           "strip_subject_prefix"]

# C3D POINT:UNITS -> factor to millimetres.
_UNIT_TO_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0, "": 1.0}


class AnalogOnlyC3DError(ValueError):
    """The C3D file holds analog channels only (no points, POINT:RATE 0): not a marker trial."""


class ChannelNotFoundError(KeyError):
    """A named analog channel or marker does not exist; the message lists those that do."""

    def __str__(self) -> str:  # KeyError would print the message in quotes
        return str(self.args[0]) if self.args else ""


def strip_subject_prefix(label: str) -> str:
    """``"Subject:LASI"`` -> ``"LASI"`` (Vicon prefixes labels with the subject name when asked to)."""
    return label.rpartition(":")[2].strip()


@dataclass(frozen=True, eq=False)
class C3DTrial:
    """One C3D trial, as read by :func:`read_c3d`.

    Attributes
    ----------
    path : Path
        The file it came from.
    labels : list of str
        Point labels with subject prefixes stripped (``"P001:LKNE"`` -> ``"LKNE"``). When stripping would make
        two labels equal (a file with several subjects) those keep their full label.
    point_rate_hz : float
        POINT:RATE; 0.0 for an analog-only trial (``read_c3d(..., allow_analog_only=True)``).
    n_frames : int
        Frames of data the file holds (see "How many frames" in the module notes).
    first_frame : int
        ezc3d's first frame (counting from 0).
    points_mm : ndarray, shape (F, N, 3), float64
        Point positions in mm, NaN where occluded.
    visible : ndarray, shape (F, N), bool
    residuals : ndarray, shape (F, N), float64
        The C3D residuals (negative = invalid).
    kinds : list of str
        Per point: ``"marker"`` or the model-output kind Vicon declares in POINT:ANGLES/FORCES/MOMENTS/POWERS
        (``"angle"``, ``"force"``, ``"moment"``, ``"power"``) or ``"modeled"`` (POINT:MODELED_MARKERS).
        Only ``"marker"`` points are positions of physical markers.
    analog_rate_hz : float or None
        None when the file has no analog channels.
    analog_labels : list of str
    analog : ndarray, shape (C, S), float64
        Scaled analog samples (ezc3d applies the C3D scale and offset); shape (0, 0) without analog channels.
    frame_rate_hz : float
        The rate of C3D frames: ``point_rate_hz``, or for an analog-only trial ``ANALOG:RATE / samples per
        frame``. Frame and analog times are computed with it.
    frames_source : str
        Where :attr:`n_frames` comes from: ``"header and POINT:FRAMES"`` (they agree), ``"POINT:FRAMES"``
        or ``"header"`` (they disagree and the file's bytes support that one; ``"header"`` also when the
        file has no POINT:FRAMES), ``"data section"`` (both announce more frames than the file holds, and
        its data end on a whole frame: the whole frames are read, with a warning).
    warnings : tuple of str
        What was odd but readable, each naming the file (e.g. a header frame count the bytes contradict).

    Subject names (SUBJECTS:NAMES, label prefixes) are not kept: they may be real names.
    """

    path: Path
    labels: list[str]
    point_rate_hz: float
    n_frames: int
    first_frame: int
    points_mm: np.ndarray
    visible: np.ndarray
    residuals: np.ndarray
    kinds: list[str]
    analog_rate_hz: float | None
    analog_labels: list[str]
    analog: np.ndarray
    frame_rate_hz: float = 0.0
    frames_source: str = "header and POINT:FRAMES"
    warnings: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not self.frame_rate_hz > 0:  # a marker trial: its frames come at the point rate
            object.__setattr__(self, "frame_rate_hz", float(self.point_rate_hz))

    @property
    def analog_only(self) -> bool:
        """True for a trial without points whose frames hold analog samples only (POINT:RATE 0)."""
        return not self.point_rate_hz > 0

    @property
    def marker_labels(self) -> list[str]:
        """Labels of the physical markers (model outputs such as joint angles excluded)."""
        return [lab for lab, k in zip(self.labels, self.kinds, strict=True) if k == "marker"]

    @property
    def duration_s(self) -> float:
        """``n_frames / frame_rate_hz`` in s."""
        return self.n_frames / self.frame_rate_hz

    def frame_times_ns(self) -> np.ndarray:
        """MoCap-clock time of every frame, shape (F,), int64 ns: ``(first_frame + i) / frame_rate_hz``."""
        frames = self.first_frame + np.arange(self.n_frames, dtype=np.float64)
        return np.round(frames * (NS_PER_S / self.frame_rate_hz)).astype(np.int64)

    def analog_times_ns(self) -> np.ndarray:
        """MoCap-clock time of every analog sample, shape (S,), int64 ns."""
        n = self.analog.shape[1] if self.analog.ndim == 2 else 0
        if not self.analog_rate_hz or n == 0:
            return np.zeros(0, dtype=np.int64)
        t0_ns = round(self.first_frame * 1e9 / self.frame_rate_hz)
        return t0_ns + np.round(np.arange(n, dtype=np.float64) * (1e9 / self.analog_rate_hz)).astype(np.int64)

    def analog_channel(self, name: str) -> np.ndarray:
        """The samples of analog channel ``name``, shape (S,).

        Raises
        ------
        ChannelNotFoundError (a KeyError)
            Listing the channels that exist.
        ValueError
            Several channels carry that name.
        """
        if name not in self.analog_labels:
            have = ", ".join(self.analog_labels) if self.analog_labels else "none: the file has no analog data"
            raise ChannelNotFoundError(f"{self.path}: no analog channel {name!r}; channels: {have}")
        hits = [k for k, lab in enumerate(self.analog_labels) if lab == name]
        if len(hits) > 1:
            raise ValueError(f"{self.path}: analog channel name {name!r} is used by {len(hits)} channels "
                             f"(numbers {', '.join(str(k + 1) for k in hits)}); rename them in the C3D")
        return self.analog[hits[0]]

    def marker(self, label: str) -> np.ndarray:
        """Trajectory of point ``label`` (prefix-free), shape (F, 3) mm, NaN where occluded."""
        if label not in self.labels:
            raise ChannelNotFoundError(f"{self.path}: no point {label!r}; points: {', '.join(self.labels)}")
        return self.points_mm[:, self.labels.index(label), :]

    def markers_at(self, frame: int) -> dict[str, np.ndarray]:
        """``{label: xyz_mm}`` of the visible physical markers of one frame (occluded ones absent)."""
        cols = self._marker_columns
        cols = cols[self.visible[frame, cols]]
        labels = self.labels
        return dict(zip([labels[c] for c in cols], self.points_mm[frame, cols], strict=True))  # a copy

    @functools.cached_property
    def _marker_columns(self) -> np.ndarray:
        """Point columns of the physical markers, shape (M,) int."""
        return np.flatnonzero(np.array([k == "marker" for k in self.kinds], dtype=bool))


def point_kinds(labels_raw: list[str], point_params: dict) -> list[str]:
    """Classify points with Vicon's POINT:ANGLES/FORCES/MOMENTS/POWERS/MODELED_MARKERS lists."""
    kinds = {}
    for key, kind in (("ANGLES", "angle"), ("FORCES", "force"), ("MOMENTS", "moment"), ("POWERS", "power"),
                      ("MODELED_MARKERS", "modeled")):
        for name in _param_strings(point_params, key):
            kinds.setdefault(name, kind)
    return [kinds.get(lab.strip(), kinds.get(strip_subject_prefix(lab), "marker")) for lab in labels_raw]


def _param_strings(group: dict, key: str) -> list[str]:
    v = group.get(key, {})
    v = v.get("value", []) if isinstance(v, dict) else []
    return [str(s).strip() for s in v] if isinstance(v, (list, tuple)) else []


def _unique_labels(raw: list[str]) -> list[str]:
    stripped = [strip_subject_prefix(s) for s in raw]
    counts: dict[str, int] = {}
    for s in stripped:
        counts[s] = counts.get(s, 0) + 1
    return [s if counts[s] == 1 else r.strip() for s, r in zip(stripped, raw, strict=True)]


@dataclass(frozen=True)
class _RawHeader:
    n_points: int
    analog_per_frame: int
    first_frame_1based: int
    last_frame_1based: int
    data_start_block: int
    float_data: bool
    param_block: int
    processor: int  # 1 Intel, 2 DEC, 3 MIPS

    @property
    def header_frames(self) -> int:
        """The frame count the header's first/last-frame words imply (<= 0 when they make no sense)."""
        return self.last_frame_1based - self.first_frame_1based + 1

    @property
    def frame_bytes(self) -> int:
        """Bytes of one frame of the data section: 4 words per point and one per analog sample."""
        return (self.n_points * 4 + self.analog_per_frame) * (4 if self.float_data else 2)


def _read_raw_header(path: Path) -> _RawHeader:
    """Parse the 512-byte C3D header ourselves.

    Structural checks happen before ezc3d touches the bytes, and the frame count is taken from the file as
    written: ezc3d rewrites its own header copy to match whatever it managed to read, so a truncated file
    would otherwise look complete.
    """
    size = path.stat().st_size
    if size == 0:
        raise ValueError(f"{path}: empty file, not a C3D file")
    if size < 512:
        raise ValueError(f"{path}: not a C3D file (only {size} bytes, a C3D header alone has 512)")
    with path.open("rb") as f:
        head = f.read(512)
        param_block, magic = head[0], head[1]
        if magic != 0x50:
            raise ValueError(f"{path}: not a C3D file (byte 2 is {magic:#04x}, a C3D file has 0x50)")
        if param_block < 2 or (param_block - 1) * 512 + 4 > size:
            raise ValueError(f"{path}: not a C3D file or truncated (parameter section at block {param_block} "
                             f"of a {size}-byte file)")
        f.seek((param_block - 1) * 512)
        processor = f.read(4)[3] - 83  # 1 Intel, 2 DEC, 3 MIPS
    if processor not in (1, 2, 3):
        raise ValueError(f"{path}: not a C3D file (unknown processor type {processor + 83})")
    end = ">" if processor == 3 else "<"
    n_points, analog, first, last = struct.unpack(end + "HHHH", head[2:10])
    scale = _c3d_float(head[12:16], processor)
    data_start = struct.unpack(end + "H", head[16:18])[0]
    return _RawHeader(n_points, analog, first, last, data_start, scale < 0, param_block, processor)


def _c3d_float(b: bytes, processor: int) -> float:
    """A 4-byte C3D float: IEEE little- (Intel) or big-endian (MIPS), or DEC F (words swapped, 4x)."""
    if processor == 2:
        return struct.unpack("<f", b[2:4] + b[0:2])[0] / 4.0
    return struct.unpack((">" if processor == 3 else "<") + "f", b)[0]


def _written_parameter(path: Path, raw: _RawHeader, group: str, name: str) -> list[float] | None:
    """The numeric values of parameter ``group:name`` as the file holds them (None when absent).

    ezc3d rewrites POINT:FRAMES to the frames it managed to read, so the count the writer declared is taken
    from the parameter section here. Each record starts with a signed name length and a signed id (negative:
    a group; positive: a parameter of group ``-id``), the name, a 2-byte offset to the next record, and for a
    parameter its type (-1 char, 1 byte, 2 int16, 4 float), its dimensions and its data. A section that
    does not parse gives None: the caller then has only the header.
    """
    end = ">" if raw.processor == 3 else "<"
    with path.open("rb") as f:
        f.seek((raw.param_block - 1) * 512)
        head = f.read(4)
        section = f.read(max(int(head[2]), 1) * 512 - 4) if len(head) == 4 else b""
    groups: dict[int, str] = {}
    params: list[tuple[int, str, bytes, int]] = []  # (group id, name, record bytes after the name, start)
    pos = 0
    while pos + 2 <= len(section):
        n_len, rid = struct.unpack("bb", section[pos:pos + 2])
        n_len = abs(n_len)
        if n_len == 0 or pos + 4 + n_len > len(section):
            break
        rec_name = section[pos + 2:pos + 2 + n_len].decode("ascii", "replace").strip().upper()
        off_at = pos + 2 + n_len
        offset = struct.unpack(end + "h", section[off_at:off_at + 2])[0]
        if rid < 0:
            groups[-rid] = rec_name
        elif rid > 0:
            params.append((rid, rec_name, section[off_at + 2:off_at + max(offset, 2)], off_at + 2))
        if offset <= 0:
            break
        pos = off_at + offset
    gid = next((k for k, v in groups.items() if v == group), None)
    body = next((b for g, n, b, _ in params if g == gid and n == name), None)
    if gid is None or body is None or len(body) < 2:
        return None
    kind, n_dims = struct.unpack("bb", body[:2])
    if kind not in (1, 2, 4) or n_dims < 0 or len(body) < 2 + n_dims:
        return None
    count = int(np.prod(list(body[2:2 + n_dims]))) if n_dims else 1
    data = body[2 + n_dims:2 + n_dims + count * kind]
    if len(data) < count * kind:
        return None
    if kind == 1:
        return [float(x) for x in data]
    if kind == 2:
        return [float(x) for x in struct.unpack(end + f"{count}h", data)]
    return [_c3d_float(data[4 * k:4 * k + 4], raw.processor) for k in range(count)]


@dataclass(frozen=True)
class FrameCount:
    """How many frames a C3D file holds, and which of its two declarations that agrees with.

    Attributes
    ----------
    n_frames : int
        The count to read.
    source : str
        ``"header and POINT:FRAMES"``, ``"POINT:FRAMES"``, ``"header"`` or ``"data section"`` (neither
        declared count fits and the data end on a whole frame, or nothing was declared).
    warning : str or None
        Set when header and POINT:FRAMES disagree or the data section decided: what each says, what the bytes
        hold.
    """

    n_frames: int
    source: str
    warning: str | None = None


def decide_frame_count(path: Path | str, *, header_frames: int, param_frames: int | None, frame_bytes: int,
                       data_bytes: int | None, rest_is_padding: bool = False) -> FrameCount:
    """The number of frames of a C3D file, decided by the bytes it holds (see the module notes).

    Parameters
    ----------
    path : Path or str
        Named in messages.
    header_frames : int
        ``last - first + 1`` from the header (<= 0: no usable count).
    param_frames : int or None
        POINT:FRAMES as written in the file (None when absent).
    frame_bytes : int
        Bytes per frame in the data section (0: frames without data, nothing to measure).
    data_bytes : int or None
        Bytes from the start of the data section to the end of the file (None: unknown).
    rest_is_padding : bool
        The ``data_bytes % frame_bytes`` bytes after the last whole frame are block padding (none, or fewer
        than 512 zero bytes), not part of a frame.

    Returns
    -------
    FrameCount

    Raises
    ------
    ValueError
        The file holds fewer frames than it declares (truncated), naming the file, both counts and the bytes.

    Notes
    -----
    ``frames_in_file = floor(data_bytes / frame_bytes)``. A declared count ``n`` is supported when
    ``n <= frames_in_file``; of two supported and different counts the one leaving the fewest bytes over
    (``data_bytes - n * frame_bytes``, the padding of the last 512-byte block) is trusted. When the data
    exceed no declared count but end on a whole frame (``rest_is_padding``), the ``frames_in_file`` whole
    frames are read and the warning says that both declarations were larger: a file cut mid-frame is
    truncated, one that stops after a whole frame is read for what it holds, never silently.
    """
    declared = {}
    if header_frames > 0:
        declared["header"] = header_frames
    if param_frames is not None and param_frames > 0:
        declared["POINT:FRAMES"] = param_frames
    measurable = frame_bytes > 0 and data_bytes is not None
    in_file = data_bytes // frame_bytes if measurable else None
    if not declared:  # an empty trial, or counts never written: what the data section holds
        n = in_file or 0
        return FrameCount(n, "data section", None if n == 0 else
                          f"{path}: neither the header ({header_frames}) nor POINT:FRAMES ({param_frames}) gives "
                          f"a frame count; the data section holds {n} frames")
    if len(declared) == 2 and declared["header"] == declared["POINT:FRAMES"]:
        said = f"the header and POINT:FRAMES announce {declared['header']} frames"
    elif len(declared) == 2:
        said = f"the header announces {declared['header']} frames, POINT:FRAMES {declared['POINT:FRAMES']}"
    else:
        (key, n), = declared.items()
        said = f"{'the header' if key == 'header' else key} announces {n} frames"
    if in_file is None:  # nothing to measure: ezc3d follows the header
        n = declared.get("header", next(iter(declared.values())))
        source = _source(declared, n)
        return FrameCount(n, source, None if len(set(declared.values())) == 1 else
                          f"{path}: {said}; no data bytes to measure, the header's count was used")
    fits = {k: v for k, v in declared.items() if v <= in_file}
    if fits:
        key = min(fits, key=lambda k: (data_bytes - fits[k] * frame_bytes, k != "header"))
        n = fits[key]
        source = _source(declared, n)
        if source == "header and POINT:FRAMES" or len(declared) == 1:
            return FrameCount(n, source)
        return FrameCount(n, source, f"{path}: {said}; the data section holds {in_file} frames' worth of "
                                     f"bytes, so {source}'s {n} was trusted")
    if rest_is_padding and in_file > 0:
        return FrameCount(in_file, "data section",
                          f"{path}: {said}, but the data section ends after {in_file} whole frames "
                          f"({data_bytes} bytes at {frame_bytes} per frame): the {in_file} frames it holds "
                          f"were read (a file cut at a frame boundary, or counts the writer never updated)")
    need = max(declared.values()) * frame_bytes
    raise ValueError(f"{path}: truncated C3D file: {said}, the data section holds {in_file} "
                     f"and part of one more ({data_bytes} bytes, {need} needed)"
                     if not rest_is_padding else
                     f"{path}: truncated C3D file: {said}, the data section holds none "
                     f"({data_bytes} bytes, {need} needed)")


def _source(declared: dict[str, int], n: int) -> str:
    keys = [k for k, v in declared.items() if v == n]
    return "header and POINT:FRAMES" if len(keys) == 2 else keys[0]


def read_c3d(path: str | os.PathLike, *, allow_analog_only: bool = False) -> C3DTrial:
    """Read a C3D trial.

    Parameters
    ----------
    path : str or PathLike
    allow_analog_only : bool
        Accept a file without points whose POINT:RATE is 0 (force plates or EMG alone): its
        ``point_rate_hz`` is 0.0 and its frames come at :attr:`C3DTrial.frame_rate_hz`. ``fluo info``
        describes such files; a marker trial for a session must have points, so the default refuses them.

    Returns
    -------
    C3DTrial

    Raises
    ------
    AnalogOnlyC3DError (a ValueError)
        An analog-only file without ``allow_analog_only``.
    ValueError
        Not a C3D file, truncated, or inconsistent; the message names the file and the field.
    OSError
        The file cannot be opened.
    """
    import ezc3d  # imported here: keeps `import fluo_common.io` cheap

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such C3D file")
    raw = _read_raw_header(path)
    size = path.stat().st_size
    written = _written_parameter(path, raw, "POINT", "FRAMES")
    param_frames = None
    if written:
        param_frames = round(written[0])
        if param_frames < 0:  # an int16 that overflowed: writers store counts up to 65535 unsigned
            param_frames += 65536
    data_bytes = size - (raw.data_start_block - 1) * 512 if raw.data_start_block >= 2 else None
    rest_is_padding = False
    if data_bytes is not None and data_bytes > 0 and raw.frame_bytes > 0:
        rest = data_bytes % raw.frame_bytes
        if rest < 512:
            with path.open("rb") as f:
                f.seek(size - rest)
                rest_is_padding = not any(f.read(rest))
    count = decide_frame_count(path, header_frames=raw.header_frames, param_frames=param_frames,
                               frame_bytes=raw.frame_bytes, data_bytes=data_bytes, rest_is_padding=rest_is_padding)
    try:
        c = ezc3d.c3d(str(path), extract_forceplat_data=False)
    except (RuntimeError, OSError, ValueError, IndexError, struct.error) as exc:
        reason = str(exc).split(":")[0].split(". If you want")[0].strip() or exc.__class__.__name__
        raise ValueError(f"{path}: not a readable C3D file or truncated ({reason})") from None

    header = c["header"]
    params = c["parameters"]
    data = c["data"]
    point = params.get("POINT", {})

    rate = float(header["points"]["frame_rate"])
    pts = np.asarray(data["points"], dtype=np.float64)  # (4, N, F)
    n_points = pts.shape[1]
    an = np.asarray(data["analogs"], dtype=np.float64)  # (1, C, S)
    n_channels = an.shape[1] if an.ndim == 3 else 0
    analog_rate = _analog_rate(header, params) if n_channels else 0.0
    frame_rate = rate
    if not rate > 0:
        if n_points or not (n_channels and analog_rate > 0):
            raise ValueError(f"{path}: POINT:RATE is {rate:g}, must be positive")
        if not allow_analog_only:
            raise AnalogOnlyC3DError(f"{path}: an analog-only C3D file ({n_channels} analog channels at "
                                     f"{analog_rate:g} Hz, no points, POINT:RATE 0): not a marker trial")
        per_frame = raw.analog_per_frame / n_channels
        frame_rate = analog_rate / per_frame if per_frame > 0 else 0.0
        if not frame_rate > 0:
            raise ValueError(f"{path}: analog-only C3D file with {raw.analog_per_frame} analog samples per frame "
                             f"in its header: no frame rate")
    first = int(header["points"]["first_frame"])

    n_frames = pts.shape[2]
    if n_frames < count.n_frames:
        raise ValueError(f"{path}: truncated C3D file: {count.source} announces {count.n_frames} frames, "
                         f"the file holds {n_frames}")
    if n_frames > count.n_frames:  # ezc3d followed the count the bytes contradict: keep what is there
        pts = pts[:, :, :count.n_frames]
        if n_channels:
            an = an[:, :, :count.n_frames * (an.shape[2] // n_frames)]
        n_frames = count.n_frames
    raw_labels = [str(s) for s in _param_strings(point, "LABELS")]
    # ezc3d concatenates LABELS2, LABELS3 ... only when present; be explicit about a mismatch.
    extra = 2
    while len(raw_labels) < n_points and f"LABELS{extra}" in point:
        raw_labels += _param_strings(point, f"LABELS{extra}")
        extra += 1
    if len(raw_labels) < n_points:
        raise ValueError(f"{path}: POINT:LABELS has {len(raw_labels)} labels for {n_points} points")
    raw_labels = raw_labels[:n_points]

    units = (_param_strings(point, "UNITS") or ["mm"])[0].lower()
    if units not in _UNIT_TO_MM:
        raise ValueError(f"{path}: POINT:UNITS is {units!r}; supported: mm, cm, m")
    xyz = np.transpose(pts[:3], (2, 1, 0)) * _UNIT_TO_MM[units]  # (F, N, 3)

    meta = data.get("meta_points", {}) or {}
    if n_points and "residuals" in meta and np.size(meta["residuals"]) >= n_frames * n_points:
        res = np.asarray(meta["residuals"], dtype=np.float64).reshape(n_points, -1)[:, :n_frames]
        residuals = res.T.copy()
    else:
        residuals = np.zeros((n_frames, n_points))
    invalid = (residuals < 0) | ~np.isfinite(xyz).all(axis=2) | (xyz == 0.0).all(axis=2)
    xyz = np.where(invalid[..., None], np.nan, xyz)

    if n_channels and analog_rate > 0:
        analog = an[0].copy()
        analog_labels = [s.strip() for s in _param_strings(params.get("ANALOG", {}), "LABELS")][:n_channels]
        analog_labels += [f"channel_{k + 1}" for k in range(len(analog_labels), n_channels)]
        analog_rate_hz: float | None = analog_rate
    else:
        analog, analog_labels, analog_rate_hz = np.zeros((0, 0)), [], None

    return C3DTrial(
        path=path,
        labels=_unique_labels(raw_labels),
        point_rate_hz=rate if rate > 0 else 0.0,
        n_frames=n_frames,
        first_frame=first,
        points_mm=xyz,
        visible=~invalid,
        residuals=residuals,
        kinds=point_kinds(raw_labels, point),
        analog_rate_hz=analog_rate_hz,
        analog_labels=analog_labels,
        analog=analog,
        frame_rate_hz=frame_rate,
        frames_source=count.source,
        warnings=(count.warning,) if count.warning else (),
    )


def _analog_rate(header: dict, params: dict) -> float:
    """Analog sample rate: ezc3d's header value, else ANALOG:RATE (ezc3d gives 0 when POINT:RATE is 0)."""
    rate = float(header["analogs"]["frame_rate"])
    if rate > 0:
        return rate
    v = params.get("ANALOG", {}).get("RATE", {})
    v = v.get("value", []) if isinstance(v, dict) else []
    try:
        return float(np.asarray(v, dtype=np.float64).ravel()[0])
    except (IndexError, TypeError, ValueError):
        return 0.0
