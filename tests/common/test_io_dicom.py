"""DICOM fluoroscopy reader: fixtures, the real JPEG XA cine and mammogram, broken files built from them."""

from __future__ import annotations

import datetime as dt
import shutil
from pathlib import Path

import numpy as np
import pydicom
import pytest
from conftest import REPO_ROOT, shared_file

from fluo_common.io.dicom import FluoroSeries, exposure_time_ms, read_fluoro

FIXTURES = REPO_ROOT / "bags" / "fixtures"
MULTI = FIXTURES / "tiny_fluoro.dcm"
FOLDER = FIXTURES / "tiny_fluoro_frames"
XA = "dicom/XA_multiframe_96f_jpeg_rubo_0002.dcm"
MG = "dicom/MG_geometry_tags_fodicom.dcm"

ACQ_START_NS = round((dt.datetime(2024, 5, 17, 10, 30, 0, 250000, tzinfo=dt.UTC).timestamp()) * 1e6) * 1000
FRAME_NS = 1e9 / 15.0


def _no_patient_data(series: FluoroSeries, *secrets: str) -> None:
    """Nothing reachable from the series is a dataset or holds a patient tag value."""
    seen = []

    def walk(obj, depth=0):
        if depth > 3:
            return
        assert not isinstance(obj, pydicom.Dataset), "a pydicom Dataset is kept"
        if isinstance(obj, str):
            seen.append(obj)
        elif isinstance(obj, (list, tuple)):
            for o in obj:
                walk(o, depth + 1)
        elif hasattr(obj, "__dict__") or hasattr(obj, "__dataclass_fields__"):
            for name in dir(obj):
                if name.startswith("__"):
                    continue
                assert not name.lower().lstrip("_").startswith(("patient", "birth")), name
                v = getattr(obj, name, None)
                if not callable(v):
                    walk(v, depth + 1)

    walk(series)
    for s in secrets:
        assert not any(s in x for x in seen), s


def _edit(src: Path, dst: Path, **changes) -> Path:
    ds = pydicom.dcmread(src)
    for k, v in changes.items():
        if v is None:
            if k in ds:
                delattr(ds, k)
        else:
            setattr(ds, k, v)
    ds.save_as(dst)
    return dst


# --- fixtures ----------------------------------------------------------------------------------------------


def test_multiframe_fixture():
    s = read_fluoro(MULTI)
    assert (s.n_frames, s.rows, s.columns) == (22, 40, 48)
    assert s.frame_time_ms == pytest.approx(66.6667)
    assert s.timing_source == "FrameTime"
    assert s.sid_mm == 1100.0
    assert s.pixel_spacing_mm == (0.5, 0.5)
    assert s.source_to_patient_mm == 900.0
    assert s.bits_stored == 12
    assert s.frame_times_ns.dtype == np.int64
    assert s.frame_times_ns[0] == ACQ_START_NS
    np.testing.assert_allclose(np.diff(s.frame_times_ns), FRAME_NS, atol=1e3)
    assert np.array_equal(s.acquisition_indices, np.arange(22))
    f = s.frame(3)
    assert f.shape == (40, 48) and f.dtype == np.uint16 and f.max() <= 4095
    frames = list(s.iter_frames())
    assert len(frames) == 22 and np.array_equal(frames[3], f)
    with pytest.raises(IndexError):
        s.frame(22)
    _no_patient_data(s, "PSEUDONYM", "19000101")


def test_frame_folder_fixture_ordered_by_instance_number_with_gap():
    s = read_fluoro(FOLDER)
    assert s.n_frames == 7 and (s.rows, s.columns) == (16, 20)
    assert s.acquisition_indices.tolist() == [0, 1, 2, 3, 5, 6, 7]
    assert s.missing_indices.tolist() == [4]
    numbers = [int(pydicom.dcmread(p, stop_before_pixels=True).InstanceNumber) for p in s.files]
    assert numbers == [1, 2, 3, 4, 6, 7, 8]
    assert [p.name for p in s.files] != sorted(p.name for p in s.files)  # not by file name
    assert s.timing_source == "AcquisitionDateTime"
    assert s.frame_times_ns[0] == ACQ_START_NS
    steps = np.diff(s.frame_times_ns) / np.diff(s.acquisition_indices)
    np.testing.assert_allclose(steps, FRAME_NS, atol=1e3)
    assert s.frame(4).shape == (16, 20)
    assert len(list(s.iter_frames())) == 7
    _no_patient_data(s, "PSEUDONYM")


