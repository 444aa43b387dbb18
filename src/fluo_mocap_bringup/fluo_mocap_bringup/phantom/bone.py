"""The subject's segmented distal femur as a lab hands it over: a NIfTI segmentation, a CT-like volume
and a surface mesh of the same bone, in the same scanner coordinates.

The femur is either the procedural one of :mod:`.anatomy` (seven primitives) or a real mesh
(:mod:`.femur`); the bone model is made from it *with* a model error: the mesh surface is perturbed
(``model_error_mm`` RMS, :func:`.femur.model_error`) and the femur lies tilted in the scanner by a few
degrees (``tilt_deg``), so the shaft is not on a volume axis. The field of view is thesis-like: from
below the condyles up to ``distal_cut_mm`` (150 mm x subject size) above the knee centre, cut at a
scanner slice.

Volumes: RAS grid of ``voxel_mm`` (0.8 mm). ``data`` is the bone fraction (float32 in [0, 1],
partial-volume edges, exact along the slice axis: :func:`.meshray.voxelize`); ``ct`` is CT-like
(int16 HU: soft tissue 40, cancellous 250, cortical 1400, noise 12 HU SD). The mesh is the
marching-cubes surface of ``data`` at 0.5 (what a lab's segmentation tool exports).

``bone`` frame = RAS axes with origin at the volume centre, as the pipeline reads it: voxel (i, j, k)
is at ``((i - (I-1)/2) s, (j - (J-1)/2) s, (k - (K-1)/2) s)`` mm. ``T_femur_from_bone`` relates it to the
femur segment frame of :mod:`.anatomy` (a rotation when the femur is tilted in the scanner).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from fluo_mocap_bringup.phantom.anatomy import LegAnatomy, inside

__all__ = ["BoneModel", "build_bone_model", "epicondyle_landmarks", "write_bone_mesh", "write_nifti"]

#: CT numbers (HU) of the CT-like bone volume.
HU = {"soft": 40.0, "cancellous": 250.0, "cortical": 1400.0, "noise_sd": 12.0}
#: Where the scanner's coordinates put the femur frame's origin (mm): an arbitrary, realistic offset.
SCANNER_FROM_FEMUR_MM = np.array([-40.0, 25.0, -60.0])


@dataclass(frozen=True)
class BoneModel:
    """The voxelised femur, its CT-like twin and where both sit.

    Attributes
    ----------
    data : ndarray (I, J, K) float32
        Bone fraction per voxel, axes R, A, S.
    voxel_mm : float
    T_femur_from_bone : ndarray (4, 4)
        Bone frame (volume centre, RAS) -> femur segment frame.
    origin_mm : ndarray (3,)
        Scanner coordinates of voxel (0, 0, 0) (the NIfTI affine's translation).
    ct : ndarray (I, J, K) int16 or None
        CT-like HU volume (mesh femurs).
    source : str
        ``"mesh"`` or ``"procedural"``.
    model_error_rms_mm : float
        Measured RMS displacement of the bone model's surface from the rendered bone (mesh femurs).
    tilt_deg : float
        Angle between the femur's z axis and the volume's S axis.
    """

    data: np.ndarray
    voxel_mm: float
    T_femur_from_bone: np.ndarray
    origin_mm: np.ndarray
    ct: np.ndarray | None = None
    source: str = "procedural"
    model_error_rms_mm: float = 0.0
    tilt_deg: float = 0.0

    @property
    def femur_from_bone_t_mm(self) -> np.ndarray:
        return self.T_femur_from_bone[:3, 3]

    @property
    def T_scanner_from_bone(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, 3] = self.origin_mm + (np.array(self.data.shape, float) - 1) / 2 * self.voxel_mm
        return T

    def voxel_to_bone(self, ijk: np.ndarray) -> np.ndarray:
        n = np.array(self.data.shape, float)
        return (np.asarray(ijk, float) - (n - 1) / 2) * self.voxel_mm


def _scanner_pose(tilt_deg: float, rng: np.random.Generator | None) -> np.ndarray:
    """``T_scanner_from_femur``: the femur tilted about the scanner's R and A axes by N(0, tilt) each."""
    T = np.eye(4)
    if tilt_deg > 0 and rng is not None:
        T[:3, :3] = Rotation.from_euler("xy", rng.normal(0.0, tilt_deg, 2), degrees=True).as_matrix()
    T[:3, 3] = SCANNER_FROM_FEMUR_MM
    return T


def _grid(lo: np.ndarray, hi: np.ndarray, voxel_mm: float) -> tuple[np.ndarray, np.ndarray]:
    n = np.ceil((hi - lo) / voxel_mm).astype(int) + 1
    return lo, n


def build_bone_model(anatomy: LegAnatomy, *, voxel_mm: float = 0.8, margin_mm: float = 4.0,
                     subsamples: int = 2, model_error_mm: float = 0.0, tilt_deg: float = 0.0,
                     rng: np.random.Generator | None = None) -> BoneModel:
    """The bone model of ``anatomy``'s femur (mesh or primitives) with the requested model error."""
    if not 0.3 <= voxel_mm <= 2.0:
        raise ValueError(f"voxel_mm must be within 0.3-2.0 mm, got {voxel_mm}")
    T_sf = _scanner_pose(tilt_deg, rng)
    R, t = T_sf[:3, :3], T_sf[:3, 3]
    cut_z = (T_sf @ np.array([0.0, 0.0, anatomy.distal_cut_mm, 1.0]))[2]  # the last scanner slice
    tilt = float(np.degrees(np.arccos(np.clip(R[2, 2], -1, 1))))
    if anatomy.femur_mesh is not None:
        return _mesh_model(anatomy, T_sf, cut_z, voxel_mm, margin_mm, subsamples, model_error_mm, rng, tilt)
    prims = anatomy.femur_primitives(tissue="bone")
    corners = []
    for p in prims:
        ext = np.abs(p.R) @ p.semi_mm
        for sgn in np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)]):
            corners.append(R @ (p.center_mm + sgn * ext) + t)
    corners = np.asarray(corners)
    lo = corners.min(axis=0) - margin_mm
    hi = corners.max(axis=0)
    hi[:2] += margin_mm
    hi[2] = min(hi[2], cut_z)
    lo, n = _grid(lo, hi, voxel_mm)
    offs = ((np.arange(subsamples) + 0.5) / subsamples - 0.5) * voxel_mm
    data = np.zeros(tuple(n), np.float32)
    ii, jj = np.meshgrid(np.arange(n[0]), np.arange(n[1]), indexing="ij")
    for k in range(n[2]):
        z0 = lo[2] + k * voxel_mm
        if z0 - voxel_mm > cut_z:
            continue
        acc = np.zeros(ii.shape, np.float32)
        for dx in offs:
            for dy in offs:
                for dz in offs:
                    pts = np.stack([lo[0] + ii * voxel_mm + dx, lo[1] + jj * voxel_mm + dy,
                                    np.full(ii.shape, z0 + dz)], axis=-1).reshape(-1, 3)
                    fem = (pts - t) @ R  # scanner -> femur frame
                    hit = np.zeros(pts.shape[0], bool)
                    for p in prims:
                        hit |= inside(p, fem)
                    hit &= pts[:, 2] <= cut_z
                    acc += hit.reshape(ii.shape)
        data[:, :, k] = acc / subsamples**3
    T_sb = np.eye(4)
    T_sb[:3, 3] = lo + (n - 1) * voxel_mm / 2
    return BoneModel(data=data, voxel_mm=float(voxel_mm), T_femur_from_bone=np.linalg.inv(T_sf) @ T_sb,
                     origin_mm=lo, source="procedural", tilt_deg=tilt)


