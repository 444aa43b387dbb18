"""Bone volumes: RAS reorientation, spacing, the centred bone frame; NIfTI and a DICOM series."""

from __future__ import annotations

import locale
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest
from conftest import REPO_ROOT, shared_file

from fluo_common.io.volume import read_volume

FIXTURE = REPO_ROOT / "bags" / "fixtures" / "tiny_femur.nii.gz"


def _marked_volume() -> np.ndarray:
    """(6, 7, 8) with distinct values at corners, so flips and permutations show."""
    d = np.zeros((6, 7, 8), np.int16)
    d[0, 0, 0], d[5, 0, 0], d[0, 6, 0], d[0, 0, 7] = 1, 2, 3, 4
    return d


def test_fixture_femur():
    v = read_volume(FIXTURE)
    assert v.shape == (20, 18, 40)
    np.testing.assert_allclose(v.spacing_mm, 1.5)
    assert v.data.dtype == np.uint8 and set(np.unique(v.data)) == {0, 1}
    pts = v.bone_points()
    assert pts.shape == (int(v.data.sum()), 3)
    # the shaft is centred on the volume axis; the condyles are inferior (negative S)
    assert abs(pts[:, 0].mean()) < 0.5 and abs(pts[:, 1].mean()) < 0.5
    assert pts[:, 2].min() < -20


def test_bone_frame_convention():
    v = read_volume(FIXTURE)
    ni, nj, nk = v.shape
    np.testing.assert_allclose(v.voxel_to_bone([(ni - 1) / 2, (nj - 1) / 2, (nk - 1) / 2]), [[0, 0, 0]])
    np.testing.assert_allclose(v.voxel_to_bone([0, 0, 0]), [-v.extent_mm / 2])
    np.testing.assert_allclose(v.voxel_to_bone([ni - 1, nj - 1, nk - 1]), [v.extent_mm / 2])
    ijk = np.random.default_rng(0).uniform(0, 10, (50, 3))
    np.testing.assert_allclose(v.bone_to_voxel(v.voxel_to_bone(ijk)), ijk, atol=1e-12)
    with pytest.raises(ValueError, match="shape"):
        v.voxel_to_bone(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="mask has shape"):
        v.bone_points(np.zeros((2, 2, 2), bool))


def test_nifti_reoriented_to_ras(tmp_path):
    aff = np.diag([-2.0, -3.0, 4.0, 1.0])  # LPS-like storage: i -> L, j -> P
    nib.save(nib.Nifti1Image(_marked_volume(), aff), str(tmp_path / "lps.nii.gz"))
    v = read_volume(tmp_path / "lps.nii.gz")
    assert v.shape == (6, 7, 8)
    np.testing.assert_allclose(v.spacing_mm, [2, 3, 4])
    # stored i = 5 is the most left voxel: in RAS order it is i = 0; j flips likewise
    assert np.argwhere(v.data == 2).tolist() == [[0, 6, 0]]
    assert np.argwhere(v.data == 1).tolist() == [[5, 6, 0]]
    assert np.argwhere(v.data == 3).tolist() == [[5, 0, 0]]
    assert np.argwhere(v.data == 4).tolist() == [[5, 6, 7]]
    assert nib.aff2axcodes(v.affine_ras) == ("R", "A", "S")


def test_nifti_permuted_axes(tmp_path):
    aff = np.array([[0, 0, 4.0, 0], [2.0, 0, 0, 0], [0, 3.0, 0, 0], [0, 0, 0, 1]])  # i->A, j->S, k->R
    nib.save(nib.Nifti1Image(_marked_volume(), aff), str(tmp_path / "perm.nii"))
    v = read_volume(tmp_path / "perm.nii")
    assert v.shape == (8, 6, 7)
    np.testing.assert_allclose(v.spacing_mm, [4, 2, 3])
    assert np.argwhere(v.data == 4).tolist() == [[7, 0, 0]]


def _write_dicom_series(folder: Path, data_ras: np.ndarray, spacing) -> None:
    """Write ``data_ras`` (RAS voxel order) as an axial DICOM series with SimpleITK (LPS geometry)."""
    import SimpleITK as sitk  # noqa: N813

    folder.mkdir()
    # LPS identity direction: index i grows towards L, j towards P; flip x and y so the anatomy is the same.
    lps = data_ras[::-1, ::-1, :]
    img = sitk.GetImageFromArray(np.ascontiguousarray(lps.transpose(2, 1, 0)))
    img.SetSpacing(tuple(float(s) for s in spacing))
    writer = sitk.ImageFileWriter()
    writer.KeepOriginalImageUIDOn()
    uid = "1.2.826.0.1.3680043.10.1234.9"
    saved = locale.setlocale(locale.LC_ALL)  # ITK's GDCM writer switches the process locale to "C"
    try:
        _write_slices(folder, img, writer, uid)
    finally:
        locale.setlocale(locale.LC_ALL, saved)


