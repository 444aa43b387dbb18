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

__all__ = ["C3DTrial", "ChannelNotFoundError", "point_kinds", "read_c3d", "strip_subject_prefix"]

# C3D POINT:UNITS -> factor to millimetres.
_UNIT_TO_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0, "": 1.0}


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
    n_frames : int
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

    @property
    def marker_labels(self) -> list[str]:
        """Labels of the physical markers (model outputs such as joint angles excluded)."""
        return [lab for lab, k in zip(self.labels, self.kinds, strict=True) if k == "marker"]

    @property
    def duration_s(self) -> float:
        return self.n_frames / self.point_rate_hz

    def frame_times_ns(self) -> np.ndarray:
        """MoCap-clock time of every point frame, shape (F,), int64 ns: ``(first_frame + i) / rate``."""
        frames = self.first_frame + np.arange(self.n_frames, dtype=np.float64)
        return np.round(frames * (NS_PER_S / self.point_rate_hz)).astype(np.int64)

    def analog_times_ns(self) -> np.ndarray:
        """MoCap-clock time of every analog sample, shape (S,), int64 ns."""
        n = self.analog.shape[1] if self.analog.ndim == 2 else 0
        if not self.analog_rate_hz or n == 0:
            return np.zeros(0, dtype=np.int64)
        t0_ns = round(self.first_frame * 1e9 / self.point_rate_hz)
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
    scale_bytes = head[12:16]
    data_start = struct.unpack(end + "H", head[16:18])[0]
    if processor == 2:  # DEC float: swap words and divide by 4 to get IEEE; only its sign matters here
        scale = struct.unpack("<f", scale_bytes[2:4] + scale_bytes[0:2])[0]
    else:
        scale = struct.unpack(end + "f", scale_bytes)[0]
    return _RawHeader(n_points, analog, first, last, data_start, scale < 0)


def read_c3d(path: str | os.PathLike) -> C3DTrial:
    """Read a C3D trial.

    Parameters
    ----------
    path : str or PathLike

    Returns
    -------
    C3DTrial

    Raises
    ------
    ValueError
        Not a C3D file, truncated, or inconsistent; the message names the file.
    OSError
        The file cannot be opened.
    """
    import ezc3d  # imported here: keeps `import fluo_common.io` cheap

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such C3D file")
    raw = _read_raw_header(path)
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
    if not rate > 0:
        raise ValueError(f"{path}: POINT:RATE is {rate}, must be positive")
    first = int(header["points"]["first_frame"])

    pts = np.asarray(data["points"], dtype=np.float64)  # (4, N, F)
    n_points = pts.shape[1]
    n_frames = pts.shape[2]
    raw_labels = [str(s) for s in _param_strings(point, "LABELS")]
    # ezc3d concatenates LABELS2, LABELS3 ... only when present; be explicit about a mismatch.
    extra = 2
    while len(raw_labels) < n_points and f"LABELS{extra}" in point:
        raw_labels += _param_strings(point, f"LABELS{extra}")
        extra += 1
    if len(raw_labels) < n_points:
        raise ValueError(f"{path}: POINT:LABELS has {len(raw_labels)} labels for {n_points} points")
    raw_labels = raw_labels[:n_points]

    an = np.asarray(data["analogs"], dtype=np.float64)  # (1, C, S)
    n_channels = an.shape[1] if an.ndim == 3 else 0
    analog_rate = float(header["analogs"]["frame_rate"]) if n_channels else 0.0

    file_frames = raw.last_frame_1based - raw.first_frame_1based + 1
    if file_frames > 0 and n_frames < file_frames:
        raise ValueError(f"{path}: truncated C3D file: the header announces {file_frames} frames, "
                         f"the file holds {n_frames}")
    if raw.data_start_block >= 2 and file_frames > 0:
        word = 4 if raw.float_data else 2
        need = (raw.data_start_block - 1) * 512 + file_frames * (raw.n_points * 4 + raw.analog_per_frame) * word
        have = path.stat().st_size
        if have < need:
            raise ValueError(f"{path}: truncated C3D file: {have} bytes, {need} needed for {file_frames} frames")

    units = (_param_strings(point, "UNITS") or ["mm"])[0].lower()
    if units not in _UNIT_TO_MM:
        raise ValueError(f"{path}: POINT:UNITS is {units!r}; supported: mm, cm, m")
    xyz = np.transpose(pts[:3], (2, 1, 0)) * _UNIT_TO_MM[units]  # (F, N, 3)

    meta = data.get("meta_points", {}) or {}
    if "residuals" in meta and np.size(meta["residuals"]) == n_frames * n_points:
        residuals = np.asarray(meta["residuals"], dtype=np.float64).reshape(n_points, n_frames).T.copy()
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
        point_rate_hz=rate,
        n_frames=n_frames,
        first_frame=first,
        points_mm=xyz,
        visible=~invalid,
        residuals=residuals,
        kinds=point_kinds(raw_labels, point),
        analog_rate_hz=analog_rate_hz,
        analog_labels=analog_labels,
        analog=analog,
    )