def _mesh_model(anatomy, T_sf, cut_z, voxel_mm, margin_mm, subsamples, model_error_mm, rng, tilt) -> BoneModel:
    from fluo_mocap_bringup.phantom.femur import model_error
    from fluo_mocap_bringup.phantom.meshray import voxelize

    m = anatomy.femur_mesh
    outer, rms = model_error(m.vertices_mm, m.faces, rms_mm=model_error_mm,
                             rng=rng if rng is not None else np.random.default_rng(0))
    inner = m.inner_vertices_mm + (outer - m.vertices_mm)
    R, t = T_sf[:3, :3], T_sf[:3, 3]
    vs = outer @ R.T + t
    vi = inner @ R.T + t
    below = vs[vs[:, 2] <= cut_z]
    lo = below.min(axis=0) - margin_mm
    hi = below.max(axis=0) + margin_mm
    hi[2] = cut_z
    lo, n = _grid(lo, hi, voxel_mm)
    shape = tuple(int(x) for x in n)
    data = voxelize(vs, m.faces, origin_mm=lo, voxel_mm=voxel_mm, shape=shape, subsamples=subsamples)
    core = voxelize(vi, m.faces, origin_mm=lo, voxel_mm=voxel_mm, shape=shape, subsamples=subsamples)
    core = np.minimum(core, data)
    noise_rng = rng if rng is not None else np.random.default_rng(0)
    ct = (HU["soft"] + (HU["cortical"] - HU["soft"]) * data + (HU["cancellous"] - HU["cortical"]) * core
          + noise_rng.normal(0.0, HU["noise_sd"], data.shape))
    T_sb = np.eye(4)
    T_sb[:3, 3] = lo + (n - 1) * voxel_mm / 2
    return BoneModel(data=data, voxel_mm=float(voxel_mm), T_femur_from_bone=np.linalg.inv(T_sf) @ T_sb,
                     origin_mm=lo, ct=np.rint(ct).astype(np.int16), source="mesh", model_error_rms_mm=rms,
                     tilt_deg=tilt)


