"""Bone volumes (CT/MRI or a segmentation of them): NIfTI (nibabel), a DICOM series (SimpleITK) or a
closed surface mesh (STL, PLY, OBJ; trimesh), voxelised into a partial-volume bone fraction.

The bone frame
--------------
The volume is resampled by axis permutation and flips only (no interpolation) so that its array axes
point to the patient's Right, Anterior and Superior (RAS+): ``data[i, j, k]`` with ``i`` growing towards
R, ``j`` towards A, ``k`` towards S. The bone frame ``bone`` has these axes and its origin at the centre
of the volume, as the thesis defines it (section 2.2.1, "Bone Coordinate System"; DiffDRR)::

    p_bone(i, j, k) = ((i - (I - 1) / 2) sx, (j - (J - 1) / 2) sy, (k - (K - 1) / 2) sz)   [mm]

:attr:`Volume.affine_ras` keeps the scanner position (voxel -> scanner RAS mm) for reference.

An oblique acquisition is brought to the closest RAS axes (nibabel ``as_closest_canonical``; for DICOM
SimpleITK ``DICOMOrient``); the small residual rotation is kept in ``affine_ras`` only.

Surface meshes
--------------
A mesh's vertex coordinates are read as mm in RAS axes (:mod:`fluo_common.io.mesh`). It is voxelised
(:func:`fluo_common.io.mesh.mesh_to_volume`: float32 bone fraction in [0, 1], 0.8 mm voxels, 2 mm margin)
on a grid with the mesh's own axes that is symmetric about the centre of the mesh's axis-aligned
bounding box, so for a mesh the bone frame is exactly::

    p_bone = p_mesh - (bounds_min + bounds_max) / 2          [mm]

independent of the voxel size; ``affine_ras`` maps voxel indices to mesh coordinates and
:attr:`Volume.mesh` keeps the surface itself.
"""

from __future__ import annotations

import locale
import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .mesh import SurfaceMesh

__all__ = ["Volume", "read_volume"]

_NIFTI_SUFFIXES = (".nii", ".nii.gz")
_MESH_SUFFIXES = (".stl", ".ply", ".obj")  # fluo_common.io.mesh.MESH_SUFFIXES


