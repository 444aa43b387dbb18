"""``fluo info`` over other people's files: the ezc3d C3D test collection and pydicom's bundled test files.

Every file goes through the dispatcher as a user would run ``fluo info FILE --json``. It must either be
read with the same numbers as an independent reader (ezc3d for C3D: frames, rates, point labels, analog
channels; pydicom for DICOM: frames, rows, columns and, where pydicom decodes the pixels itself, every
pixel), or be refused with exit status 2 and one line that names the file (no traceback).

The known cases of issue 17 are held explicitly below: the Optotrak C3D whose header and POINT:FRAMES
announce 1149 frames while its data stop after 29 whole frames, the analog-only Kistler C3D, JPEG 2000,
12-bit JPEG extended and deflated DICOM. The ezc3d collection lives in ``../shared/data/c3d/ezc3d``
(``FLUO_SHARED_DATA``; skipped when absent, a failure under ``CI=true``); pydicom's files come with pydicom.
Both collections together take a few seconds.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pydicom
import pytest
from conftest import REPO_ROOT, _shared_data_dir, shared_file
from pydicom.data import get_testdata_file, get_testdata_files

from fluo_common.io.c3d import AnalogOnlyC3DError, decide_frame_count, read_c3d, strip_subject_prefix
from fluo_common.io.dicom import read_fluoro
from fluo_mocap_bringup.cli import main as fluo
from fluo_mocap_bringup.cli.info import c3d_summary

EZC3D = "c3d/ezc3d"
FIXTURE_C3D = REPO_ROOT / "bags" / "fixtures" / "tiny_walk.c3d"
FIXTURE_DCM = REPO_ROOT / "bags" / "fixtures" / "tiny_fluoro.dcm"
PYDICOM_DATA = Path(get_testdata_file("CT_small.dcm")).parent
# Grey levels two JPEG decoders may differ by on a lossy (DCT) frame: IDCT rounding.
LOSSY_JPEG_TOL = 1
_MM_PER_UNIT = {"mm": 1.0, "cm": 10.0, "m": 1000.0}


@pytest.fixture(autouse=True)
def _no_debug(monkeypatch):
    monkeypatch.delenv("FLUO_DEBUG", raising=False)  # a traceback is what is tested against


def _info(capsys, path: Path) -> tuple[dict | None, str | None]:
    """``fluo info PATH --json``: (the JSON, None) or (None, the one error line)."""
    rc = fluo(["info", str(path), "--json"])
    out = capsys.readouterr()
    if rc == 0:
        return json.loads(out.out), None
    assert rc == 2, f"{path.name}: exit status {rc}\n{out.err}"
    lines = out.err.strip().splitlines()
    assert len(lines) == 1, f"{path.name}: not one line:\n{out.err}"
    assert lines[0].startswith("fluo info: error: ") and path.name in lines[0], lines[0]
    assert "Traceback" not in out.err
    return None, lines[0]


# --- C3D: the ezc3d test collection ------------------------------------------------------------------------


def _ezc3d_names() -> list[str]:
    d = _shared_data_dir() / EZC3D
    names = sorted(p.name for p in d.glob("*.c3d")) if d.is_dir() else []
    return names or ["Optotrak.c3d"]  # absent collection: one case, which skips (fails under CI=true)


def _ezc3d_view(path: Path) -> dict:
    """What ezc3d itself reads: frames, rates, labels, analog channels and the point data."""
    import ezc3d

    c = ezc3d.c3d(str(path), extract_forceplat_data=False)
    point, analog = c["parameters"]["POINT"], c["parameters"].get("ANALOG", {})
    points = np.asarray(c["data"]["points"], dtype=np.float64)
    analogs = np.asarray(c["data"]["analogs"], dtype=np.float64)
    n_channels = analogs.shape[1] if analogs.ndim == 3 else 0
    rate = analog.get("RATE", {}).get("value", [0.0])
    return {
        "frames": points.shape[2],
        "point_rate_hz": float(np.ravel(point["RATE"]["value"])[0]),
        "labels": [strip_subject_prefix(s) for s in point["LABELS"]["value"]][: points.shape[1]],
        "analog_channels": n_channels,
        "analog_rate_hz": float(np.ravel(rate)[0]) if n_channels else None,
        "points_mm": points[:3] * _MM_PER_UNIT[(list(point.get("UNITS", {}).get("value", [])) or ["mm"])[0]],
        "analogs": analogs,
    }


@pytest.mark.parametrize("name", _ezc3d_names())
def test_ezc3d_collection_reads_as_ezc3d_or_refuses_in_one_line(capsys, shared_data, name):
    path = shared_file(shared_data, f"{EZC3D}/{name}")
    info, error = _info(capsys, path)
    if info is None:
        pytest.fail(f"refused, although ezc3d reads it: {error}")  # every file of this collection reads
    ref = _ezc3d_view(path)
    assert info["frames"] == ref["frames"]
    assert info["point_rate_hz"] == pytest.approx(ref["point_rate_hz"])
    assert info["labels"] == ref["labels"]
    assert len(info["analog_labels"]) == ref["analog_channels"]
    assert info["analog_rate_hz"] == (pytest.approx(ref["analog_rate_hz"]) if ref["analog_channels"] else None)
    assert info["frame_rate_hz"] > 0 and info["duration_s"] == pytest.approx(info["frames"] / info["frame_rate_hz"],
                                                                              abs=1e-6)
    # the numbers, not only the counts: every visible point and every analog sample as ezc3d has them
    trial = read_c3d(path, allow_analog_only=True)
    xyz = np.transpose(ref["points_mm"], (2, 1, 0))  # (F, N, 3)
    np.testing.assert_allclose(trial.points_mm[trial.visible], xyz[trial.visible], rtol=1e-12)
    if ref["analog_channels"]:
        np.testing.assert_allclose(trial.analog, ref["analogs"][0], rtol=1e-12)


def test_optotrak_reads_the_29_frames_it_holds_and_says_so(capsys, shared_data):
    path = shared_file(shared_data, f"{EZC3D}/Optotrak.c3d")
    info, _ = _info(capsys, path)
    assert (info["frames"], info["point_rate_hz"], len(info["labels"])) == (29, 30.0, 54)
    # as written, the header and POINT:FRAMES both say 1149 (ezc3d rewrites its own POINT:FRAMES copy to 29);
    # the data section ends after exactly 29 frames of 54 float points: those are read, with a warning
    assert info["frames_source"] == "data section"
    (warning,) = info["warnings"]
    assert "Optotrak.c3d" in warning and "1149" in warning and "29 whole frames" in warning
    assert "warning: " in _text(capsys, path)


def test_kistler_analog_only_is_described_and_refused_as_a_marker_trial(capsys, shared_data):
    path = shared_file(shared_data, f"{EZC3D}/Kistler.c3d")
    info, _ = _info(capsys, path)
    assert info["analog_only"] and info["labels"] == [] and info["point_rate_hz"] == 0.0
    assert (info["frames"], info["analog_rate_hz"], len(info["analog_labels"])) == (3969, 600.0, 16)
    assert info["frame_rate_hz"] == 60.0  # 600 Hz / 10 samples per frame
    assert info["duration_s"] == pytest.approx(3969 / 60.0)
    text = _text(capsys, path)
    assert "analog only" in text and "16 channels at 600 Hz" in text
    with pytest.raises(AnalogOnlyC3DError, match=r"Kistler\.c3d: an analog-only C3D file .*not a marker trial"):
        read_c3d(path)
    with pytest.raises(ValueError, match=r"Kistler\.c3d: an analog-only"):
        c3d_summary(path, marker_trial=True)  # what a session's C3D goes through


def _text(capsys, path: Path) -> str:
    assert fluo(["info", str(path)]) == 0
    return capsys.readouterr().out


# --- C3D frame counts: which declaration the bytes support (built from the committed fixture) -------------


def _frames_word_offsets(data: bytes) -> tuple[int, int]:
    """Byte offsets of the header's last-frame word and of POINT:FRAMES's int16 value."""
    start = (data[0] - 1) * 512
    at = data.index(b"FRAMES", start)
    assert data[at + 8] == 2 and data[at + 9] == 0  # int16, no dimensions
    return 8, at + 10


def test_fixture_header_last_frame_wrong_trusts_point_frames(tmp_path):
    data = bytearray(FIXTURE_C3D.read_bytes())
    ref = read_c3d(FIXTURE_C3D)
    last, _ = _frames_word_offsets(bytes(data))
    data[last:last + 2] = (9999).to_bytes(2, "little")
    bad = tmp_path / "wrong_header.c3d"
    bad.write_bytes(bytes(data))
    tr = read_c3d(bad)
    assert tr.n_frames == ref.n_frames and tr.frames_source == "POINT:FRAMES"
    assert "wrong_header.c3d" in tr.warnings[0] and "POINT:FRAMES's" in tr.warnings[0]


def test_fixture_point_frames_wrong_trusts_header(tmp_path):
    data = bytearray(FIXTURE_C3D.read_bytes())
    ref = read_c3d(FIXTURE_C3D)
    _, value = _frames_word_offsets(bytes(data))
    data[value:value + 2] = (9999).to_bytes(2, "little")
    bad = tmp_path / "wrong_param.c3d"
    bad.write_bytes(bytes(data))
    tr = read_c3d(bad)
    assert tr.n_frames == ref.n_frames and tr.frames_source == "header"
    assert "9999" in tr.warnings[0]


def test_fixture_agreeing_counts_have_no_warning():
    tr = read_c3d(FIXTURE_C3D)
    assert tr.frames_source == "header and POINT:FRAMES" and tr.warnings == ()


def test_decide_frame_count_rules():
    kw = {"frame_bytes": 100}
    assert decide_frame_count("a.c3d", header_frames=10, param_frames=10, data_bytes=1000, **kw).n_frames == 10
    # block padding after the last frame is not a frame
    assert decide_frame_count("a.c3d", header_frames=10, param_frames=None, data_bytes=1400, **kw).n_frames == 10
    # of two counts that both fit, the one that fills the data section
    fc = decide_frame_count("a.c3d", header_frames=5, param_frames=10, data_bytes=1000, **kw)
    assert (fc.n_frames, fc.source) == (10, "POINT:FRAMES") and "a.c3d" in fc.warning
    with pytest.raises(ValueError, match=r"a\.c3d: truncated C3D file: the header and POINT:FRAMES announce 10"):
        decide_frame_count("a.c3d", header_frames=10, param_frames=10, data_bytes=950, **kw)
    with pytest.raises(ValueError, match=r"a\.c3d: truncated C3D file: the header announces 12 frames, "
                                         r"POINT:FRAMES 11"):
        decide_frame_count("a.c3d", header_frames=12, param_frames=11, data_bytes=1050, **kw)
    fc = decide_frame_count("a.c3d", header_frames=12, param_frames=11, data_bytes=1000, rest_is_padding=True, **kw)
    assert (fc.n_frames, fc.source) == (10, "data section")


# --- DICOM: pydicom's bundled test files -------------------------------------------------------------------


def _pydicom_names() -> list[str]:
    return sorted(str(Path(p).relative_to(PYDICOM_DATA)) for p in get_testdata_files() if Path(p).is_file())


def _pydicom_frames(path: Path) -> np.ndarray | None:
    """pydicom's own decoding, shape (F, rows, cols), bits above BitsStored cleared; None if it cannot."""
    try:
        ds = pydicom.dcmread(path)
        arr = np.asarray(ds.pixel_array)
    except Exception:
        return None
    n = int(ds.get("NumberOfFrames", 1) or 1)
    arr = arr.reshape(n, int(ds.Rows), int(ds.Columns))
    stored, allocated = int(ds.BitsStored), int(ds.BitsAllocated)
    if int(ds.get("PixelRepresentation", 0) or 0) == 0 and stored < allocated:
        arr = arr & ((1 << stored) - 1)
    return arr