def epicondyle_landmarks(data: np.ndarray, voxel_mm: float, *, side: int, threshold: float = 0.5,
                         band_mm: float = 10.0, fraction: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """The thesis' bone-cube landmarks (section 2.2.4), by the phantom's own code.

    Bone voxels (``data >= threshold``) in the band ``|y| <= band_mm`` of the bone frame (volume
    centre, RAS); each landmark is the mean of the voxels whose x is within the ``fraction`` (1 %)
    smallest, resp. largest, x values of the band, counting ``ceil(fraction * n)`` voxels from each
    end and keeping every voxel tied with the last one.

    Returns
    -------
    (p_medial, p_lateral) : bone-frame mm. For a left leg (``side = -1``) lateral is the smallest x.
    """
    n = np.array(data.shape, float)
    pts = (np.argwhere(data >= threshold) - (n - 1) / 2) * voxel_mm
    band = pts[np.abs(pts[:, 1]) <= band_mm + 1e-4]
    if band.shape[0] < 200:
        raise ValueError("too few bone voxels in the +-10 mm band to find the epicondyles")
    count = max(1, int(np.ceil(fraction * band.shape[0])))
    x = band[:, 0]
    x_low = np.partition(x, count - 1)[count - 1]
    x_high = -np.partition(-x, count - 1)[count - 1]
    smallest = band[x <= x_low].mean(axis=0)
    largest = band[x >= x_high].mean(axis=0)
    return (largest, smallest) if side < 0 else (smallest, largest)


def write_nifti(model: BoneModel, path: Path, *, ct: bool = False) -> Path:
    """Write ``model`` as a RAS NIfTI (qform = sform): the bone fraction (float32), or with ``ct`` the
    CT-like volume (int16 HU)."""
    import nibabel as nib

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    aff = np.diag([model.voxel_mm] * 3 + [1.0])
    aff[:3, 3] = model.origin_mm
    arr = model.ct if ct else model.data.astype(np.float32)
    img = nib.Nifti1Image(arr, aff)
    img.header.set_xyzt_units("mm", "sec")
    img.set_qform(aff, code=1)
    img.set_sform(aff, code=1)
    img.header["descrip"] = (b"fluo phantom distal femur CT (HU)" if ct
                             else b"fluo phantom distal femur segmentation (bone fraction)")
    nib.save(img, str(path))
    return path


def write_bone_mesh(model: BoneModel, path: Path) -> tuple[Path, np.ndarray]:
    """Marching-cubes surface of the segmentation at 0.5, in scanner coordinates (binary STL).

    Returns
    -------
    path, centre_mm : the file and the mesh's bounding-box centre in the bone frame (mm): where the
        mesh's own bone frame (origin at its bounding-box centre) sits in the volume's.
    """
    import trimesh
    from skimage.measure import marching_cubes

    padded = np.pad(model.data, 1)
    verts, faces, _, _ = marching_cubes(padded, level=0.5, spacing=(model.voxel_mm,) * 3, allow_degenerate=False)
    verts = verts - model.voxel_mm + model.origin_mm
    mesh = trimesh.Trimesh(verts, faces, process=True)
    if mesh.volume < 0:
        mesh.invert()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    mesh.export(str(path))
    centre_scanner = mesh.bounds.mean(axis=0)
    return path, centre_scanner - model.T_scanner_from_bone[:3, 3]