def _write_slices(folder: Path, img, writer, uid: str) -> None:
    for k in range(img.GetDepth()):
        sl = img[:, :, k]
        sl.SetMetaData("0020|000d", uid + ".1")
        sl.SetMetaData("0020|000e", uid + ".2")
        sl.SetMetaData("0008|0018", uid + f".3.{k + 1}")
        sl.SetMetaData("0020|0013", str(k + 1))
        sl.SetMetaData("0008|0060", "CT")
        sl.SetMetaData("0020|0032", "\\".join(str(x) for x in img.TransformIndexToPhysicalPoint((0, 0, k))))
        sl.SetMetaData("0020|0037", "1\\0\\0\\0\\1\\0")
        writer.SetFileName(str(folder / f"slice_{img.GetDepth() - k:03d}.dcm"))
        writer.Execute(sl)


def test_dicom_series_matches_nifti(tmp_path):
    data = _marked_volume()
    _write_dicom_series(tmp_path / "ct", data, (2.0, 3.0, 4.0))
    before = locale.setlocale(locale.LC_ALL)
    v = read_volume(tmp_path / "ct")
    assert locale.setlocale(locale.LC_ALL) == before  # the reader leaves the process locale alone
    assert v.shape == data.shape
    np.testing.assert_allclose(v.spacing_mm, [2, 3, 4])
    np.testing.assert_array_equal(v.data, data)
    assert nib.aff2axcodes(v.affine_ras) == ("R", "A", "S")


def test_real_ct_and_segmentation(shared_data):
    ct = read_volume(shared_file(shared_data, "volume/example_ct_sm.nii.gz"))
    seg = read_volume(shared_file(shared_data, "volume/example_seg.nii.gz"))
    assert ct.shape == (122, 101, 30) and seg.shape == ct.shape
    np.testing.assert_allclose(ct.spacing_mm, 3.0, atol=1e-4)
    np.testing.assert_allclose(seg.spacing_mm, ct.spacing_mm)
    assert ct.data.dtype == np.int16 and ct.data.min() <= -1000 and ct.data.max() > 1000
    assert seg.data.dtype == np.uint8 and len(np.unique(seg.data)) == 42  # background + 41 labels
    np.testing.assert_allclose(ct.affine_ras, seg.affine_ras)
    assert nib.aff2axcodes(ct.affine_ras) == ("R", "A", "S")
    # the bone frame of a label: inside the volume's half extent
    label = int(np.unique(seg.data)[1])
    pts = seg.bone_points(seg.data == label)
    assert pts.shape[0] == int((seg.data == label).sum()) > 0
    assert np.all(np.abs(pts) <= seg.extent_mm / 2 + 1e-9)


def test_bad_volumes(tmp_path):
    corrupt = tmp_path / "corrupt.nii.gz"
    corrupt.write_bytes(np.random.default_rng(0).bytes(2000))
    with pytest.raises(ValueError, match=r"corrupt\.nii\.gz: unreadable NIfTI"):
        read_volume(corrupt)
    cut = tmp_path / "cut.nii.gz"
    cut.write_bytes(FIXTURE.read_bytes()[:300])
    with pytest.raises(ValueError, match=r"cut\.nii\.gz: unreadable NIfTI"):
        read_volume(cut)
    other = tmp_path / "bone.vtk"
    other.write_text("solid")
    with pytest.raises(ValueError, match=r"bone\.vtk: unknown volume format .*STL/PLY/OBJ mesh"):
        read_volume(other)
    empty = tmp_path / "bone.stl"  # a mesh suffix goes to the mesh reader (tests/common/test_io_mesh.py)
    empty.write_text("solid")
    with pytest.raises(ValueError, match=r"bone\.stl: empty mesh"):
        read_volume(empty)
    four_d = tmp_path / "4d.nii"
    nib.save(nib.Nifti1Image(np.zeros((3, 3, 3, 2), np.uint8), np.eye(4)), str(four_d))
    with pytest.raises(ValueError, match=r"4d\.nii: a volume of shape \(3, 3, 3, 2\); expected 3-D"):
        read_volume(four_d)
    with pytest.raises(OSError, match=r"missing\.nii\.gz"):
        read_volume(tmp_path / "missing.nii.gz")
    with pytest.raises(ValueError, match="no DICOM series"):
        read_volume(tmp_path)
