"""Compressed DICOM without ../shared/data: the JPEG baseline and JPEG lossless (SV1) fixtures.

The fixtures are written by ``bags/fixtures/make_compressed_dicom.py`` from a deterministic pattern.
The project's reader (``read_fluoro``, which decodes through pydicom's plugins) is checked against the
original pattern and against decoders that do not go through pydicom: libjpeg-turbo and the SOF3 decoder
of imagecodecs, and Pillow, each fed the raw JPEG fragments of the file.
"""

from __future__ import annotations

import hashlib
import importlib.util
import io

import numpy as np
import pydicom
import pytest
from conftest import REPO_ROOT
from pydicom.encaps import generate_frames

from fluo_common.io.dicom import read_fluoro

FIXTURES = REPO_ROOT / "bags" / "fixtures"
BASELINE = FIXTURES / "tiny_fluoro_jpeg_baseline.dcm"
LOSSLESS = FIXTURES / "tiny_fluoro_jpeg_lossless.dcm"
N_FRAMES, ROWS, COLS = 3, 80, 96
# sha256 of the uncompressed frames (C order, native uint8 / uint16) the generator encodes: a change of
# the generator's pattern without regenerating the committed files fails here, not as a pixel mismatch
SHA256_8BIT = "3b0d96d903711fbf7e979fdf367971e514c61eebbe61968dee3898b45c0336ca"
SHA256_12BIT = "b88de727c002b52e1c466c199cc5dc47bd479bbb549f9befa93b4fda033906f3"


@pytest.fixture(scope="module")
def gen():
    spec = importlib.util.spec_from_file_location("make_compressed_dicom", FIXTURES / "make_compressed_dicom.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _fragments(path) -> list[bytes]:
    ds = pydicom.dcmread(path)
    return list(generate_frames(ds.PixelData, number_of_frames=int(ds.NumberOfFrames)))


def test_originals_are_the_committed_pattern(gen):
    o8, o12 = gen.originals(8), gen.originals(12)
    assert o8.shape == o12.shape == (N_FRAMES, ROWS, COLS)
    assert o8.dtype == np.uint8 and o12.dtype == np.uint16
    assert int(o12.max()) < 4096 and int(o12.max()) > 3000 and int(o12.min()) < 100  # uses the 12 bits
    assert hashlib.sha256(o8.tobytes()).hexdigest() == SHA256_8BIT
    assert hashlib.sha256(o12.astype("<u2").tobytes()).hexdigest() == SHA256_12BIT


@pytest.mark.parametrize(("path", "uid", "syntax", "bits", "dtype"), [
    (BASELINE, "1.2.840.10008.1.2.4.50", "JPEG Baseline", 8, np.uint8),
    (LOSSLESS, "1.2.840.10008.1.2.4.70", "Selection Value 1", 12, np.uint16),
])
def test_compressed_fixture_header(path, uid, syntax, bits, dtype):
    ds = pydicom.dcmread(path, stop_before_pixels=True)
    assert ds.file_meta.TransferSyntaxUID == uid
    assert ds.SOPClassUID == "1.2.840.10008.5.1.4.1.1.12.2"  # X-Ray Radiofluoroscopic, as the phantom
    assert ds.PhotometricInterpretation == "MONOCHROME2"
    s = read_fluoro(path)
    assert syntax in s.transfer_syntax
    assert (s.n_frames, s.rows, s.columns) == (N_FRAMES, ROWS, COLS)
    assert s.bits_stored == bits and s.dtype == dtype
    assert s.modality == "RF" and s.photometric_interpretation == "MONOCHROME2"
    assert s.sid_mm == pytest.approx(1100.0) and s.source_to_patient_mm == pytest.approx(900.0)
    assert s.pixel_spacing_mm == pytest.approx((0.5, 0.5))
    assert s.timing_source == "FrameTime" and s.frame_time_ms == pytest.approx(66.6667)
    assert np.diff(s.frame_times_ns).tolist() == [66_666_700] * (N_FRAMES - 1)


def test_bitstreams_are_the_declared_processes():
    for b in _fragments(BASELINE):
        assert b[:2] == b"\xff\xd8" and b"\xff\xc0" in b and b"\xff\xc3" not in b  # SOF0: baseline
        sof = b.index(b"\xff\xc0")
        assert b[sof + 4] == 8  # 8-bit samples
    for b in _fragments(LOSSLESS):
        assert b"\xff\xc3" in b and b"\xff\xc0" not in b  # SOF3: lossless
        sof = b.index(b"\xff\xc3")
        assert b[sof + 4] == 12  # 12-bit samples
        sos = b.index(b"\xff\xda")
        assert b[sos + 7] == 1  # Ss: predictor (selection value) 1
        assert b[sos + 9] & 0x0F == 0  # Al: no point transform


def test_lossless_fixture_decodes_exactly(gen):
    imagecodecs = pytest.importorskip("imagecodecs")
    s = read_fluoro(LOSSLESS)
    original = gen.originals(12)
    fragments = _fragments(LOSSLESS)
    for i in range(N_FRAMES):
        got = s.frame(i)
        assert got.dtype == np.uint16 and got.shape == (ROWS, COLS)
        np.testing.assert_array_equal(got, original[i])
        np.testing.assert_array_equal(imagecodecs.jpegsof3_decode(fragments[i]), original[i])
        np.testing.assert_array_equal(imagecodecs.jpeg8_decode(fragments[i]), original[i])
    for i, got in enumerate(s.iter_frames()):  # the one-pass decoder of multi-frame files
        np.testing.assert_array_equal(got, original[i])
    assert np.array_equal(s.frame(-1), original[-1])


def test_baseline_fixture_close_to_original_and_to_other_decoders(gen):
    imagecodecs = pytest.importorskip("imagecodecs")
    from PIL import Image

    s = read_fluoro(BASELINE)
    original = gen.originals(8).astype(np.int16)
    fragments = _fragments(BASELINE)
    frames = [s.frame(i) for i in range(N_FRAMES)]
    for i, got in enumerate(frames):
        assert got.dtype == np.uint8 and got.shape == (ROWS, COLS)
        err = np.abs(got.astype(np.int16) - original[i])
        assert err.max() <= 12 and err.mean() < 1.5, (i, err.max(), err.mean())  # quality 95: max 8, mean 0.8
        assert err.any()  # lossy indeed: the pixels are decoded, not read raw
        turbo = imagecodecs.jpeg8_decode(fragments[i]).astype(np.int16)
        pil = np.asarray(Image.open(io.BytesIO(fragments[i]))).astype(np.int16)
        assert np.abs(got - turbo).max() <= 2  # IDCT implementations may differ by a rounding step
        assert np.abs(got - pil).max() <= 2
    for i, got in enumerate(s.iter_frames()):
        np.testing.assert_array_equal(got, frames[i])
    # the moving bone shaft: darker than the soft tissue beside it, 2 px further right in each frame
    row = 20
    centres = [np.argmin(np.convolve(f[row].astype(float), np.ones(9) / 9, mode="same")[10:-10]) + 10
               for f in frames]
    assert np.diff(centres).tolist() == pytest.approx([2, 2], abs=1)


def test_generator_is_deterministic(gen, tmp_path):
    """Re-running the generator gives the committed bytes (the pinned imagecodecs / libjpeg-turbo)."""
    pytest.importorskip("imagecodecs")
    for p in gen.write(tmp_path):
        assert p.read_bytes() == (FIXTURES / p.name).read_bytes(), p.name