def test_folder_without_times_uses_frame_time(tmp_path):
    for p in FOLDER.iterdir():
        _edit(p, tmp_path / p.name, AcquisitionDateTime=None)
    s = read_fluoro(tmp_path)
    assert s.timing_source == "FrameTime"
    assert s.frame_times_ns[0] == 0
    np.testing.assert_allclose(s.frame_times_ns, s.acquisition_indices * FRAME_NS, atol=1e3)


# --- real files --------------------------------------------------------------------------------------------


def test_real_xa_jpeg_baseline_multiframe(shared_data):
    s = read_fluoro(shared_file(shared_data, XA))
    assert (s.n_frames, s.rows, s.columns) == (96, 512, 512)
    assert s.frame_time_ms == 33.0
    assert s.sid_mm is None and s.pixel_spacing_mm is None and s.source_to_patient_mm is None
    assert "JPEG Baseline" in s.transfer_syntax
    np.testing.assert_array_equal(np.diff(s.frame_times_ns), 33_000_000)
    first, last = s.frame(0), s.frame(95)
    assert first.shape == (512, 512) and first.dtype == np.uint8 and first.std() > 1
    assert not np.array_equal(first, last)
    _no_patient_data(s, "Rubo", "556342B")


def test_real_xa_iter_frames_matches_frame(shared_data):
    s = read_fluoro(shared_file(shared_data, XA))
    for i, f in enumerate(s.iter_frames()):
        if i in (0, 50):
            assert np.array_equal(f, s.frame(i))
    assert i == 95


def test_real_mammogram_geometry_and_lossless_jpeg(shared_data):
    s = read_fluoro(shared_file(shared_data, MG))
    assert s.n_frames == 1 and (s.rows, s.columns) == (788, 1318)
    assert s.sid_mm == 650.0
    assert s.pixel_spacing_mm == (0.085, 0.085)
    assert s.source_to_patient_mm == 623.0
    assert s.frame_time_ms is None
    f = s.frame(0)
    assert f.dtype == np.uint16 and f.max() <= 4095 and f.std() > 1
    _no_patient_data(s, "AAAAAA", "202009101100")


# --- broken files ------------------------------------------------------------------------------------------


def test_missing_preamble_refused(tmp_path):
    bad = tmp_path / "nopreamble.dcm"
    bad.write_bytes(MULTI.read_bytes()[132:])
    with pytest.raises(ValueError, match=r"nopreamble\.dcm: not a DICOM file \(no 128-byte preamble"):
        read_fluoro(bad)


def test_random_bytes_refused(tmp_path):
    bad = tmp_path / "noise.dcm"
    bad.write_bytes(np.random.default_rng(0).bytes(3000))
    with pytest.raises(ValueError, match=r"noise\.dcm: not a DICOM file"):
        read_fluoro(bad)


def test_truncated_native_pixel_data_refused(tmp_path):
    bad = tmp_path / "cut.dcm"
    bad.write_bytes(MULTI.read_bytes()[:-1000])
    with pytest.raises(ValueError, match=r"cut\.dcm: truncated pixel data"):
        read_fluoro(bad)


