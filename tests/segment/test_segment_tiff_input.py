"""``fluo segment predict`` on a TIFF: one real Autoscoper knee frame (1760x1760 uint8, LZW TIFF).

Reads ``../shared/data/xray/knee/L_Hop_Cam1_001_UND.0138.tif`` (skips when absent). The TIFF input path
(``read_image_file`` -> ``--rotate`` -> segmenter -> rotation undone -> mask, overlay and figure files) is
run by the CLI itself; the segmenter is the classical baseline standing in for the nnU-Net model (a tiny
model takes minutes to train and to predict on a 1760x1760 frame on CPU, and its masks mean nothing on a
real knee). The pixels are checked against Pillow's own reading of the TIFF.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import shared_file

from fluo_segment.baseline import classical_baseline_segment
from fluo_segment.cli import main, read_image_file
from fluo_segment.predict import to_display

KNEE = "xray/knee/L_Hop_Cam1_001_UND.0138.tif"
STEM = "L_Hop_Cam1_001_UND.0138"  # the frame number after the inner dot is kept
SIZE = 1760


@pytest.fixture(scope="module")
def knee(shared_data):
    from PIL import Image

    path = shared_file(shared_data, KNEE)
    with Image.open(path) as im:  # an independent TIFF reader (the CLI uses tifffile)
        pixels = np.asarray(im)
    return path, pixels


@pytest.fixture
def baseline_cli(monkeypatch):
    """``FemurSegmenter`` replaced by the classical baseline; returns the list of what it was given."""
    calls = []

    class BaselineSegmenter:
        def __init__(self, model_dir, config=None):
            self.last_ms = float("nan")

        def predict(self, image, *, spacing_mm=None):
            mask = classical_baseline_segment(image)
            calls.append((np.array(image), spacing_mm, mask))
            self.last_ms = 1.0
            return mask

    monkeypatch.setattr("fluo_segment.predict.FemurSegmenter", BaselineSegmenter)
    return calls


def test_read_image_file_takes_the_knee_tiff(knee):
    path, pixels = knee
    assert pixels.shape == (SIZE, SIZE) and pixels.dtype == np.uint8
    [(name, image, spacing)] = read_image_file(path)
    assert name == STEM
    assert spacing is None  # TIFF carries no pixel size for us: --spacing-mm or the model's
    assert image.shape == (SIZE, SIZE) and image.dtype == np.uint8
    np.testing.assert_array_equal(image, pixels)


def test_predict_cli_on_the_knee_tiff(knee, baseline_cli, tmp_path, capsys):
    import cv2

    path, pixels = knee
    out = tmp_path / "pred"
    fig = tmp_path / "fig.png"
    rc = main(["predict", str(tmp_path / "no_model"), str(path), "--out", str(out), "--spacing-mm", "0.2", "0.2",
               "--rotate", "3", "--figure", str(fig)])
    assert rc == 0
    [(seen, spacing, turned_mask)] = baseline_cli
    np.testing.assert_array_equal(seen, np.rot90(pixels, 3))  # the TIFF's pixels, turned as asked
    assert seen.dtype == np.uint8
    assert spacing == pytest.approx((0.2, 0.2))  # a quarter turn of square pixels: unchanged

    mask = cv2.imread(str(out / f"{STEM}_mask.png"), cv2.IMREAD_UNCHANGED)
    assert mask is not None and mask.shape == (SIZE, SIZE) and mask.dtype == np.uint8
    assert set(np.unique(mask).tolist()) == {0, 255}  # something found, written as 0/255
    np.testing.assert_array_equal(mask > 0, np.rot90(turned_mask, -3))  # the turn undone on the mask
    assert 0.001 < np.mean(mask > 0) < 0.5

    ov = cv2.imread(str(out / f"{STEM}_overlay.png"), cv2.IMREAD_COLOR)[..., ::-1]
    assert ov.shape == (SIZE, SIZE, 3)
    inside = mask > 0
    far = ~cv2.dilate(inside.astype(np.uint8), np.ones((15, 15), np.uint8)).astype(bool)  # off mask and outline
    grey = to_display(pixels)
    for ch in range(3):  # the unturned TIFF frame, grey, wherever there is no mask
        np.testing.assert_array_equal(ov[..., ch][far], grey[far])
    assert np.mean(ov[..., 1][inside].astype(int) - ov[..., 0][inside]) > 50  # green over the mask
    assert cv2.imread(str(fig)) is not None
    text = capsys.readouterr().out
    assert f"{STEM}: {int(inside.sum())} femur pixels" in text and "1 image(s)" in text


def test_predict_cli_tiff_without_spacing_passes_none(knee, baseline_cli, tmp_path):
    path, pixels = knee
    assert main(["predict", str(tmp_path / "no_model"), str(path), "--out", str(tmp_path / "o")]) == 0
    [(seen, spacing, _)] = baseline_cli
    assert spacing is None  # nnU-Net then assumes the model's pixel size
    np.testing.assert_array_equal(seen, pixels)
    assert (tmp_path / "o" / f"{STEM}_mask.png").is_file() and (tmp_path / "o" / f"{STEM}_overlay.png").is_file()
