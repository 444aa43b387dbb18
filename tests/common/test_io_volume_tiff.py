"""Multi-page TIFF stacks as bone volumes (fluo_common.io.volume, "TIFF stacks"): axis order, voxel size,
errors, and the real Autoscoper wrist CTs."""

from __future__ import annotations

import numpy as np
import pytest
import tifffile
from conftest import shared_file

from fluo_common.io.volume import read_volume

WRIST_VOXEL_MM = (0.39625, 0.39625, 0.625)  # Autoscoper's "Open Sample Wrist" configuration


def _stack(tmp_path, pages: np.ndarray, name: str = "stack.tif"):
    p = tmp_path / name
    tifffile.imwrite(p, pages, photometric="minisblack")  # (pages, rows, cols): one page per slice
    return p


def test_round_trip_keeps_every_voxel_in_column_row_page_order(tmp_path):
    rng = np.random.default_rng(7)
    pages = rng.integers(0, 4096, size=(5, 4, 6), dtype=np.uint16)  # 5 slices of 4 rows x 6 columns
    v = read_volume(_stack(tmp_path, pages), voxel_size_mm=(0.5, 0.6, 1.25))
    assert v.shape == (6, 4, 5)  # (columns, rows, pages)
    assert v.data.dtype == np.uint16
    for k in range(5):
        np.testing.assert_array_equal(v.data[:, :, k], pages[k].T)
    assert v.data[2, 1, 4] == pages[4, 1, 2]  # data[i, j, k] = page_k[row j, column i]
    np.testing.assert_array_equal(v.spacing_mm, [0.5, 0.6, 1.25])
    np.testing.assert_array_equal(v.affine_ras, np.diag([0.5, 0.6, 1.25, 1.0]))


def test_bone_frame_of_a_stack_is_centred_with_its_voxel_size(tmp_path):
    pages = np.zeros((9, 7, 5), np.uint8)
    pages[8, 0, 4] = 1  # last page, first row, last column
    v = read_volume(_stack(tmp_path, pages), voxel_size_mm=(0.5, 0.5, 2.0))
    (p,) = v.bone_points()
    # column 4 of 0..4, row 0 of 0..6, page 8 of 0..8, about the centre (2, 3, 4)
    np.testing.assert_allclose(p, [(4 - 2) * 0.5, (0 - 3) * 0.5, (8 - 4) * 2.0])
    np.testing.assert_allclose(v.extent_mm, [2.0, 3.0, 16.0])


def test_a_stack_needs_its_voxel_size(tmp_path):
    p = _stack(tmp_path, np.zeros((3, 4, 4), np.uint8))
    with pytest.raises(ValueError, match=r"stack\.tif.*voxel_size_mm=\(sx, sy, sz\)"):
        read_volume(p)
    for bad in ((0.5, 0.5), (0.5, 0.0, 1.0), (0.5, float("nan"), 1.0)):
        with pytest.raises(ValueError, match=r"stack\.tif"):
            read_volume(p, voxel_size_mm=bad)


def test_voxel_size_is_refused_for_formats_that_carry_their_own(tmp_path):
    nii = tmp_path / "v.nii.gz"
    nii.write_bytes(b"")
    with pytest.raises(ValueError, match=r"v\.nii\.gz: voxel_size_mm is only for TIFF stacks"):
        read_volume(nii, voxel_size_mm=(1.0, 1.0, 1.0))


def test_single_page_colour_and_ragged_tiffs_are_refused(tmp_path):
    one = _stack(tmp_path, np.zeros((4, 5), np.uint8), "one.tif")
    with pytest.raises(ValueError, match=r"one\.tif: a TIFF with 1 page"):
        read_volume(one, voxel_size_mm=(1, 1, 1))
    rgb = tmp_path / "rgb.tif"
    with tifffile.TiffWriter(rgb) as w:
        for _ in range(3):
            w.write(np.zeros((4, 4, 3), np.uint8), photometric="rgb")
    with pytest.raises(ValueError, match=r"rgb\.tif: pages of shape \(4, 4, 3\)"):
        read_volume(rgb, voxel_size_mm=(1, 1, 1))
    ragged = tmp_path / "ragged.tif"
    with tifffile.TiffWriter(ragged) as w:
        w.write(np.zeros((4, 4), np.uint8))
        w.write(np.zeros((5, 4), np.uint8))
    with pytest.raises(ValueError, match=r"ragged\.tif: pages of different sizes"):
        read_volume(ragged, voxel_size_mm=(1, 1, 1))
    broken = tmp_path / "broken.tif"
    broken.write_bytes(b"II*\x00garbage")
    with pytest.raises(ValueError, match=r"broken\.tif: unreadable TIFF"):
        read_volume(broken, voxel_size_mm=(1, 1, 1))


@pytest.mark.parametrize(("name", "shape"), [("rad_dcm_cropped.tif", (68, 86, 128)),
                                             ("uln_dcm_cropped.tif", (65, 45, 112))])
def test_real_wrist_ct_reads_as_documented(shared_data, name, shape):
    path = shared_file(shared_data, f"xray/wrist_volumes/{name}")
    v = read_volume(path, voxel_size_mm=WRIST_VOXEL_MM)
    assert v.shape == shape  # the README's "68x86x128": columns x rows x pages
    assert v.data.dtype == np.uint16
    with tifffile.TiffFile(path) as tif:
        assert len(tif.pages) == shape[2]
        page = tif.pages[shape[2] // 2].asarray()
    np.testing.assert_array_equal(v.data[:, :, shape[2] // 2], page.T)
    np.testing.assert_allclose(v.extent_mm, (np.array(shape) - 1) * WRIST_VOXEL_MM)


def test_real_radius_runs_distal_to_proximal_along_k(shared_data):
    """The bone frame's k axis points proximally for the sample radius (what the renderer's rotation
    centre and cut rule assume): the broad distal metaphysis sits at low pages, the narrow shaft at the
    last one, where the CT's field of view cut it."""
    v = read_volume(shared_file(shared_data, "xray/wrist_volumes/rad_dcm_cropped.tif"), voxel_size_mm=WRIST_VOXEL_MM)
    area = (v.data > 0).sum(axis=(0, 1))
    assert area[0] == 0 and area[-1] > 0  # nothing on the first page, bone on the last (cut)
    assert int(np.argmax(area)) < 40  # the widest slice is distal (page ~24)
    assert area[:40].max() > 4 * area[-1]