@dataclass(frozen=True, eq=False)
class Volume:
    """A volume in RAS voxel order.

    Attributes
    ----------
    path : Path
    data : ndarray, shape (I, J, K)
        Voxel values in their stored type (int16 HU, uint8 labels, float when the file scales values).
    spacing_mm : ndarray, shape (3,)
        Voxel size along i, j, k (mm).
    affine_ras : ndarray, shape (4, 4)
        Voxel index -> scanner RAS mm of the reoriented array (for a mesh: -> mesh coordinates, mm).
    mesh : SurfaceMesh or None
        The surface the volume was voxelised from (None for a NIfTI or DICOM volume).
    """

    path: Path
    data: np.ndarray
    spacing_mm: np.ndarray
    affine_ras: np.ndarray
    mesh: SurfaceMesh | None = None

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(int(n) for n in self.data.shape)  # type: ignore[return-value]

    @property
    def centre_ijk(self) -> np.ndarray:
        """The voxel coordinates of the bone-frame origin, ``(shape - 1) / 2``."""
        return (np.asarray(self.data.shape, dtype=np.float64) - 1.0) / 2.0

    @property
    def extent_mm(self) -> np.ndarray:
        """Size of the volume along R, A, S (mm), voxel centre to voxel centre."""
        return (np.asarray(self.data.shape, dtype=np.float64) - 1.0) * self.spacing_mm

    def voxel_to_bone(self, ijk: np.ndarray) -> np.ndarray:
        """Voxel coordinates -> bone-frame points.

        Parameters
        ----------
        ijk : ndarray, shape (N, 3) or (3,)
            Voxel indices (may be fractional).

        Returns
        -------
        ndarray, shape (N, 3)
            ``(ijk - centre_ijk) * spacing_mm`` in mm, frame ``bone``.
        """
        ijk = np.atleast_2d(np.asarray(ijk, dtype=np.float64))
        if ijk.shape[-1] != 3:
            raise ValueError(f"ijk must have shape (N, 3), got {ijk.shape}")
        return (ijk - self.centre_ijk) * self.spacing_mm

    def bone_to_voxel(self, points_mm: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`voxel_to_bone`: bone-frame points (N, 3) mm -> fractional voxel indices."""
        p = np.atleast_2d(np.asarray(points_mm, dtype=np.float64))
        if p.shape[-1] != 3:
            raise ValueError(f"points_mm must have shape (N, 3), got {p.shape}")
        return p / self.spacing_mm + self.centre_ijk

    def bone_points(self, mask: np.ndarray | None = None) -> np.ndarray:
        """Bone-frame positions (N, 3) mm of the voxels where ``mask`` is true (default: ``data > 0``)."""
        m = self.data > 0 if mask is None else np.asarray(mask, dtype=bool)
        if m.shape != self.data.shape:
            raise ValueError(f"mask has shape {m.shape}, the volume {self.data.shape}")
        return self.voxel_to_bone(np.argwhere(m))


def read_volume(path: str | os.PathLike) -> Volume:
    """Read a NIfTI file (``.nii``, ``.nii.gz``), a folder holding one DICOM series, or a closed surface
    mesh (``.stl``, ``.ply``, ``.obj``), voxelised with the defaults of
    :func:`fluo_common.io.mesh.mesh_to_volume` (see "Surface meshes" above).

    Raises
    ------
    ValueError
        Unreadable or not a 3-D volume, or a mesh that is not a closed, manifold, consistently wound
        surface; the message names the file.
    OSError
        The path does not exist.
    """
    path = Path(path)
    if path.is_dir():
        return _read_dicom_series(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such volume file or DICOM folder")
    if path.name.lower().endswith(_NIFTI_SUFFIXES):
        return _read_nifti(path)
    if path.name.lower().endswith(_MESH_SUFFIXES):
        from .mesh import mesh_to_volume, read_mesh

        return mesh_to_volume(read_mesh(path))
    raise ValueError(f"{path}: unknown volume format (expected a NIfTI file .nii/.nii.gz, a folder of DICOM "
                     f"files or an STL/PLY/OBJ mesh)")


def _read_nifti(path: Path) -> Volume:
    import nibabel as nib

    try:
        img = nib.load(str(path))
        img = nib.as_closest_canonical(img)
        data = np.asanyarray(img.dataobj)
    except Exception as exc:  # nibabel raises many types for corrupt files (gzip, ImageFileError, EOF)
        raise ValueError(f"{path}: unreadable NIfTI file ({exc.__class__.__name__}: {exc})") from None
    data = _as_3d(data, path)
    zooms = np.asarray(img.header.get_zooms()[:3], dtype=np.float64)
    _check_spacing(zooms, path)
    return Volume(path=path, data=np.ascontiguousarray(data), spacing_mm=zooms,
                  affine_ras=np.asarray(img.affine, dtype=np.float64))


def _read_dicom_series(folder: Path) -> Volume:
    # ITK's GDCM layer may switch the process locale to "C" (its DICOM writer does), which would turn
    # Python's default text encoding into ASCII for the rest of the process: keep the locale as it was.
    saved = locale.setlocale(locale.LC_ALL)
    try:
        return _read_dicom_series_sitk(folder)
    finally:
        locale.setlocale(locale.LC_ALL, saved)


def _read_dicom_series_sitk(folder: Path) -> Volume:
    import SimpleITK as sitk  # noqa: N813 (the name its documentation uses)

    reader = sitk.ImageSeriesReader()
    ids = reader.GetGDCMSeriesIDs(str(folder))
    if not ids:
        raise ValueError(f"{folder}: no DICOM series in this folder")
    if len(ids) > 1:
        raise ValueError(f"{folder}: {len(ids)} DICOM series in one folder; keep one series per folder")
    files = reader.GetGDCMSeriesFileNames(str(folder), ids[0])
    reader.SetFileNames(files)
    try:
        img = reader.Execute()
    except RuntimeError as exc:
        raise ValueError(f"{folder}: unreadable DICOM series ({str(exc).strip().splitlines()[-1]})") from None
    if img.GetDimension() != 3:
        raise ValueError(f"{folder}: a DICOM series of dimension {img.GetDimension()}, expected 3")
    # DICOMOrient names the directions the axes point to (DICOM convention): "RAS" = i->R, j->A, k->S.
    img = sitk.DICOMOrient(img, "RAS")
    data = sitk.GetArrayFromImage(img).transpose(2, 1, 0)  # sitk arrays are (k, j, i)
    spacing = np.asarray(img.GetSpacing(), dtype=np.float64)
    _check_spacing(spacing, folder)
    # SimpleITK geometry is LPS; the affine we keep is RAS (negate x and y).
    direction = np.asarray(img.GetDirection(), dtype=np.float64).reshape(3, 3)
    origin = np.asarray(img.GetOrigin(), dtype=np.float64)
    lps_to_ras = np.diag([-1.0, -1.0, 1.0])
    affine = np.eye(4)
    affine[:3, :3] = lps_to_ras @ direction @ np.diag(spacing)
    affine[:3, 3] = lps_to_ras @ origin
    return Volume(path=folder, data=np.ascontiguousarray(data), spacing_mm=spacing, affine_ras=affine)


def _as_3d(data: np.ndarray, path: Path) -> np.ndarray:
    while data.ndim > 3 and data.shape[-1] == 1:
        data = data[..., 0]
    if data.ndim != 3:
        raise ValueError(f"{path}: a volume of shape {data.shape}; expected 3-D")
    return data


def _check_spacing(spacing: np.ndarray, path: Path) -> None:
    if spacing.shape != (3,) or not np.all(np.isfinite(spacing)) or np.any(spacing <= 0):
        raise ValueError(f"{path}: invalid voxel spacing {spacing.tolist()} mm")
