"""Fluoroscopy series from DICOM (pydicom): one multi-frame file or a folder of per-frame files.

What is read, and from where
----------------------------
* Order and acquisition index. A multi-frame file is in acquisition order; its frames are 0..F-1. A folder
  of single-frame files is ordered by InstanceNumber (never by file name); the acquisition index of a
  frame is ``InstanceNumber - 1``, so a missing file shows as a gap in
  :attr:`FluoroSeries.acquisition_indices`. Without InstanceNumber the files are ordered by their
  acquisition times and, when FrameTime is known, indexed by ``round((t - t_first) / FrameTime)``.
  Duplicate instance numbers, and instance numbers that contradict the acquisition times, are refused:
  a frame is never silently reordered or duplicated.
* Timing, on the fluoroscope's own clock, int64 ns (:attr:`FluoroSeries.frame_times_ns`). The first
  frame is at the acquisition date-time when the file records one (AcquisitionDateTime, else
  AcquisitionDate/Time, else ContentDate/Time; as ns since 1970-01-01, naive times read as UTC), else at
  0. Later frames follow, in this order of preference: the per-file acquisition times of a folder (when
  they are all distinct), the enhanced per-frame FrameAcquisitionDateTime, FrameTimeVector (ms between
  frames), FrameTime (ms per frame), CineRate (frames/s), or ``frame_time_ms`` given by the caller.
  :attr:`FluoroSeries.timing_source` names what was used (None: no timing at all, every time is the
  first frame's).
* Geometry: DistanceSourceToDetector -> ``sid_mm``; ImagerPixelSpacing, else PixelSpacing (also from a
  shared functional group) -> ``pixel_spacing_mm`` (row, column); DistanceSourceToPatient ->
  ``source_to_patient_mm``. Each is None when absent: never guessed.
* Exposure: ExposureTimeInuS (us), else ExposureTime (ms) -> ``exposure_ms``, the length of one pulse
  (the registration smears its renderings by the bone's motion during it); None when absent.
* Privacy: only the numbers above leave this module. No dataset is kept, so patient tags (PatientName,
  PatientID, PatientBirthDate, ...) are never passed on.

Pixel data are read lazily, one frame at a time: native (uncompressed) frames straight from their file
offset, compressed ones through pydicom's decoders with ``pydicom.pixels.pixel_array(path, index=i)``:
JPEG baseline and extended (12-bit) and lossless (pylibjpeg-libjpeg, Pillow), JPEG-LS, JPEG 2000
(pylibjpeg-openjpeg, Pillow), RLE. A JPEG frame that every pydicom plugin refuses is given to libjpeg-turbo
(imagecodecs) before the file is refused: some 12-bit JPEG extended writers emit scan parameters that a
strict decoder rejects (pydicom's ``JPEG-lossy.dcm``; its corrected copy ``JPGExtended.dcm`` decodes to the
same pixels within one grey level). Deflated Explicit VR Little Endian files (the whole dataset
zlib-compressed) have no file offsets to read from: their pixel data are inflated once, when the file is
opened, and held in memory. Files are checked when the series is opened: a missing preamble, truncated or
wrong-length pixel data, a folder with mixed sizes each raise a ``ValueError`` naming the file, and a frame
no decoder can read raises one line naming the file, the transfer syntax and each decoder's reason.
"""

from __future__ import annotations

import datetime as _dt
import os
import struct
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["FluoroSeries", "exposure_time_ms", "read_fluoro"]

_PIXEL_DATA = 0x7FE00010
_NOT_DICOM_SUFFIXES = {".txt", ".md", ".json", ".yaml", ".yml", ".csv", ".xml", ".html", ".png", ".jpg"}