# Read although pydicom's plugins cannot decode them, each checked against its own reference below.
_READ_BEYOND_PYDICOM = {"JPEG-lossy.dcm"}


@pytest.mark.parametrize("name", _pydicom_names())
def test_pydicom_files_read_as_pydicom_or_refuse_in_one_line(capsys, name):
    path = PYDICOM_DATA / name
    info, _error = _info(capsys, path)
    if info is None:
        return  # refused in one line naming the file (checked in _info)
    ds = pydicom.dcmread(path, stop_before_pixels=True)
    n = int(ds.get("NumberOfFrames", 1) or 1)
    assert (info["frames"], info["rows"], info["columns"]) == (n, int(ds.Rows), int(ds.Columns))
    ours = np.stack(list(read_fluoro(path).iter_frames()))
    ref = _pydicom_frames(path)
    if ref is None:
        assert path.name in _READ_BEYOND_PYDICOM, f"{name}: read, but pydicom cannot decode it to compare"
        return
    np.testing.assert_array_equal(ours, ref.astype(ours.dtype))


@pytest.mark.parametrize("name", ["JPEG2000.dcm", "693_J2KI.dcm", "MR_small_jp2klossless.dcm",
                                  "J2K_pixelrep_mismatch.dcm", "JPGExtended.dcm", "image_dfl.dcm"])
