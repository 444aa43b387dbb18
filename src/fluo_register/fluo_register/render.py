"""Fast CPU rendering of a bone model: path-length (DRR-like) image, soft silhouette (thesis 2.2.5).

The thesis rendered its DRRs with DiffDRR (Siddon ray casting through the CT). A search of a few hundred
poses per frame cannot afford that on two CPU cores (2.9 s per 256x256 DRR of the phantom femur, see
ENVIRONMENT.md), so we *splat* instead: every bone voxel is projected through the pinhole camera and its
line-integral contribution is spread over the nearby pixels (the box-tent kernel below), in one compiled
loop (numba): the 467k voxels of a phantom femur in about 17 ms on the 2-core development machine (12 ms
with the bilinear weights it used first), where that bilinear splat in vectorised numpy (``np.bincount``)
took 164 ms.
``tests/register/test_render_diffdrr.py`` holds it to DiffDRR 0.6.1's Siddon render of the same volume,
detector and pose (NCC >= 0.99, silhouette centroid within 0.5 px).

Image formation
---------------
For a voxel of value ``f`` (bone fraction in [0, 1] or attenuation relative to water) and volume ``V``
(mm^3) at camera-frame position ``p = (x, y, z)`` (thesis frame: x in-plane horizontal, y along the
beam, z up; :mod:`fluo_common.camera`), the ray through its projection crosses it over a length
``V / A`` where ``A`` is the cross-section of one pixel's ray cone at that distance. For a pinhole with
focal lengths ``fx, fy`` (px) a pixel subtends the solid angle ``cos^3(theta) / (fx fy)``, so at range
``r = y / cos(theta)``::

    A = r^2 cos^3(theta) / (fx fy) = y^2 cos(theta) / (fx fy)
    path(u, v) = sum_i f_i V_i fx fy / (y_i^2 cos(theta_i)) * w_i(u, v)          [mm]

with ``w_i`` the splat weights around the voxel's projection ``u = fx x / y + cx``, ``v = -fy z / y + cy``.
For a bone fraction volume ``path`` is the bone path length in mm (what the phantom's X-ray integrates);
for a CT it is the attenuation line integral in mm of water-equivalent bone.

Splat kernel
------------
``w_i(u, v) = k(u - u_i; d_u) k(v - v_i; d_v)`` with ``k(s; d) = (box_d * tent)(s)``: the voxel's
shadow, a box as wide as the voxel projects (``d`` px), convolved with the unit tent
``max(1 - |s|, 0)``; ``d_u = sqrt(sum_a (e_a R[0, a])^2) fx / y`` with ``e`` the cell's edges along the
bone axes and ``R`` the rotation of ``T_cam_from_bone`` (``R[2]`` and ``fy`` for ``d_v``), i.e.
``e fx / y`` for a cube of edge ``e`` at any rotation. Sampled at the pixel centres (integers) it keeps

* the mass, ``sum_j k(j - u; d) = 1`` for every ``u`` (the tent's integer translates sum to 1);
* the centroid, ``sum_j j k(j - u; d) = u``: one voxel renders exactly where
  :func:`fluo_common.camera.project_points` puts it (the tent's transform sinc^2 has double zeros at
  the integers);
* a flat interior: a lattice of voxels of pitch ``d`` sums to a constant (the box's sinc vanishes at
  the lattice's harmonics ``m / d``), so the path through a solid box is its depth (to 1e-6).

The bilinear splat (the tent alone) keeps the first two, not the third: the voxel lattice, which
projects to a pitch of ~0.8 px here and lines up with the pixel rows in a lateral view, aliased into
ripples of up to +26 % of the path through a solid box, and far worse at the pooled levels (cells of
1.6-6.4 mm splatted as points at the cell centres: NCC 0.84 against DiffDRR at level 3, 0.997 now). For
``d <= 1`` px (the usual case) a voxel touches 3x3 pixels, written out branch-free; the kernel costs about
a third more time than the bilinear one.

Speed
-----
Only the bounding box of the model's projection is allocated and rendered. Models keep a pyramid of
voxel grids pooled 2x2x2 (sum of ``f V``, placed at the centroid of the cell's bone), so a render at 1/4
scale uses ~1/8 of the voxels. Cells that would project to more than ``max_px_per_voxel`` pixels are
split into 2x2x2 sub-cells (the box kernel does not alias without it; the split keeps the shadow of a
large, rotated cell closer to its shape).

The soft silhouette is ``1 - exp(-path / silhouette_mm)``: ~1 inside the bone, differentiable across its
outline, so line searches do not stall on a binary mask's plateaus.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numba
import numpy as np

from fluo_common.camera import Intrinsics
from fluo_common.io.mesh import SurfaceMesh, mesh_to_volume
from fluo_common.io.volume import Volume
from fluo_common.transforms import RigidTransform

__all__ = [
    "ModelLevel",
    "RenderModel",
    "Rendering",
    "explainable_mask",
    "project_bounds",
    "render",
]

#: Path length (mm) at which the soft silhouette reaches 1 - 1/e. The bilinear splat spreads the outline
#: over ~1 pixel, so a low level draws the silhouette ~0.5 px wide of the true outline, which single-plane
#: SM then reads as depth (a 1 px wider femur = ~25 mm closer to the source). Measured on realistic
#: phantom frames (324 x 332, 1.28 mm pixels) with exact masks, the SM minimum along the viewing ray
#: sat at +12.5..+15 mm for 2 mm, at 0, 0, 0, -2.5 mm for 4 mm and at -17.5..-20 mm for 8 mm.
#: (Measured with the bilinear splat. The box-tent kernel that replaced it widens a pooled level's outline
#: less: the soft silhouette's area at levels 0/1/2 exceeds that of DiffDRR's render by +0.8/+1.0/+1.8 %
#: at 4 mm on a phantom frame, against +0.6/+1.8/+4.3 % with the bilinear splat.)
SILHOUETTE_MM = 4.0


@dataclass(frozen=True)
class ModelLevel:
    """One pyramid level of a :class:`RenderModel`.

    Attributes
    ----------
    points_mm : ndarray, shape (N, 3), float64
        Cell positions in the bone frame (mm): the ``f``-weighted centroid of the cell's voxels.
    weights_mm3 : ndarray, shape (N,), float64
        ``sum(f V)`` of the cell (mm^3 of bone, or of water-equivalent attenuation).
    cell_mm : float
        Edge length of the cell (mm), the largest voxel spacing times the pooling factor.
    factor : int
        Pooling factor relative to the model's voxels (1, 2, 4, ...).
    spacing_mm : ndarray, shape (3,), optional
        Edge lengths of the cell along the bone axes (voxel spacing times the factor); default
        ``cell_mm`` along each axis.
    """

    points_mm: np.ndarray
    weights_mm3: np.ndarray
    cell_mm: float
    factor: int
    spacing_mm: np.ndarray | None = None

    @property
    def edges_mm(self) -> np.ndarray:
        """Edge lengths of a cell along the bone axes (mm), shape (3,)."""
        if self.spacing_mm is None:
            return np.full(3, float(self.cell_mm))
        return np.asarray(self.spacing_mm, dtype=np.float64)


@dataclass(frozen=True, eq=False)
class RenderModel:
    """A bone model ready to render: voxel pyramid, bounding box, rotation centre, cut plane.

    Attributes
    ----------
    levels : tuple of ModelLevel
        ``levels[0]`` is the full-resolution model; each next level pools 2x2x2.
    corners_mm : ndarray, shape (8, 3)
        Corners of the bone's bounding box in the bone frame (mm), for projected bounding boxes.
    centre_mm : ndarray, shape (3,)
        Rotation centre of local searches in the bone frame (mm): the centroid of the distal 40 mm
        of bone (near the knee), not the volume centre (which is arbitrary for a real CT).
    cut_point_mm, cut_normal : ndarray, shape (3,) or None
        Where the model was cut short (a bone that reaches the volume's proximal face): a point on the
        cut and the unit normal pointing *away* from the bone. None for a whole bone.
    source : str
        Where the model came from (file and kind), for reports.
    """

    levels: tuple[ModelLevel, ...]
    corners_mm: np.ndarray
    centre_mm: np.ndarray
    cut_point_mm: np.ndarray | None = None
    cut_normal: np.ndarray | None = None
    source: str = ""
    shape: tuple[int, int, int] = field(default=(0, 0, 0))

    @classmethod
    def from_volume(cls, volume: Volume, *, kind: str = "fraction", threshold: float | None = None,
                    n_levels: int = 4, centre_mm: np.ndarray | None = None,
                    superior_axis: int = 2) -> RenderModel:
        """Build from a bone volume in the bone frame (:mod:`fluo_common.io.volume`).

        Parameters
        ----------
        volume : Volume
            A partial-volume bone fraction / label mask (``kind="fraction"``) or a CT in HU
            (``kind="ct"``).
        kind : {"fraction", "ct"}
            ``fraction``: ``f = clip(data, 0, 1)`` where ``data >= threshold`` (default 0, i.e. every
            voxel with bone). ``ct``: ``f = max(HU - threshold, 0) / 1000`` (default threshold 150 HU,
            soft tissue left out), attenuation relative to water above the threshold.
        threshold : float, optional
        n_levels : int
            Pyramid depth (level k pools 2^k voxels per axis).
        centre_mm : ndarray, shape (3,), optional
            Rotation centre; default the centroid of the distal 40 mm of bone along ``superior_axis``.
        superior_axis : int
            Bone-frame axis pointing proximally (RAS: 2 = superior).

        Raises
        ------
        ValueError
            Unknown kind, or no bone voxel (message names the volume's file).
        """
        data = np.asarray(volume.data, dtype=np.float64)
        if kind == "fraction":
            thr = 0.0 if threshold is None else float(threshold)
            f = np.where(data > thr, np.clip(data, 0.0, 1.0), 0.0) if thr > 0 else np.clip(data, 0.0, 1.0)
        elif kind == "ct":
            thr = 150.0 if threshold is None else float(threshold)
            f = np.maximum(data - thr, 0.0) / 1000.0
        else:
            raise ValueError(f"RenderModel kind must be 'fraction' or 'ct', got {kind!r}")
        if not np.any(f > 0):
            raise ValueError(f"{volume.path}: no bone voxel in the volume (kind {kind}, threshold {thr})")
        spacing = np.asarray(volume.spacing_mm, dtype=np.float64)
        bone = f > 0
        ijk = np.argwhere(bone)
        levels = tuple(_level(ijk, f[bone], volume, 2**k, spacing) for k in range(n_levels))
        lo, hi = ijk.min(0) - 0.5, ijk.max(0) + 0.5
        corners_ijk = np.array([[a, b, c] for a in (lo[0], hi[0]) for b in (lo[1], hi[1]) for c in (lo[2], hi[2])])
        corners = volume.voxel_to_bone(corners_ijk)
        pts0, w0 = levels[0].points_mm, levels[0].weights_mm3
        if centre_mm is None:
            s = pts0[:, superior_axis]
            distal = s <= s.min() + 40.0
            centre_mm = (pts0[distal] * w0[distal, None]).sum(0) / w0[distal].sum()
        cut_point = cut_normal = None
        # a bone that touches the proximal face of the volume was cut there (a CT field of view or a
        # segmentation that stops above the knee); that face is no edge of the real bone
        sl = [slice(None)] * 3
        sl[superior_axis] = -1
        if np.any(bone[tuple(sl)]):
            top = ijk[ijk[:, superior_axis] == ijk[:, superior_axis].max()]
            cut_point = volume.voxel_to_bone(top.mean(0))[0]
            cut_normal = np.zeros(3)
            cut_normal[superior_axis] = 1.0
        kind_txt = f"{kind} volume" if volume.mesh is None else "mesh (voxelised)"
        return cls(levels, corners, np.asarray(centre_mm, float), cut_point, cut_normal,
                   f"{volume.path} ({kind_txt})", tuple(int(n) for n in f.shape))

    @classmethod
    def from_mesh(cls, mesh: SurfaceMesh, *, voxel_mm: float = 0.8, **kwargs) -> RenderModel:
        """Voxelise a closed surface (:func:`fluo_common.io.mesh.mesh_to_volume`) and build from it."""
        return cls.from_volume(mesh_to_volume(mesh, voxel_mm=voxel_mm), kind="fraction", **kwargs)

    @property
    def n_voxels(self) -> int:
        return int(self.levels[0].points_mm.shape[0])

    def scaled(self, factor: float) -> RenderModel:
        """The same bone ``factor`` times as large about its rotation centre (a sensitivity study of the
        depth to a segmentation's scale error, ``fluo eval register --model-scale``; docs/registration.md,
        "The bone model's scale is the depth").

        Every cell moves to ``c + factor (p - c)`` and its edges and the bounding box scale with it, the
        bone's volume (``weights_mm3``) by ``factor**3``; the centre ``c`` and the cut's normal stay. In a
        pinhole camera the scaled bone at the rotation centre's depth times ``factor`` (along its viewing
        ray) casts the same image, every path ``factor`` times as long (thesis section 2.2.5: one view
        fixes depth only up to the model's scale; a test checks the identity).

        Parameters
        ----------
        factor : float
            Linear scale, > 0 (1.005: half a percent larger).

        Returns
        -------
        RenderModel
        """
        s = float(factor)
        if not (math.isfinite(s) and s > 0):
            raise ValueError(f"model scale must be a positive number, got {factor!r}")
        c = np.asarray(self.centre_mm, dtype=np.float64)
        levels = tuple(ModelLevel(points_mm=c + s * (lev.points_mm - c), weights_mm3=lev.weights_mm3 * s**3,
                                  cell_mm=lev.cell_mm * s, factor=lev.factor,
                                  spacing_mm=None if lev.spacing_mm is None else np.asarray(lev.spacing_mm) * s)
                       for lev in self.levels)
        cut = None if self.cut_point_mm is None else c + s * (np.asarray(self.cut_point_mm) - c)
        source = self.source if s == 1.0 else f"{self.source} scaled x{s:g}"
        return RenderModel(levels=levels, corners_mm=c + s * (np.asarray(self.corners_mm) - c), centre_mm=c.copy(),
                           cut_point_mm=cut, cut_normal=self.cut_normal, source=source, shape=self.shape)

    def level_for_scale(self, scale: float, *, pixel_mm_at_bone: float, max_cell_px: float = 0.75) -> int:
        """The coarsest level whose cells are at most ``max_cell_px`` rendered pixels wide at the bone.

        Parameters
        ----------
        scale : float
            Image scale of the render (1 = full detector).
        pixel_mm_at_bone : float
            Full-resolution pixel size at the bone (mm), ``depth / f``.
        max_cell_px : float
            0.75 (default) keeps renders within ~0.6 % of level 0; the registration's searches use
            coarser cells (:class:`fluo_register.optimise.RegisterConfig`).
        """
        px = pixel_mm_at_bone / scale
        best = 0
        for k, lev in enumerate(self.levels):
            if lev.cell_mm <= max_cell_px * px:
                best = k
        return best


def _level(ijk: np.ndarray, f: np.ndarray, volume: Volume, factor: int, spacing: np.ndarray) -> ModelLevel:
    """One pyramid level: the bone voxels ``ijk`` (N, 3) with values ``f`` (N,) pooled into cells of
    ``factor``^3 voxels. A cell weighs ``sum(f) V`` and sits at the centroid of its bone (the f-weighted
    mean voxel position), not at the cell centre: its first moment, hence the image centroid of the
    bone and its outline, is then the same at every level, and the cell lies inside the bone's
    bounding box (which :func:`project_bounds` projects)."""
    if factor == 1:
        centroid_ijk, m = ijk.astype(np.float64), f
    else:
        cells = ijk // factor
        _, inverse = np.unique(np.ravel_multi_index(cells.T, cells.max(0) + 1), return_inverse=True)
        m = np.bincount(inverse, weights=f)
        centroid_ijk = np.stack([np.bincount(inverse, weights=f * ijk[:, a]) for a in range(3)], axis=1) / m[:, None]
    pts = volume.voxel_to_bone(centroid_ijk)
    w = m * float(np.prod(spacing))
    return ModelLevel(np.ascontiguousarray(pts), w.astype(np.float64), float(spacing.max() * factor), factor,
                      spacing * factor)


@dataclass(frozen=True)
class Rendering:
    """A render restricted to the projected bounding box of the model.

    Attributes
    ----------
    path_mm : ndarray, shape (h, w), float64
        Path length (mm) inside the box.
    row0, col0 : int
        Position of the box's first pixel in the full image.
    shape : (int, int)
        Full image shape ``(H, W)`` of the intrinsics used.
    depth_mm : float
        Depth (camera y) of the rotation centre, mm.
    """

    path_mm: np.ndarray
    row0: int
    col0: int
    shape: tuple[int, int]
    depth_mm: float

    @property
    def box(self) -> tuple[slice, slice]:
        """Slices of the box in the full image."""
        h, w = self.path_mm.shape
        return slice(self.row0, self.row0 + h), slice(self.col0, self.col0 + w)

    def silhouette(self, silhouette_mm: float = SILHOUETTE_MM) -> np.ndarray:
        """Soft silhouette ``1 - exp(-path / silhouette_mm)`` in the box, shape (h, w)."""
        return -np.expm1(-self.path_mm / silhouette_mm)

    def full(self, values: np.ndarray | None = None, fill: float = 0.0) -> np.ndarray:
        """``values`` (default ``path_mm``) pasted into a full image, shape (H, W)."""
        v = self.path_mm if values is None else values
        out = np.full(self.shape, fill, dtype=np.float64)
        out[self.box] = v
        return out


def _camera_points(points_mm: np.ndarray, T_cam_from_bone: RigidTransform) -> np.ndarray:
    if (T_cam_from_bone.to_frame, T_cam_from_bone.from_frame) != ("cam", "bone"):
        raise ValueError(f"render needs T_cam_from_bone, got {T_cam_from_bone.name}")
    return points_mm @ T_cam_from_bone.R.T + T_cam_from_bone.t_mm


def project_bounds(model: RenderModel, T_cam_from_bone: RigidTransform, intrinsics: Intrinsics,
                   *, margin_px: int = 2) -> tuple[int, int, int, int] | None:
    """Pixel box ``(row0, row1, col0, col1)`` (half-open, clipped to the image) that holds the model's
    projection, from its bounding-box corners; None when the model is behind the source or outside."""
    p = _camera_points(model.corners_mm, T_cam_from_bone)
    if np.any(p[:, 1] <= 1.0):
        return None
    u = intrinsics.fx_px * p[:, 0] / p[:, 1] + intrinsics.cx_px
    v = -intrinsics.fy_px * p[:, 2] / p[:, 1] + intrinsics.cy_px
    r0 = max(int(np.floor(v.min())) - margin_px, 0)
    r1 = min(int(np.ceil(v.max())) + margin_px + 1, intrinsics.height_px)
    c0 = max(int(np.floor(u.min())) - margin_px, 0)
    c1 = min(int(np.ceil(u.max())) + margin_px + 1, intrinsics.width_px)
    if r1 <= r0 or c1 <= c0:
        return None
    return r0, r1, c0, c1


def render(model: RenderModel, T_cam_from_bone: RigidTransform, intrinsics: Intrinsics, *,
           level: int = 0, box: tuple[int, int, int, int] | None = None,
           max_px_per_voxel: float = 1.5) -> Rendering | None:
    """Render the model's path-length image at a pose.

    Parameters
    ----------
    model : RenderModel
    T_cam_from_bone : RigidTransform
        Bone pose in the thesis camera frame (mm).
    intrinsics : Intrinsics
        Camera of the image to match (already scaled for a pyramid level).
    level : int
        Model pyramid level (0 = full resolution).
    box : (row0, row1, col0, col1), optional
        Pixel box to render; default :func:`project_bounds`.
    max_px_per_voxel : float
        Cells that project wider than this many pixels are split into 2x2x2 sub-cells.

    Returns
    -------
    Rendering or None
        None when the model is entirely behind the source or outside the image.

    Notes
    -----
    ``path(u, v) = sum_i f_i V_i fx fy / (y_i^2 cos theta_i) w_i(u, v)`` with the box-tent weights
    ``w_i`` (module docstring); pixel centres at integer ``(u, v)`` as
    :func:`fluo_common.camera.project_points`. The default box is :func:`project_bounds`, widened at a
    pooled level by half a cell so that it holds every cell's kernel.
    """
    level = int(np.clip(level, 0, len(model.levels) - 1))
    lev = model.levels[level]
    R = np.ascontiguousarray(T_cam_from_bone.R)
    fx, fy = intrinsics.fx_px, intrinsics.fy_px
    y_near = float(np.min(_camera_points(model.corners_mm, T_cam_from_bone)[:, 1]))
    depth = float((R @ model.centre_mm + T_cam_from_bone.t_mm)[1])
    cell = lev.edges_mm
    split = depth > 0 and float(cell.max()) * max(fx, fy) / depth > max_px_per_voxel
    size = 0.5 * cell if split else cell
    # the splat box's width along image u and v (mm at unit magnification): the rms extent of the
    # (sub-)cell's shadow, sqrt(sum_a (size_a R[row, a])^2); for a cube of edge s it is s at every rotation
    su_mm = float(np.sqrt(np.sum((size * R[0]) ** 2)))
    sv_mm = float(np.sqrt(np.sum((size * R[2]) ** 2)))
    if box is None:
        # a pooled cell sits at the centroid of its bone, inside the bounding box, but its splat box
        # (a whole cell) may reach past the box's faces by half a cell less half a voxel
        extra = 0
        if level > 0 and y_near > 1.0:
            extra = int(np.ceil(0.5 * float(cell.max() - model.levels[0].edges_mm.max()) * max(fx, fy) / y_near))
        box = project_bounds(model, T_cam_from_bone, intrinsics, margin_px=2 + extra)
        if box is None:
            return None
    r0, r1, c0, c1 = box
    h, w = r1 - r0, c1 - c0
    # padding that holds the whole kernel of every cell whose kernel reaches the box: half-support
    # d / 2 + 1 px, d the widest splat box, at the nearest corner of the bone's bounding box
    d_max = _MAX_BOX_PX if y_near <= 1.0 else min(max(su_mm * fx, sv_mm * fy) / y_near, _MAX_BOX_PX)
    reach = 0.5 * d_max + 1.0
    pad = int(np.ceil(2.0 * reach)) + 1
    args = (lev.points_mm, lev.weights_mm3, R, np.ascontiguousarray(T_cam_from_bone.t_mm), fx, fy,
            intrinsics.cx_px - c0, intrinsics.cy_px - r0, h, w, 0.5 * size if split else np.zeros(3),
            su_mm, sv_mm, reach, pad)
    n_cells = lev.points_mm.shape[0] * (8 if split else 1)
    threads = min(RENDER_THREADS, numba.config.NUMBA_NUM_THREADS)
    if threads > 1 and n_cells >= PARALLEL_MIN_CELLS:
        out3 = np.zeros((threads, h + 2 * pad, w + 2 * pad))
        _project_splat_parallel(*args, out3)
        out = out3.sum(axis=0)
    else:
        out = np.zeros((h + 2 * pad, w + 2 * pad))
        _project_splat(*args, out, 0, lev.points_mm.shape[0])
    return Rendering(out[pad:-pad, pad:-pad], r0, c0, (intrinsics.height_px, intrinsics.width_px), depth)


#: Threads of a large render (numba; capped by NUMBA_NUM_THREADS): two halves of the cells splat into
#: two images that are then summed.
RENDER_THREADS = 2
#: Cells (after splitting) from which a render runs on :data:`RENDER_THREADS` threads; below it the
#: threads' start-up and the extra image sum cost more than they save. Measured on the registration
#: benchmark's frame (5 starts, 2-core development machine, two runs each): 1.32-1.45 s per registration
#: from 5,000 cells against 2.0-2.2 s from 100,000 (every fine render serial); 1.0k, 5k, 12k and 30k
#: gave 2.02, 1.95-1.97, 2.08-2.26 and 2.16-2.33 s with one fine restart.
PARALLEL_MIN_CELLS = 5_000

#: Widest splat box (px): a cell projecting wider is squeezed to it (mass is kept; only close-ups of
#: a coarse level get there, and ``max_px_per_voxel`` splits those first).
_MAX_BOX_PX = 60.0


@numba.njit(cache=True, fastmath=True, nogil=True)
def _tent_cdf(x):  # pragma: no cover - compiled
    """Integral of the unit tent ``max(1 - |s|, 0)`` from -inf to ``x``: ``1/2 + c - c |c| / 2`` with
    ``c = clip(x, -1, 1)`` (branch-free)."""
    c = min(max(x, -1.0), 1.0)
    return 0.5 + c - 0.5 * c * abs(c)


@numba.njit(cache=True, fastmath=True, nogil=True)
def _box_tent3(u, d, half_inv_d):  # pragma: no cover - compiled
    """:func:`_box_tent_weights` for ``d <= 1``, written out: ``(j0, w0, w1, w2)``, the weights at
    pixels ``j0 + 0, 1, 2`` with ``j0 = floor(u - d / 2)``; ``half_inv_d = 1 / (2 d)``. Branch-free
    (``max(q, 0) = (|q| + q) / 2``): this runs once per axis per voxel."""
    a = u - 0.5 * d
    fl = np.floor(a)
    fa = a - fl  # in [0, 1)
    q = fa + d - 1.0  # b - j0 - 1, in [-1, 1)
    aq = abs(q)
    g = 0.5 * (aq - q)
    r = 0.5 * (aq + q)
    return (int(fl), ((1.0 - fa) * (1.0 - fa) - g * g) * half_inv_d,
            (1.0 + 2.0 * q - q * aq - fa * fa) * half_inv_d, r * r * half_inv_d)


@numba.njit(cache=True, fastmath=True, nogil=True)
def _box_tent_weights(u, d, wbuf):  # pragma: no cover - compiled
    """Weights of the box of width ``d`` px centred at ``u`` convolved with the unit tent, at the
    pixels ``j0 .. j0 + n - 1``; returns ``(j0, n)``, the weights in ``wbuf[:n]``:
    ``w_j = (F(b - j) - F(a - j)) / d``, ``a, b = u -+ d / 2``, ``F`` the tent's integral."""
    a = u - 0.5 * d
    b = u + 0.5 * d
    j0 = int(np.floor(a))
    n = int(np.ceil(b)) - j0 + 1
    inv = 1.0 / d
    for k in range(n):
        j = j0 + k
        wbuf[k] = (_tent_cdf(b - j) - _tent_cdf(a - j)) * inv
    return j0, n


@numba.njit(cache=True, fastmath=True, nogil=True, parallel=True)
def _project_splat_parallel(pts, wts, R, t, fx, fy, cx, cy, h, w, off, su_mm, sv_mm, reach, pad,
                            out):  # pragma: no cover - compiled
    """:func:`_project_splat` over ``out.shape[0]`` threads, each on its share of the cells and its own
    image ``out[k]`` (the caller sums them): the splat's scattered writes need no locks."""
    nt = out.shape[0]
    n = pts.shape[0]
    for k in numba.prange(nt):
        _project_splat(pts, wts, R, t, fx, fy, cx, cy, h, w, off, su_mm, sv_mm, reach, pad, out[k],
                       n * k // nt, n * (k + 1) // nt)


@numba.njit(cache=True, fastmath=True, nogil=True)
def _project_splat(pts, wts, R, t, fx, fy, cx, cy, h, w, off, su_mm, sv_mm, reach, pad, out,
                   i_start, i_stop):  # pragma: no cover
    """Project every cell and splat its path-length contribution into ``out`` (shape (h + 2 pad,
    w + 2 pad): ``pad`` pixels of padding each side, enough for the whole kernel of a cell that reaches
    the box, so no write is clipped) with the box-tent kernel (module docstring). ``off`` (3,) > 0
    splits each cell into 2x2x2 sub-cells offset by ``+-off`` mm along the bone axes; ``su_mm``,
    ``sv_mm`` are the (sub-)cell's shadow widths along u and v at unit magnification; a cell whose
    centre is more than ``reach`` px outside the box is skipped (its kernel misses the box). Cells
    ``i_start .. i_stop - 1`` only."""
    nsub = 8 if off[0] > 0.0 else 1
    wu = np.empty(int(_MAX_BOX_PX) + 4)
    wv = np.empty(int(_MAX_BOX_PX) + 4)
    ku = 0.5 / (su_mm * fx)  # 1 / (2 du) = y ku
    kv = 0.5 / (sv_mm * fy)
    for i in range(i_start, i_stop):
        wi = wts[i] / nsub
        for k in range(nsub):
            px = pts[i, 0]
            py = pts[i, 1]
            pz = pts[i, 2]
            if nsub == 8:
                px += off[0] if (k & 1) else -off[0]
                py += off[1] if (k & 2) else -off[1]
                pz += off[2] if (k & 4) else -off[2]
            x = R[0, 0] * px + R[0, 1] * py + R[0, 2] * pz + t[0]
            y = R[1, 0] * px + R[1, 1] * py + R[1, 2] * pz + t[1]
            z = R[2, 0] * px + R[2, 1] * py + R[2, 2] * pz + t[2]
            if y <= 1.0:
                continue
            iy = 1.0 / y
            u = fx * x * iy + cx
            v = -fy * z * iy + cy
            if u < -reach or u > w - 1 + reach or v < -reach or v > h - 1 + reach:
                continue
            du = su_mm * fx * iy
            dv = sv_mm * fy * iy
            # V fx fy / (y^2 cos theta), cos theta = y / |p|
            c = wi * fx * fy * iy * iy * np.sqrt(x * x + y * y + z * z) * iy
            if du <= 1.0 and dv <= 1.0 and du >= 1e-3 and dv >= 1e-3:
                # the usual case, written out: 3 x 3 pixels from floor(u - du / 2), floor(v - dv / 2)
                ju0, u0, u1, u2 = _box_tent3(u, du, y * ku)
                jv0, v0, v1, v2 = _box_tent3(v, dv, y * kv)
                ju0 += pad
                jv0 += pad
                out[jv0, ju0] += c * v0 * u0
                out[jv0, ju0 + 1] += c * v0 * u1
                out[jv0, ju0 + 2] += c * v0 * u2
                out[jv0 + 1, ju0] += c * v1 * u0
                out[jv0 + 1, ju0 + 1] += c * v1 * u1
                out[jv0 + 1, ju0 + 2] += c * v1 * u2
                out[jv0 + 2, ju0] += c * v2 * u0
                out[jv0 + 2, ju0 + 1] += c * v2 * u1
                out[jv0 + 2, ju0 + 2] += c * v2 * u2
                continue
            du = min(max(du, 1e-3), _MAX_BOX_PX)
            dv = min(max(dv, 1e-3), _MAX_BOX_PX)
            ju0, nu = _box_tent_weights(u, du, wu)
            jv0, nv = _box_tent_weights(v, dv, wv)
            for a in range(nv):
                ca = c * wv[a]
                row = jv0 + a + pad
                for b in range(nu):
                    out[row, ju0 + b + pad] += ca * wu[b]


def explainable_mask(model: RenderModel, T_cam_from_bone: RigidTransform, intrinsics: Intrinsics,
                     box: tuple[int, int, int, int], *, margin_mm: float = 5.0) -> np.ndarray:
    """Pixels of ``box`` that the model can explain: the distal side of its cut (thesis 2.2.5, the MRI
    model stops ~150 mm above the knee while the image and the mask show the whole femur).

    Parameters
    ----------
    model : RenderModel
    T_cam_from_bone : RigidTransform
    intrinsics : Intrinsics
    box : (row0, row1, col0, col1)
    margin_mm : float
        The boundary is moved this far distally, so the model's flat cut face and the shaft beyond it
        never enter a metric.

    Returns
    -------
    ndarray of bool, shape (row1 - row0, col1 - col0)
        All True for a model without a cut.

    Notes
    -----
    The cut plane (point ``c``, outward normal ``n``) is projected as the image line through the
    projections of ``c' = c - margin n`` and ``c' + 30 mm e``, where ``e`` is the in-plane direction of
    the cut most parallel to the image plane; the kept side is the one holding the projected rotation
    centre (near the knee).
    """
    r0, r1, c0, c1 = box
    keep = np.ones((r1 - r0, c1 - c0), dtype=bool)
    if model.cut_point_mm is None or model.cut_normal is None:
        return keep
    n = model.cut_normal / np.linalg.norm(model.cut_normal)
    c = model.cut_point_mm - margin_mm * n
    # in-plane directions of the cut; choose the one whose camera image is least along the beam (y)
    basis = np.linalg.svd(np.eye(3) - np.outer(n, n))[0][:, :2]
    cam_dirs = T_cam_from_bone.R @ basis
    e = basis[:, int(np.argmin(np.abs(cam_dirs[1])))]
    pts = np.stack([c, c + 30.0 * e, model.centre_mm])
    p = _camera_points(pts, T_cam_from_bone)
    if np.any(p[:, 1] <= 1.0):
        return keep
    u = intrinsics.fx_px * p[:, 0] / p[:, 1] + intrinsics.cx_px - c0
    v = -intrinsics.fy_px * p[:, 2] / p[:, 1] + intrinsics.cy_px - r0
    du, dv = u[1] - u[0], v[1] - v[0]
    if du * du + dv * dv < 1e-12:
        return keep
    vv, uu = np.mgrid[0:r1 - r0, 0:c1 - c0]
    side = (uu - u[0]) * dv - (vv - v[0]) * du
    centre_side = (u[2] - u[0]) * dv - (v[2] - v[0]) * du
    return side * np.sign(centre_side) > 0
