"""The subject's segmented distal femur as a NIfTI volume (what an MRI segmentation hands over).

Volume: the femur primitives of :mod:`.anatomy` (outer bone surface only, no patella) from the
distal end up to ``distal_cut_mm`` above the knee centre, sampled on a RAS grid of ``voxel_mm``
(default 0.8 mm) with 2x2x2 sub-samples per voxel, so edge voxels carry the partial-volume fraction
(float32 in [0, 1]; 1 = bone). The affine is diagonal (RAS) with the scanner origin placed at the
knee region, as a real MRI would have it; the project's bone frame ignores that origin:

``bone`` frame = RAS axes with origin at the volume centre: voxel (i, j, k) is at
``((i - (I-1)/2) sx, (j - (J-1)/2) sy, (k - (K-1)/2) sz)`` mm. The femur segment frame of
:mod:`.anatomy` differs from it by a translation only: ``p_femur = p_bone + femur_from_bone_t_mm``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fluo_mocap_bringup.phantom.anatomy import LegAnatomy, inside

__all__ = ["BoneModel", "build_bone_model", "epicondyle_landmarks", "write_nifti"]


@dataclass(frozen=True)
class BoneModel:
    """The voxelised femur.

    Attributes
    ----------
    data : ndarray (I, J, K) float32
        Bone fraction per voxel, axes R, A, S.
    voxel_mm : float
    femur_from_bone_t_mm : ndarray (3,)
        ``p_femur = p_bone + t``: the bone frame's origin (volume centre) in the femur segment frame.
    """

    data: np.ndarray
    voxel_mm: float
    femur_from_bone_t_mm: np.ndarray

    @property
    def T_femur_from_bone(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, 3] = self.femur_from_bone_t_mm
        return T

    def voxel_to_bone(self, ijk: np.ndarray) -> np.ndarray:
        n = np.array(self.data.shape, float)
        return (np.asarray(ijk, float) - (n - 1) / 2) * self.voxel_mm


def build_bone_model(anatomy: LegAnatomy, *, voxel_mm: float = 0.8, margin_mm: float = 4.0,
                     subsamples: int = 2) -> BoneModel:
    """Sample the femur's outer surface on a RAS voxel grid with partial-volume edges."""
    if not 0.3 <= voxel_mm <= 2.0:
        raise ValueError(f"voxel_mm must be within 0.3-2.0 mm, got {voxel_mm}")
    prims = anatomy.femur_primitives(tissue="bone")
    cut = anatomy.distal_cut_mm
    # bounding box of the femur below the cut
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    for p in prims:
        ext = np.abs(p.R) @ p.semi_mm
        lo = np.minimum(lo, p.center_mm - ext)
        hi = np.maximum(hi, p.center_mm + ext)
    hi[2] = min(hi[2], cut)
    lo -= margin_mm
    hi[:2] += margin_mm
    n = np.ceil((hi - lo) / voxel_mm).astype(int) + 1
    centre = lo + (n - 1) * voxel_mm / 2  # femur-frame position of the volume centre
    offs = ((np.arange(subsamples) + 0.5) / subsamples - 0.5) * voxel_mm
    data = np.zeros(tuple(n), np.float32)
    ii, jj = np.meshgrid(np.arange(n[0]), np.arange(n[1]), indexing="ij")
    for k in range(n[2]):
        z0 = lo[2] + k * voxel_mm
        acc = np.zeros(ii.shape, np.float32)
        act = [p for p in prims if abs(z0 - p.center_mm[2]) <= (np.abs(p.R) @ p.semi_mm)[2] + voxel_mm]
        if not act or z0 - voxel_mm > cut:
            continue
        for dx in offs:
            for dy in offs:
                for dz in offs:
                    pts = np.stack([lo[0] + ii * voxel_mm + dx, lo[1] + jj * voxel_mm + dy,
                                    np.full(ii.shape, z0 + dz)], axis=-1).reshape(-1, 3)
                    hit = np.zeros(pts.shape[0], bool)
                    for p in act:
                        hit |= inside(p, pts)
                    hit &= pts[:, 2] <= cut
                    acc += hit.reshape(ii.shape)
        data[:, :, k] = acc / subsamples**3
    return BoneModel(data=data, voxel_mm=float(voxel_mm), femur_from_bone_t_mm=centre)


def epicondyle_landmarks(data: np.ndarray, voxel_mm: float, *, side: int, threshold: float = 0.5,
                         band_mm: float = 10.0, fraction: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """The thesis' bone-cube landmarks (2.2.4), computed exactly as the initializer will.

    Voxels with ``data >= threshold`` whose bone-frame ``|y| <= band_mm``; the mean of the
    ``fraction`` (1 %) with the smallest and with the largest x, by
    :func:`fluo_init.cubes.epicondyles_from_points`.

    Returns
    -------
    (p_medial, p_lateral) : bone-frame mm. For a left leg (``side = -1``) lateral is the smallest x.
    """
    # Delegate to the initializer's own rule (ties at the 1 % cut, band-edge tolerance), so ideal
    # markers sit exactly where the thesis method expects them.
    from fluo_init.cubes import epicondyles_from_points

    n = np.array(data.shape, float)
    ijk = np.argwhere(data >= threshold)
    pts = (ijk - (n - 1) / 2) * voxel_mm
    if np.count_nonzero(np.abs(pts[:, 1]) <= band_mm) < 200:
        raise ValueError("too few bone voxels in the +-10 mm band to find the epicondyles")
    return epicondyles_from_points(pts, leg="left" if side < 0 else "right", band_halfwidth_mm=band_mm,
                                   band_centre_y_mm=0.0, fraction=fraction)


def write_nifti(model: BoneModel, path: Path, *, scanner_origin_mm=(-40.0, 25.0, -60.0)) -> Path:
    """Write ``model`` as a RAS NIfTI (float32 partial-volume fractions, qform = sform)."""
    import nibabel as nib

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    aff = np.diag([model.voxel_mm] * 3 + [1.0])
    aff[:3, 3] = scanner_origin_mm
    img = nib.Nifti1Image(model.data.astype(np.float32), aff)
    img.header.set_xyzt_units("mm", "sec")
    img.set_qform(aff, code=1)
    img.set_sform(aff, code=1)
    img.header["descrip"] = b"fluo phantom distal femur segmentation (bone fraction)"
    nib.save(img, str(path))
    return path