def test_known_pydicom_cases_read(capsys, name):
    path = Path(get_testdata_file(name))
    _, error = _info(capsys, path)
    assert error is None, error
    np.testing.assert_array_equal(read_fluoro(path).frame(0), _pydicom_frames(path)[0])


def test_jpeg_extended_12bit_with_bad_scan_header_decodes_like_its_fixed_copy(capsys):
    # pydicom's README: JPGExtended.dcm is the fixed version of JPEG-lossy.dcm (NEMA's NM1_JPLY)
    info, error = _info(capsys, Path(get_testdata_file("JPEG-lossy.dcm")))
    assert error is None, error
    assert (info["frames"], info["rows"], info["columns"], info["bits_stored"]) == (1, 1024, 256, 12)
    lossy = read_fluoro(get_testdata_file("JPEG-lossy.dcm")).frame(0)
    fixed = _pydicom_frames(Path(get_testdata_file("JPGExtended.dcm")))[0]
    assert lossy.dtype == np.uint16 and lossy.max() > 200
    assert int(np.abs(lossy.astype(np.int32) - fixed.astype(np.int32)).max()) <= LOSSY_JPEG_TOL


def test_corrupt_jpeg2000_refused_with_each_decoders_reason(capsys):
    # pydicom's README: four bytes of the J2K stream replaced by a sequence delimiter, "not a valid JPEG anymore"
    _, error = _info(capsys, Path(get_testdata_file("JPEG2000-embedded-sequence-delimiter.dcm")))
    assert "cannot decode frame 0 (JPEG 2000 Image Compression)" in error and "pylibjpeg" in error


def test_deflated_multiframe_reads_like_the_original(tmp_path):
    from pydicom.uid import DeflatedExplicitVRLittleEndian

    ds = pydicom.dcmread(FIXTURE_DCM)
    ds.file_meta.TransferSyntaxUID = DeflatedExplicitVRLittleEndian
    out = tmp_path / "deflated.dcm"
    ds.save_as(out, enforce_file_format=True)
    assert out.stat().st_size < FIXTURE_DCM.stat().st_size
    orig, dfl = read_fluoro(FIXTURE_DCM), read_fluoro(out)
    assert dfl.transfer_syntax == "Deflated Explicit VR Little Endian" and dfl.n_frames == orig.n_frames > 1
    np.testing.assert_array_equal(dfl.frame_times_ns, orig.frame_times_ns)
    for i, (a, b) in enumerate(zip(orig.iter_frames(), dfl.iter_frames(), strict=True)):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(dfl.frame(i), a)
    bufs = [np.zeros((dfl.rows, dfl.columns), dfl.dtype) for _ in range(dfl.n_frames)]
    for i, got in enumerate(dfl.iter_frames(out=bufs.__getitem__)):
        assert got is bufs[i]
        np.testing.assert_array_equal(got, orig.frame(i))