def test_truncated_compressed_pixel_data_refused(tmp_path, shared_data):
    data = shared_file(shared_data, XA).read_bytes()
    bad = tmp_path / "xa_cut.dcm"
    bad.write_bytes(data[: len(data) * 2 // 3])
    with pytest.raises(ValueError, match=r"xa_cut\.dcm: truncated"):
        read_fluoro(bad)


@pytest.mark.parametrize("change", [{"Rows": 41}, {"NumberOfFrames": 23}, {"Columns": 40}])
def test_wrong_pixel_data_length_refused(tmp_path, change):
    bad = _edit(MULTI, tmp_path / "wrong.dcm", **change)
    with pytest.raises(ValueError, match=r"wrong\.dcm: (wrong pixel data length|truncated pixel data)"):
        read_fluoro(bad)


def test_wrong_frame_count_in_compressed_file_refused(tmp_path, shared_data):
    bad = _edit(shared_file(shared_data, XA), tmp_path / "xa_frames.dcm", NumberOfFrames=120)
    with pytest.raises(ValueError, match=r"xa_frames\.dcm: wrong pixel data length"):
        read_fluoro(bad)


def test_missing_geometry_tags_reported_as_none(tmp_path):
    bare = _edit(MULTI, tmp_path / "bare.dcm", DistanceSourceToDetector=None, ImagerPixelSpacing=None,
                 DistanceSourceToPatient=None)
    s = read_fluoro(bare)
    assert s.sid_mm is None and s.pixel_spacing_mm is None and s.source_to_patient_mm is None


def test_exposure_time_from_the_header(tmp_path):
    # ExposureTimeInuS wins over the whole-millisecond ExposureTime; none, or zero: None (never guessed)
    both = _edit(MULTI, tmp_path / "both.dcm", ExposureTime=6, ExposureTimeInuS=6400.0)
    ms = _edit(MULTI, tmp_path / "ms.dcm", ExposureTime=8)
    zero = _edit(MULTI, tmp_path / "zero.dcm", ExposureTime=0, ExposureTimeInuS=0.0)
    assert read_fluoro(both).exposure_ms == pytest.approx(6.4) and read_fluoro(ms).exposure_ms == 8.0
    assert read_fluoro(MULTI).exposure_ms is None and read_fluoro(zero).exposure_ms is None
    assert exposure_time_ms(both) == (pytest.approx(6.4), both)
    assert exposure_time_ms(FOLDER) == (None, sorted(FOLDER.iterdir())[0])
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="no DICOM files"):
        exposure_time_ms(tmp_path / "empty")
    (tmp_path / "junk.dcm").write_bytes(b"not dicom")
    with pytest.raises(ValueError, match=r"junk\.dcm: unreadable DICOM header"):
        exposure_time_ms(tmp_path / "junk.dcm")


def test_pixel_spacing_fallback(tmp_path):
    p = _edit(MULTI, tmp_path / "ps.dcm", ImagerPixelSpacing=None, PixelSpacing=["0.3", "0.4"])
    assert read_fluoro(p).pixel_spacing_mm == (0.3, 0.4)


def test_frame_time_vector_and_cine_rate(tmp_path):
    steps = ["0"] + ["66.6"] * 10 + ["70"] * 11
    p = _edit(MULTI, tmp_path / "ftv.dcm", FrameTime=None, FrameTimeVector=steps)
    s = read_fluoro(p)
    assert s.timing_source == "FrameTimeVector"
    np.testing.assert_allclose(np.diff(s.frame_times_ns) / 1e6, [float(x) for x in steps[1:]], atol=1e-6)
    p = _edit(MULTI, tmp_path / "cine.dcm", FrameTime=None, CineRate=15)
    s = read_fluoro(p)
    assert s.timing_source == "CineRate" and s.frame_time_ms == pytest.approx(1000 / 15)


def test_no_timing_and_caller_frame_time(tmp_path):
    p = _edit(MULTI, tmp_path / "notime.dcm", FrameTime=None, AcquisitionDateTime=None, FrameIncrementPointer=None)
    s = read_fluoro(p)
    assert s.timing_source is None and s.frame_time_ms is None
    assert (s.frame_times_ns == 0).all()
    s = read_fluoro(p, frame_time_ms=50.0)
    assert s.timing_source == "frame_time_ms argument"
    np.testing.assert_array_equal(np.diff(s.frame_times_ns), 50_000_000)


def _copy_folder(tmp_path: Path) -> Path:
    d = tmp_path / "frames"
    shutil.copytree(FOLDER, d)
    return d


def test_folder_mixed_sizes_refused(tmp_path):
    d = _copy_folder(tmp_path)
    victim = sorted(d.iterdir())[2]
    ds = pydicom.dcmread(victim)
    ds.Rows, ds.Columns = 8, 10
    ds.PixelData = np.zeros((8, 10), np.uint16).tobytes()
    ds.save_as(victim)
    with pytest.raises(ValueError, match=r"frames: mixed frame sizes: .* is 16x20, .* is 8x10"):
        read_fluoro(d)


def test_folder_duplicate_instance_number_refused(tmp_path):
    d = _copy_folder(tmp_path)
    files = sorted(d.iterdir())
    _edit(files[1], files[1], InstanceNumber=pydicom.dcmread(files[0]).InstanceNumber)
    with pytest.raises(ValueError, match="duplicate InstanceNumber"):
        read_fluoro(d)


def test_folder_numbers_contradicting_times_refused(tmp_path):
    d = _copy_folder(tmp_path)
    by_number = sorted(d.iterdir(), key=lambda p: int(pydicom.dcmread(p).InstanceNumber))
    a, b = by_number[1], by_number[2]
    ta, tb = pydicom.dcmread(a).AcquisitionDateTime, pydicom.dcmread(b).AcquisitionDateTime
    _edit(a, a, AcquisitionDateTime=tb)
    _edit(b, b, AcquisitionDateTime=ta)
    with pytest.raises(ValueError, match="InstanceNumber order and acquisition times disagree"):
        read_fluoro(d)


def test_folder_ordered_by_time_without_instance_numbers(tmp_path):
    d = _copy_folder(tmp_path)
    for p in d.iterdir():
        _edit(p, p, InstanceNumber=None)
    s = read_fluoro(d)
    # FrameTime known: the gap is still found from the times
    assert s.acquisition_indices.tolist() == [0, 1, 2, 3, 5, 6, 7]


def test_folder_that_cannot_be_ordered_refused(tmp_path):
    d = _copy_folder(tmp_path)
    for p in d.iterdir():
        _edit(p, p, InstanceNumber=None, AcquisitionDateTime=None)
    with pytest.raises(ValueError, match="cannot order the files"):
        read_fluoro(d)


def test_folder_with_a_corrupt_file_names_it(tmp_path):
    d = _copy_folder(tmp_path)
    victim = sorted(d.iterdir())[3]
    victim.write_bytes(victim.read_bytes()[:-200])
    with pytest.raises(ValueError, match=victim.name + ": truncated pixel data"):
        read_fluoro(d)


def test_empty_folder_and_missing_path(tmp_path):
    with pytest.raises(ValueError, match="no DICOM files"):
        read_fluoro(tmp_path)
    with pytest.raises(OSError, match="nothere"):
        read_fluoro(tmp_path / "nothere")


def test_iter_frames_into_given_arrays_masks_in_place():
    """``out=``: native frames are read straight into the caller's arrays (the replay's message
    buffers); the bits above BitsStored are cleared there too; a wrong shape is refused."""
    s = read_fluoro(MULTI)
    given = []

    def out(i):
        given.append(np.full((s.rows, s.columns), 0xFFFF, dtype=s.dtype))
        return given[-1]

    frames = list(s.iter_frames(out=out))
    assert len(frames) == s.n_frames == len(given)
    assert all(f is g for f, g in zip(frames, given, strict=True))
    assert all(np.array_equal(f, s.frame(i)) for i, f in enumerate(frames))
    assert max(int(f.max()) for f in frames) <= 4095
    with pytest.raises(ValueError, match="shape"):
        next(s.iter_frames(out=lambda i: np.zeros((s.rows, s.columns + 1), dtype=s.dtype)))


def test_real_xa_iter_frames_into_given_arrays(shared_data):
    """Compressed frames are decoded, then copied into the given array."""
    s = read_fluoro(shared_file(shared_data, XA))
    for i, f in enumerate(s.iter_frames(out=lambda i: np.empty((s.rows, s.columns), dtype=s.dtype))):
        if i in (0, 50):
            assert np.array_equal(f, s.frame(i))
        if i == 50:
            break
