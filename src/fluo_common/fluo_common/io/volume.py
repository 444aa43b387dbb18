"""Bone volumes (CT/MRI or a segmentation of them): NIfTI (nibabel), a DICOM series (SimpleITK), a
multi-page TIFF stack (tifffile, one page per slice, voxel size given by the caller) or a closed surface
mesh (STL, PLY, OBJ; trimesh), voxelised into a partial-volume bone fraction.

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

TIFF stacks
-----------
A multi-page TIFF (Autoscoper's and XMALab's volume format) stores one slice per page and nothing else:
no voxel size, no orientation. The caller gives the voxel size ``voxel_size_mm = (sx, sy, sz)``: along a
page's columns, along its rows, and between pages (slice spacing), in that order, as Autoscoper's
``VolumeFile`` scale and ITK's (x, y, z) name them. The axes are kept as stored, without flips::

    data[i, j, k] = page_k[row j, column i]          (i: column, j: row, k: page)

This is the order ITK, ImageJ and Autoscoper's voxel indexing read a stack in, so a voxel keeps its
indices across tools. Autoscoper's volume frame (below) differs from it by a proper rotation, so a stack
that Autoscoper shows unmirrored with "no flip" (the sample wrist CTs, ``../shared/data/README.md``) is
unmirrored here too. The anatomical directions of a stack are unknown to the file: the bone frame is
these voxel axes (origin at the volume centre as above), and a stack whose pages run distal -> proximal,
as the sample distal radius does, has ``k`` pointing proximally like the S axis of a RAS volume (the
renderer takes its rotation centre near the distal end and its cut at the proximal face on that axis).
Autoscoper's own volume frame is ``(x, y, z)_autoscoper = (i sx, -j sy, -k sz)`` plus an origin shift
(its ray caster samples the texture at ``(x, 1 - y, -z)``): a 180 deg turn about ``i``, so poses convert
by a fixed rigid transform.
:attr:`Volume.affine_ras` is ``diag(sx, sy, sz)`` (voxel index -> mm from the first voxel): a stack has
no scanner position.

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
_TIFF_SUFFIXES = (".tif", ".tiff")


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


def read_volume(path: str | os.PathLike, *, voxel_size_mm: tuple[float, float, float] | None = None) -> Volume:
    """Read a NIfTI file (``.nii``, ``.nii.gz``), a folder holding one DICOM series, a multi-page TIFF
    stack (``.tif``, ``.tiff``; see "TIFF stacks" above) or a closed surface mesh (``.stl``, ``.ply``,
    ``.obj``), voxelised with the defaults of :func:`fluo_common.io.mesh.mesh_to_volume` (see "Surface
    meshes" above).

    Parameters
    ----------
    path : str or PathLike
    voxel_size_mm : (float, float, float), optional
        For a TIFF stack only, and required there: ``(sx, sy, sz)`` mm along a page's columns, its rows
        and between pages (for the Autoscoper sample wrist CTs ``(0.39625, 0.39625, 0.625)``). The other
        formats carry their own voxel size; giving one for them is an error.

    Returns
    -------
    Volume

    Raises
    ------
    ValueError
        Unreadable or not a 3-D volume, or a mesh that is not a closed, manifold, consistently wound
        surface; a TIFF stack without ``voxel_size_mm`` (or another format with it); the message names
        the file.
    OSError
        The path does not exist.
    """
    path = Path(path)
    is_tiff = path.name.lower().endswith(_TIFF_SUFFIXES)
    if voxel_size_mm is not None and not is_tiff:
        raise ValueError(f"{path}: voxel_size_mm is only for TIFF stacks; this file carries its own voxel size")
    if path.is_dir():
        return _read_dicom_series(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such volume file or DICOM folder")
    if is_tiff:
        return _read_tiff_stack(path, voxel_size_mm)
    if path.name.lower().endswith(_NIFTI_SUFFIXES):
        return _read_nifti(path)
    if path.name.lower().endswith(_MESH_SUFFIXES):
        from .mesh import mesh_to_volume, read_mesh

        return mesh_to_volume(read_mesh(path))
    raise ValueError(f"{path}: unknown volume format (expected a NIfTI file .nii/.nii.gz, a folder of DICOM "
                     f"files, a multi-page TIFF stack .tif/.tiff or an STL/PLY/OBJ mesh)")


def _read_tiff_stack(path: Path, voxel_size_mm: tuple[float, float, float] | None) -> Volume:
    """One page per slice -> ``data[i, j, k] = page_k[j, i]`` (module notes, "TIFF stacks")."""
    if voxel_size_mm is None:
        raise ValueError(f"{path}: a TIFF stack carries no voxel size; give voxel_size_mm=(sx, sy, sz) in mm "
                         f"(columns, rows, slice spacing), e.g. --voxel-size-mm 0.39625 0.39625 0.625")
    try:
        spacing = np.asarray(voxel_size_mm, dtype=np.float64).reshape(3)
    except (TypeError, ValueError):
        raise ValueError(f"{path}: voxel_size_mm must be three numbers (sx, sy, sz) in mm, "
                         f"got {voxel_size_mm!r}") from None
    _check_spacing(spacing, path)
    import tifffile

    try:
        with tifffile.TiffFile(path) as tif:
            pages = [page.asarray() for page in tif.pages]
    except Exception as exc:  # tifffile raises TiffFileError, ValueError, struct errors on corrupt files
        raise ValueError(f"{path}: unreadable TIFF file ({exc.__class__.__name__}: {exc})") from None
    if not pages:
        raise ValueError(f"{path}: unreadable TIFF file (no page could be read)")
    if len(pages) < 2:
        raise ValueError(f"{path}: a TIFF with 1 page; a volume needs one page per slice")
    shapes = {p.shape for p in pages}
    if len(shapes) != 1:
        raise ValueError(f"{path}: pages of different sizes {sorted(shapes)}; a volume needs equal slices")
    shape = shapes.pop()
    if len(shape) != 2:
        raise ValueError(f"{path}: pages of shape {shape}; a volume needs single-channel (greyscale) slices")
    data = np.ascontiguousarray(np.stack(pages, axis=0).transpose(2, 1, 0))  # (page, row, col) -> (i, j, k)
    return Volume(path=path, data=data, spacing_mm=spacing, affine_ras=np.diag([*spacing, 1.0]))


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