@dataclass(frozen=True)
class _FileInfo:
    """What one DICOM file contributes (numbers only, no dataset)."""

    path: Path
    rows: int
    columns: int
    n_frames: int
    bits_allocated: int
    bits_stored: int
    signed: bool
    photometric: str
    transfer_syntax: str
    encapsulated: bool
    big_endian: bool
    pixel_offset: int
    instance_number: int | None
    start_ns: int | None
    start_source: str | None
    frame_offsets_ms: tuple[float, ...] | None
    frame_offsets_source: str | None
    per_frame_ns: tuple[int, ...] | None
    frame_time_ms: float | None
    sid_mm: float | None
    pixel_spacing_mm: tuple[float, float] | None
    source_to_patient_mm: float | None
    modality: str
    series_uid: str
    exposure_ms: float | None = None
    pixel_bytes: bytes | None = None  # the inflated native pixel data of a deflated file

    @property
    def frame_bytes(self) -> int:
        return self.rows * self.columns * (self.bits_allocated // 8)

    @property
    def dtype(self) -> np.dtype:
        kind = "i" if self.signed else "u"
        return np.dtype(f"{'>' if self.big_endian else '<'}{kind}{self.bits_allocated // 8}")


class FluoroSeries:
    """A fluoroscopy sequence; frames are decoded on demand.

    Attributes
    ----------
    source : Path
        The file or folder it was read from.
    files : list of Path
        The file of every frame (one entry per frame; the same file for a multi-frame object).
    n_frames, rows, columns : int
    frame_times_ns : ndarray, shape (F,), int64
        Fluoroscope clock (see the module notes).
    frame_time_ms : float or None
        Nominal frame interval (FrameTime, mean FrameTimeVector step, 1000 / CineRate, or the median
        step of the acquisition times).
    timing_source : str or None
        The tag the times come from.
    acquisition_indices : ndarray, shape (F,), int
        Original acquisition frame numbers (0-based), with gaps where frames are missing.
    sid_mm, source_to_patient_mm : float or None
    pixel_spacing_mm : tuple (row, col) or None
    exposure_ms : float or None
        Length of one exposure pulse, ms (ExposureTimeInuS, else ExposureTime), of the first file.
    bits_stored, bits_allocated : int
    photometric_interpretation : str
        MONOCHROME2 (or MONOCHROME1: then low values are bright; pixels are passed on unchanged).
    transfer_syntax : str
        Name of the transfer syntax of the (first) file.
    modality : str
    skipped : list of str
        Files left out by ``read_fluoro(..., skip_unreadable=True)``, each message naming the file and why.
    """

    def __init__(self, source: Path, infos: list[_FileInfo], frame_refs: list[tuple[int, int]],
                 frame_times_ns: np.ndarray, frame_time_ms: float | None, timing_source: str | None,
                 acquisition_indices: np.ndarray):
        first = infos[0]
        self.source = source
        self._infos = infos
        self._refs = frame_refs  # per frame: (index into infos, frame index within that file)
        self.files = [infos[k].path for k, _ in frame_refs]
        self.n_frames = len(frame_refs)
        self.rows = first.rows
        self.columns = first.columns
        self.frame_times_ns = frame_times_ns
        self.frame_time_ms = frame_time_ms
        self.timing_source = timing_source
        self.acquisition_indices = acquisition_indices
        self.skipped: list[str] = []  # files left out by read_fluoro(..., skip_unreadable=True), with why
        self.sid_mm = first.sid_mm
        self.pixel_spacing_mm = first.pixel_spacing_mm
        self.source_to_patient_mm = first.source_to_patient_mm
        self.exposure_ms = first.exposure_ms
        self.bits_stored = first.bits_stored
        self.bits_allocated = first.bits_allocated
        self.photometric_interpretation = first.photometric
        self.transfer_syntax = _syntax_name(first.transfer_syntax)
        self.modality = first.modality

    def __len__(self) -> int:
        return self.n_frames

    def __repr__(self) -> str:
        return (f"FluoroSeries({str(self.source)!r}, frames={self.n_frames}, {self.rows}x{self.columns}, "
                f"frame_time_ms={self.frame_time_ms}, sid_mm={self.sid_mm})")

    @property
    def dtype(self) -> np.dtype:
        """Pixel type of :meth:`frame`: uint8, uint16 (int8/int16 for signed data)."""
        return np.dtype(f"{'i' if self._infos[0].signed else 'u'}{self.bits_allocated // 8}")

    @property
    def missing_indices(self) -> np.ndarray:
        """Acquisition indices absent between the first and the last frame (dropped frames)."""
        a = self.acquisition_indices
        if a.size == 0:
            return np.zeros(0, dtype=np.int64)
        return np.setdiff1d(np.arange(a[0], a[-1] + 1), a)

    def frame(self, i: int) -> np.ndarray:
        """Pixels of frame ``i`` (position in the series, not acquisition index), shape (rows, columns).

        uint16 (or uint8 for 8-bit data; int16 for signed data); bits above BitsStored are cleared.
        """
        if not -self.n_frames <= i < self.n_frames:
            raise IndexError(f"{self.source}: frame {i} out of range (0..{self.n_frames - 1})")
        k, j = self._refs[i]
        return _decode(self._infos[k], j)

    def iter_frames(self, out: Callable[[int], np.ndarray] | None = None, start: int = 0) -> Iterator[np.ndarray]:
        """Every frame in order from frame ``start`` (compressed multi-frame files are decoded in one pass).

        ``out(i)``, when given, returns the array frame ``i`` is written into (shape (rows, columns),
        the frame dtype of :meth:`frame`, writable) and that array is yielded: uncompressed pixels are
        read straight into it (the fluoroscopy replay reads them into the message it publishes).
        ``start`` > 0 skips the frames before it without decoding them (a restarted replay resumes there).
        """
        i = max(0, int(start))
        while i < self.n_frames:
            k, j = self._refs[i]
            info = self._infos[k]
            if info.encapsulated and info.n_frames > 1 and j == 0:
                for arr in _iter_encapsulated(info):
                    yield arr if out is None else _copy_into(out(i), arr)
                    i += 1
                continue
            yield _decode(info, j, None if out is None else out(i))
            i += 1


def read_fluoro(path: str | os.PathLike, *, frame_time_ms: float | None = None,
                skip_unreadable: bool = False) -> FluoroSeries:
    """Open a fluoroscopy sequence: a multi-frame DICOM file or a folder of per-frame DICOM files.

    Parameters
    ----------
    path : str or PathLike
    frame_time_ms : float, optional
        Frame interval to use only when the files carry no timing at all.
    skip_unreadable : bool
        In a folder of per-frame files, leave out a file that is not DICOM, unreadable or truncated
        instead of refusing the folder; each is named with its reason in :attr:`FluoroSeries.skipped`
        and its frame becomes a gap in ``acquisition_indices`` (the replay: a corrupt frame in the middle
        of a session is reported and the rest replays, issue 15). A folder left with no readable file is
        still refused.

    Returns
    -------
    FluoroSeries

    Raises
    ------
    ValueError
        Not DICOM, truncated or inconsistent pixel data, mixed sizes, ambiguous order; names the file.
    OSError
        The path does not exist or cannot be read.
    """
    path = Path(path)
    if path.is_dir():
        return _read_folder(path, frame_time_ms, skip_unreadable)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such DICOM file or folder")
    info = _scan_file(path)
    _check_decodes(info)
    n = info.n_frames
    refs = [(0, j) for j in range(n)]
    times, ft_ms, source = _file_times(info, frame_time_ms)
    return FluoroSeries(path, [info], refs, times, ft_ms, source, np.arange(n, dtype=np.int64))


# --- one file ------------------------------------------------------------------------------------------


def _scan_file(path: Path) -> _FileInfo:
    import pydicom
    from pydicom.errors import InvalidDicomError

    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            ds = pydicom.dcmread(path, defer_size=1024)
    except InvalidDicomError:
        raise ValueError(f"{path}: not a DICOM file (no 128-byte preamble with 'DICM' and file meta "
                         f"information)") from None
    except (EOFError, struct.error, OSError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{path}: unreadable DICOM file ({exc.__class__.__name__}: {exc})") from None
    for w in caught:
        text = str(w.message)
        if "End of file" in text or "truncat" in text.lower():
            raise ValueError(f"{path}: truncated DICOM file ({text})")
    size = path.stat().st_size

    raw = ds.get_item(_PIXEL_DATA, keep_deferred=True)
    if raw is None:
        raise ValueError(f"{path}: no pixel data (7FE0,0010); truncated or not an image")
    rows, cols = _int(ds, "Rows", path), _int(ds, "Columns", path)
    spp = int(ds.get("SamplesPerPixel", 1) or 1)
    if spp != 1:
        raise ValueError(f"{path}: SamplesPerPixel is {spp}; fluoroscopy must be monochrome (1)")
    bits = _int(ds, "BitsAllocated", path)
    if bits not in (8, 16):
        raise ValueError(f"{path}: BitsAllocated is {bits}; supported: 8, 16")
    stored = int(ds.get("BitsStored", bits) or bits)
    n_frames = int(ds.get("NumberOfFrames", 1) or 1)
    if rows <= 0 or cols <= 0 or n_frames <= 0:
        raise ValueError(f"{path}: Rows={rows}, Columns={cols}, NumberOfFrames={n_frames} must be positive")
    syntax = ds.file_meta.get("TransferSyntaxUID")
    if syntax is None:
        raise ValueError(f"{path}: file meta information has no TransferSyntaxUID")
    encapsulated = bool(syntax.is_encapsulated)
    offset = int(raw.value_tell)
    pixel_bytes = None

    if syntax.is_deflated:  # offsets point into the inflated stream, not the file: keep the pixels
        if encapsulated:
            raise ValueError(f"{path}: deflated and encapsulated pixel data ({syntax}) is not supported")
        pixel_bytes = _inflated_pixels(ds, path, rows=rows, cols=cols, n_frames=n_frames, bits=bits)
    elif encapsulated:
        _check_fragments(path, offset, n_frames, size, little=syntax.is_little_endian)
    else:
        expected = rows * cols * n_frames * bits // 8
        length = int(raw.length)
        if length == 0xFFFFFFFF:
            raise ValueError(f"{path}: native pixel data with undefined length")
        if offset + min(length, expected) > size:
            raise ValueError(f"{path}: truncated pixel data: {size - offset} bytes in the file, {expected} "
                             f"needed for {n_frames} frame(s) of {rows}x{cols} at {bits} bits")
        if length not in (expected, expected + 1):
            raise ValueError(f"{path}: wrong pixel data length: {length} bytes, expected {expected} for "
                             f"{n_frames} frame(s) of {rows}x{cols} at {bits} bits")

    start_ns, start_src = _start_time(ds)
    offsets, off_src, ft_ms = _frame_offsets(ds, n_frames)
    return _FileInfo(
        path=path, rows=rows, columns=cols, n_frames=n_frames, bits_allocated=bits, bits_stored=stored,
        signed=int(ds.get("PixelRepresentation", 0) or 0) == 1,
        photometric=str(ds.get("PhotometricInterpretation", "MONOCHROME2")),
        transfer_syntax=str(syntax), encapsulated=encapsulated, big_endian=not syntax.is_little_endian,
        pixel_offset=offset, instance_number=_opt_int(ds.get("InstanceNumber")),
        start_ns=start_ns, start_source=start_src, frame_offsets_ms=offsets, frame_offsets_source=off_src,
        per_frame_ns=_per_frame_times(ds, n_frames), frame_time_ms=ft_ms,
        sid_mm=_opt_float(ds.get("DistanceSourceToDetector")),
        pixel_spacing_mm=_spacing(ds),
        source_to_patient_mm=_opt_float(ds.get("DistanceSourceToPatient")),
        modality=str(ds.get("Modality", "")), series_uid=str(ds.get("SeriesInstanceUID", "")),
        pixel_bytes=pixel_bytes, exposure_ms=_exposure_ms(ds),
    )


def _exposure_ms(ds) -> float | None:
    """ExposureTimeInuS (0018,8150) / 1000, else ExposureTime (0018,1150), ms; None when absent or not
    positive."""
    us = _opt_float(ds.get("ExposureTimeInuS"))
    return us / 1000.0 if us is not None else _opt_float(ds.get("ExposureTime"))


def exposure_time_ms(path: str | os.PathLike) -> tuple[float | None, Path]:
    """The exposure time of a fluoroscopy series from its first file's header only (no pixel data read).

    Parameters
    ----------
    path : str or PathLike
        A DICOM file or a folder of per-frame files (the first candidate file by name is read).

    Returns
    -------
    (float or None, Path)
        The exposure time in ms (ExposureTimeInuS / 1000, else ExposureTime; None when the header has
        neither) and the file it was read from.

    Raises
    ------
    ValueError
        The path holds no DICOM file, or the file is not DICOM.
    """
    import pydicom
    from pydicom.errors import InvalidDicomError

    path = Path(path)
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if _is_candidate(p))
        if not files:
            raise ValueError(f"{path}: no DICOM files in this folder")
        path = files[0]
    try:
        ds = pydicom.dcmread(path, stop_before_pixels=True)
    except (InvalidDicomError, OSError, EOFError, struct.error, ValueError) as exc:
        raise ValueError(f"{path}: unreadable DICOM header ({exc.__class__.__name__}: {exc})") from None
    return _exposure_ms(ds), path


def _inflated_pixels(ds, path: Path, *, rows: int, cols: int, n_frames: int, bits: int) -> bytes:
    """The native pixel data of a deflated file (pydicom inflated the dataset while reading it)."""
    try:
        data = ds.PixelData
    except Exception as exc:  # a deferred read of a damaged stream: name the file
        raise ValueError(f"{path}: unreadable deflated pixel data ({exc.__class__.__name__}: {exc})") from None
    expected = rows * cols * n_frames * bits // 8
    if not isinstance(data, bytes) or len(data) not in (expected, expected + 1):
        got = len(data) if isinstance(data, (bytes, bytearray)) else 0
        raise ValueError(f"{path}: wrong pixel data length: {got} bytes after inflating, expected {expected} "
                         f"for {n_frames} frame(s) of {rows}x{cols} at {bits} bits")
    return data


def _check_fragments(path: Path, offset: int, n_frames: int, size: int, *, little: bool) -> None:
    """Walk the items of encapsulated pixel data (without reading them) up to the sequence delimiter."""
    end = "<" if little else ">"
    n_items = 0
    bot_len = None
    with path.open("rb") as f:
        f.seek(offset)
        while True:
            head = f.read(8)
            if len(head) < 8:
                raise ValueError(f"{path}: truncated pixel data: the file ends inside the compressed frames "
                                 f"(after {max(n_items - 1, 0)} fragment(s), no sequence delimiter)")
            group, elem, length = struct.unpack(end + "HHI", head)
            if (group, elem) == (0xFFFE, 0xE0DD):
                break
            if (group, elem) != (0xFFFE, 0xE000):
                raise ValueError(f"{path}: corrupt compressed pixel data (item tag "
                                 f"({group:04X},{elem:04X}) at byte {f.tell() - 8})")
            if f.tell() + length > size:
                raise ValueError(f"{path}: truncated pixel data: a compressed fragment of {length} bytes runs "
                                 f"past the end of the file")
            if bot_len is None:
                bot_len = length
            f.seek(length, os.SEEK_CUR)
            n_items += 1
    fragments = n_items - 1
    bot_frames = (bot_len or 0) // 4
    if fragments < 1:
        raise ValueError(f"{path}: compressed pixel data has no fragments")
    if bot_frames and bot_frames != n_frames:
        raise ValueError(f"{path}: wrong pixel data length: the offset table lists {bot_frames} frames, "
                         f"NumberOfFrames is {n_frames}")
    if fragments < n_frames:
        raise ValueError(f"{path}: wrong pixel data length: {fragments} compressed fragment(s) for "
                         f"{n_frames} frames")


def _decode(info: _FileInfo, j: int, out: np.ndarray | None = None) -> np.ndarray:
    held = info.pixel_bytes is not None
    if out is not None and (info.encapsulated or held or out.dtype != info.dtype
                            or out.shape != (info.rows, info.columns)):
        return _copy_into(out, _decode(info, j))
    if info.encapsulated:
        import pydicom.pixels

        try:
            arr = pydicom.pixels.pixel_array(info.path, index=j if info.n_frames > 1 else None)
        except Exception as exc:  # decoder plugins raise many types; say which file, syntax and why
            arr = _fallback_decode(info, j, _one_line(exc))
        return _finish(info, np.asarray(arr))
    if held:
        n = info.rows * info.columns
        arr = np.frombuffer(info.pixel_bytes, dtype=info.dtype, count=n, offset=j * info.frame_bytes)
        return _finish(info, arr.reshape(info.rows, info.columns))
    # read into a buffer of our own (writable): for native-order data _finish then works in place
    arr = np.empty((info.rows, info.columns), dtype=info.dtype) if out is None else out
    with info.path.open("rb", buffering=0) as f:
        f.seek(info.pixel_offset + j * info.frame_bytes)
        got = f.readinto(memoryview(arr).cast("B"))
    if got != info.frame_bytes:
        raise ValueError(f"{info.path}: truncated pixel data in frame {j}")
    res = _finish(info, arr, owned=True)
    return res if out is None or res is out else _copy_into(out, res)


def _copy_into(out: np.ndarray, arr: np.ndarray) -> np.ndarray:
    if out.shape != arr.shape:
        raise ValueError(f"frame of shape {arr.shape} cannot go into an array of shape {out.shape}")
    np.copyto(out, arr, casting="same_kind")
    return out


def _iter_encapsulated(info: _FileInfo) -> Iterator[np.ndarray]:
    import pydicom.pixels

    done = 0
    try:
        for arr in pydicom.pixels.iter_pixels(info.path):
            frame = _finish(info, np.asarray(arr))
            done += 1
            yield frame
    except Exception:  # the rest frame by frame: the fallback decoder, or one line saying why not
        for j in range(done, info.n_frames):
            yield _decode(info, j)


# JPEG processes libjpeg-turbo (imagecodecs) also decodes: baseline, extended (12-bit), lossless.
_JPEG_SYNTAXES = {"1.2.840.10008.1.2.4.50": "jpeg8", "1.2.840.10008.1.2.4.51": "jpeg8",
                  "1.2.840.10008.1.2.4.57": "ljpeg", "1.2.840.10008.1.2.4.70": "ljpeg"}


def _fallback_decode(info: _FileInfo, j: int, why: str) -> np.ndarray:
    """Frame ``j`` of a JPEG file every pydicom plugin refused, by libjpeg-turbo; else one-line ValueError."""
    name = _syntax_name(info.transfer_syntax)
    codec = _JPEG_SYNTAXES.get(info.transfer_syntax)
    if codec is not None:
        try:
            import imagecodecs
            from pydicom.encaps import get_frame

            with info.path.open("rb") as f:
                f.seek(info.pixel_offset)
                fragment = get_frame(f, j, number_of_frames=info.n_frames,
                                     endianness=">" if info.big_endian else "<")
            decode = imagecodecs.jpeg8_decode if codec == "jpeg8" else imagecodecs.ljpeg_decode
            return np.asarray(decode(fragment))
        except Exception as exc:
            why = f"{why}; imagecodecs: {_one_line(exc)}"
    raise ValueError(f"{info.path}: cannot decode frame {j} ({name}): {why}") from None


def _one_line(exc: BaseException) -> str:
    """pydicom lists each plugin's reason on its own line: join them, the header line dropped."""
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    if len(lines) > 1 and lines[0].endswith(":"):
        lines = lines[1:]
    return "; ".join(ln[:200] for ln in lines) or exc.__class__.__name__


def _finish(info: _FileInfo, arr: np.ndarray, *, owned: bool = False) -> np.ndarray:
    if arr.shape != (info.rows, info.columns):
        raise ValueError(f"{info.path}: decoded frame has shape {arr.shape}, expected "
                         f"({info.rows}, {info.columns})")
    out_dtype = np.dtype(f"{'i' if info.signed else 'u'}{info.bits_allocated // 8}")
    if not (owned and arr.dtype == out_dtype):  # a buffer of our own is used as it is
        arr = arr.astype(out_dtype, copy=True)
    if not info.signed and info.bits_stored < info.bits_allocated:
        arr &= out_dtype.type((1 << info.bits_stored) - 1)
    return arr


def _check_decodes(info: _FileInfo) -> None:
    """Decode frame 0 of a compressed file once, so a missing decoder is reported when opening."""
    if info.encapsulated:
        _decode(info, 0)


# --- folder --------------------------------------------------------------------------------------------


def _is_candidate(p: Path) -> bool:
    return (p.is_file() and not p.name.startswith(".") and p.name.upper() != "DICOMDIR"
            and p.suffix.lower() not in _NOT_DICOM_SUFFIXES)


def _read_folder(folder: Path, frame_time_ms: float | None, skip_unreadable: bool = False) -> FluoroSeries:
    files = sorted(p for p in folder.iterdir() if _is_candidate(p))
    if not files:
        raise ValueError(f"{folder}: no DICOM files in this folder")
    skipped: list[str] = []
    if skip_unreadable:
        infos = []
        for p in files:
            try:
                infos.append(_scan_file(p))
            except ValueError as exc:
                skipped.append(str(exc))
        if not infos:
            raise ValueError(f"{folder}: no readable DICOM file ({len(skipped)} skipped: {skipped[0]})")
    else:
        infos = [_scan_file(p) for p in files]
    series = _series_of_folder(folder, infos, frame_time_ms)
    series.skipped = skipped
    return series


def _series_of_folder(folder: Path, infos: list, frame_time_ms: float | None) -> FluoroSeries:
    if len(infos) > 1:
        multi = [i.path.name for i in infos if i.n_frames > 1]
        if multi:
            raise ValueError(f"{folder}: a folder must hold single-frame files; {multi[0]} has several frames")
        ref = infos[0]
        for i in infos[1:]:
            if (i.rows, i.columns) != (ref.rows, ref.columns):
                raise ValueError(f"{folder}: mixed frame sizes: {ref.path.name} is {ref.rows}x{ref.columns}, "
                                 f"{i.path.name} is {i.rows}x{i.columns}")
            if (i.bits_allocated, i.signed) != (ref.bits_allocated, ref.signed):
                raise ValueError(f"{folder}: mixed pixel formats: {ref.path.name} and {i.path.name}")
            if i.series_uid != ref.series_uid:
                raise ValueError(f"{folder}: files of different series: {ref.path.name} and {i.path.name}")
    elif infos[0].n_frames > 1:
        info = infos[0]
        _check_decodes(info)
        times, ft_ms, source = _file_times(info, frame_time_ms)
        return FluoroSeries(folder, infos, [(0, j) for j in range(info.n_frames)], times, ft_ms, source,
                            np.arange(info.n_frames, dtype=np.int64))

    starts = [i.start_ns for i in infos]
    have_times = all(s is not None for s in starts) and len(set(starts)) == len(starts)
    numbers = [i.instance_number for i in infos]
    ft_known = next((i.frame_time_ms for i in infos if i.frame_time_ms), None)
    if all(n is not None for n in numbers):
        dup = sorted({n for n in numbers if numbers.count(n) > 1})
        if dup:
            names = [i.path.name for i in infos if i.instance_number == dup[0]]
            raise ValueError(f"{folder}: duplicate InstanceNumber {dup[0]} ({', '.join(names)})")
        order = sorted(range(len(infos)), key=lambda k: numbers[k])
        acq = np.array([numbers[k] - 1 for k in order], dtype=np.int64)
        if have_times:
            t = [starts[k] for k in order]
            bad = next((m for m in range(1, len(t)) if t[m] <= t[m - 1]), None)
            if bad is not None:
                a, b = infos[order[bad - 1]].path.name, infos[order[bad]].path.name
                raise ValueError(f"{folder}: InstanceNumber order and acquisition times disagree "
                                 f"({a} before {b} by number, after it by time)")
    elif have_times:
        order = sorted(range(len(infos)), key=lambda k: starts[k])
        if ft_known:
            t0 = starts[order[0]]
            acq = np.array([round((starts[k] - t0) / (ft_known * 1e6)) for k in order], dtype=np.int64)
            if np.any(np.diff(acq) <= 0):
                acq = np.arange(len(order), dtype=np.int64)
        else:
            acq = np.arange(len(order), dtype=np.int64)
    else:
        raise ValueError(f"{folder}: cannot order the files: they carry neither InstanceNumber nor distinct "
                         f"acquisition times (file names are not an acquisition order)")

    infos = [infos[k] for k in order]
    _check_decodes(infos[0])
    refs = [(k, 0) for k in range(len(infos))]
    if have_times:
        times = np.array([i.start_ns for i in infos], dtype=np.int64)
        source = infos[0].start_source
        steps = np.diff(times) / np.maximum(np.diff(acq), 1)
        ft_ms = ft_known if ft_known else (float(np.median(steps)) / 1e6 if steps.size else None)
    else:
        ft_ms = ft_known or frame_time_ms
        t0 = infos[0].start_ns or 0
        if ft_ms:
            times = t0 + np.round((acq - acq[0]) * ft_ms * 1e6).astype(np.int64)
            source = "FrameTime" if ft_known else "frame_time_ms argument"
        else:
            times = np.full(len(infos), t0, dtype=np.int64)
            source = None
    return FluoroSeries(folder, infos, refs, times, ft_ms, source, acq)


def _file_times(info: _FileInfo, frame_time_ms: float | None) -> tuple[np.ndarray, float | None, str | None]:
    n = info.n_frames
    t0 = info.start_ns or 0
    if info.per_frame_ns is not None:
        times = np.asarray(info.per_frame_ns, dtype=np.int64)
        step = float(np.median(np.diff(times))) / 1e6 if n > 1 else None
        return times, info.frame_time_ms or step, "FrameAcquisitionDateTime"
    if info.frame_offsets_ms is not None:
        offs = np.asarray(info.frame_offsets_ms, dtype=np.float64)
        return t0 + np.round(offs * 1e6).astype(np.int64), info.frame_time_ms, info.frame_offsets_source
    if frame_time_ms and n > 1:
        offs = np.arange(n) * float(frame_time_ms)
        return t0 + np.round(offs * 1e6).astype(np.int64), float(frame_time_ms), "frame_time_ms argument"
    source = info.start_source if n == 1 else None
    return np.full(n, t0, dtype=np.int64), None, source


# --- tags ----------------------------------------------------------------------------------------------


def _int(ds, keyword: str, path: Path) -> int:
    v = ds.get(keyword)
    if v is None or v == "":
        raise ValueError(f"{path}: required tag {keyword} is missing")
    try:
        return int(v)
    except (TypeError, ValueError):
        raise ValueError(f"{path}: tag {keyword} is not an integer ({v!r})") from None


def _opt_int(v) -> int | None:
    try:
        return None if v is None or v == "" else int(v)
    except (TypeError, ValueError):
        return None


def _opt_float(v) -> float | None:
    try:
        f = None if v is None or v == "" else float(v)
    except (TypeError, ValueError):
        return None
    return f if f is not None and np.isfinite(f) and f > 0 else None


def _spacing(ds) -> tuple[float, float] | None:
    candidates = [ds.get("ImagerPixelSpacing"), ds.get("PixelSpacing")]
    shared = ds.get("SharedFunctionalGroupsSequence")
    if shared:
        measures = shared[0].get("PixelMeasuresSequence")
        if measures:
            candidates.append(measures[0].get("PixelSpacing"))
    for v in candidates:
        if v is None or v == "":
            continue
        try:
            seq = [v] if isinstance(v, (str, bytes)) or not hasattr(v, "__iter__") else list(v)
            vals = [float(x) for x in seq]
        except (TypeError, ValueError):
            continue
        if len(vals) == 1:
            vals = vals * 2
        if len(vals) == 2 and all(np.isfinite(x) and x > 0 for x in vals):
            return (vals[0], vals[1])
    return None


def _frame_offsets(ds, n: int) -> tuple[tuple[float, ...] | None, str | None, float | None]:
    """Per-frame offsets (ms from the first frame), their source and the nominal frame interval."""
    ft = _opt_float(ds.get("FrameTime"))
    vec = ds.get("FrameTimeVector")
    if vec is not None and vec != "" and n > 1:
        try:
            steps = [float(x) for x in vec]
        except (TypeError, ValueError):
            steps = []
        if len(steps) == n:
            # The first entry is the (zero) increment before frame 0; offsets are the running sum.
            offs = np.cumsum([0.0, *steps[1:]])
            return tuple(float(x) for x in offs), "FrameTimeVector", ft or float(np.mean(steps[1:]))
    if ft is not None:
        return tuple(float(k * ft) for k in range(n)), "FrameTime", ft
    rate = _opt_float(ds.get("CineRate"))
    if rate is not None:
        step = 1000.0 / rate
        return tuple(float(k * step) for k in range(n)), "CineRate", step
    return None, None, None


def _per_frame_times(ds, n: int) -> tuple[int, ...] | None:
    groups = ds.get("PerFrameFunctionalGroupsSequence")
    if not groups or len(groups) != n:
        return None
    out = []
    for item in groups:
        content = item.get("FrameContentSequence")
        dt = content[0].get("FrameAcquisitionDateTime") if content else None
        ns = _parse_dt(str(dt)) if dt else None
        if ns is None:
            return None
        out.append(ns)
    return tuple(out) if len(set(out)) == n else None


def _start_time(ds) -> tuple[int | None, str | None]:
    dt = ds.get("AcquisitionDateTime")
    if dt:
        ns = _parse_dt(str(dt))
        if ns is not None:
            return ns, "AcquisitionDateTime"
    for date_kw, time_kw in (("AcquisitionDate", "AcquisitionTime"), ("ContentDate", "ContentTime")):
        tm = ds.get(time_kw)
        if not tm:
            continue
        ns = _parse_dt(str(ds.get(date_kw) or "") + str(tm)) if ds.get(date_kw) else _parse_tm(str(tm))
        if ns is not None:
            return ns, time_kw
    return None, None


def _parse_tm(tm: str) -> int | None:
    """DICOM TM ``HHMMSS.FFFFFF`` (or ``HH:MM:SS``) -> ns since midnight."""
    tm = tm.strip().replace(":", "")
    if not tm:
        return None
    whole, _, frac = tm.partition(".")
    if not whole.isdigit() or len(whole) not in (2, 4, 6) or (frac and not frac.isdigit()):
        return None
    h, m, s = int(whole[0:2]), int(whole[2:4] or 0), int(whole[4:6] or 0)
    us = int((frac + "000000")[:6]) if frac else 0
    return ((h * 60 + m) * 60 + s) * 1_000_000_000 + us * 1000


def _parse_dt(dt: str) -> int | None:
    """DICOM DT ``YYYYMMDDHHMMSS.FFFFFF&ZZXX`` -> ns since the Unix epoch (UTC; naive read as UTC)."""
    dt = dt.strip()
    tz = None
    for sign in ("+", "-"):
        if sign in dt[8:]:
            body, _, z = dt.rpartition(sign)
            if len(z) == 4 and z.isdigit():
                tz = (1 if sign == "+" else -1) * (int(z[:2]) * 60 + int(z[2:]))
                dt = body
            break
    if len(dt) < 8 or not dt[:8].isdigit():
        return None
    try:
        day = _dt.date(int(dt[0:4]), int(dt[4:6]), int(dt[6:8]))
    except ValueError:
        return None
    tod = _parse_tm(dt[8:]) if len(dt) > 8 else 0
    if tod is None:
        return None
    days = (day - _dt.date(1970, 1, 1)).days
    ns = days * 86_400_000_000_000 + tod
    if tz is not None:
        ns -= tz * 60_000_000_000
    return ns


def _syntax_name(uid: str) -> str:
    from pydicom.uid import UID

    u = UID(uid)
    return u.name if u.is_valid and u.name != str(u) else str(uid)
