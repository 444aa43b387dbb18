"""Exact ray / closed-mesh path lengths by rasterising front and back faces (the phantom's own code).

A ray crossing a closed, outward-oriented triangle mesh enters it through faces whose normal points
against the ray and leaves it through faces whose normal points along it, so the length of the ray
inside the solid is::

    L = sum_exits t  -  sum_entries t          (t: distance from the source to the crossing)

which holds for any closed mesh, convex or not. Each face is rasterised in the image: every sample
point (a pixel centre, or ``supersample**2`` points per pixel) whose projection falls inside the
projected triangle gets the signed crossing distance of its ray with the triangle's plane.

Watertightness. A sample exactly on an edge shared by two faces must be counted once. Every edge
function is evaluated with its end points in canonical order (lower vertex index first) and its sign
flipped per face, so the two faces sharing an edge see exactly opposite values (no cracks from
rounding); a sample with an edge value of exactly zero belongs to the face for which the canonical
edge direction agrees with the face's projected winding (the classic top-left rule, in another
guise). Entries and exits then pair up at every sample: :func:`mesh_path_lengths` reports the samples
where they do not (``unpaired``), zero for a closed mesh.

The same rasteriser, with an orthographic projection along a volume axis, fills a voxel grid with the
exact partial-volume fraction along that axis (:func:`voxelize`), which makes the bone model volume.

This module is independent of the registration renderer (fluo_register) and of every stage package.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fluo_common.camera import Intrinsics

__all__ = ["MeshSolid", "mesh_path_lengths", "rasterise", "voxelize"]


@dataclass(frozen=True, eq=False)
class MeshSolid:
    """A closed triangle mesh fixed in a segment frame, rendered as one union group.

    Attributes
    ----------
    segment : str
        Pose key of the segment it moves with (``"femur"``).
    tissue : str
        Tissue label of :data:`fluo_mocap_bringup.phantom.xray.TISSUE_MU`.
    group : str
        Path-length group (``"femur"``, ``"femur_inner"``...).
    vertices_mm : ndarray, shape (V, 3)
        In the segment frame.
    faces : ndarray, shape (F, 3) int
        Outward-oriented (counter-clockwise seen from outside).
    """

    segment: str
    tissue: str
    group: str
    vertices_mm: np.ndarray
    faces: np.ndarray


_EDGE_CACHE: dict[tuple, tuple] = {}


def _canonical_edges(faces: np.ndarray) -> tuple[list, list, list]:
    """Per face and edge k (vertex k -> k+1): the end points in canonical order (lower index first)
    and the sign that turns the canonical edge function into the face's own; cached per face array."""
    key = (id(faces), faces.shape)
    hit = _EDGE_CACHE.get(key)
    if hit is None or hit[3] is not faces:
        i0s, i1s, sgns = [], [], []
        for k in range(3):
            a = faces[:, k]
            b = faces[:, (k + 1) % 3]
            swap = a > b
            i0s.append(np.where(swap, b, a))
            i1s.append(np.where(swap, a, b))
            sgns.append(np.where(swap, -1.0, 1.0))
        if len(_EDGE_CACHE) > 16:
            _EDGE_CACHE.clear()
        hit = _EDGE_CACHE[key] = (i0s, i1s, sgns, faces)
    return hit[:3]


def rasterise(q: np.ndarray, faces: np.ndarray, n_cols: int, n_rows: int
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Which integer sample points lie inside which projected triangles.

    Parameters
    ----------
    q : ndarray, shape (V, 2)
        Projected vertices in sample coordinates (column, row); samples are at integer positions
        ``0 <= col < n_cols``, ``0 <= row < n_rows``.
    faces : ndarray, shape (F, 3) int
    n_cols, n_rows : int

    Returns
    -------
    face : ndarray (K,) int
        Face of each hit.
    col, row : ndarray (K,) int
        Sample of each hit. A sample on an edge shared by two faces of the same facing is reported
        for exactly one of them.
    """
    faces = faces if isinstance(faces, np.ndarray) and faces.dtype == np.int64 else np.asarray(faces, np.int64)
    i0s, i1s, sgns = _canonical_edges(faces)
    qx, qy = q[:, 0], q[:, 1]
    x0, x1, x2 = qx[faces[:, 0]], qx[faces[:, 1]], qx[faces[:, 2]]
    y0, y1, y2 = qy[faces[:, 0]], qy[faces[:, 1]], qy[faces[:, 2]]
    area = (x1 - x0) * (y2 - y0) - (y1 - y0) * (x2 - x0)
    lo_c = np.maximum(np.ceil(np.minimum(np.minimum(x0, x1), x2)), 0).astype(np.int64)
    lo_r = np.maximum(np.ceil(np.minimum(np.minimum(y0, y1), y2)), 0).astype(np.int64)
    hi_c = np.minimum(np.floor(np.maximum(np.maximum(x0, x1), x2)), n_cols - 1).astype(np.int64)
    hi_r = np.minimum(np.floor(np.maximum(np.maximum(y0, y1), y2)), n_rows - 1).astype(np.int64)
    nx = hi_c - lo_c + 1
    ny = hi_r - lo_r + 1
    fi = np.flatnonzero((nx > 0) & (ny > 0) & (area != 0))
    if fi.size == 0:
        empty = np.zeros(0, np.int64)
        return empty, empty, empty
    counts = nx[fi] * ny[fi]
    face = np.repeat(fi, counts)
    start = np.repeat(np.cumsum(counts) - counts, counts)
    local = np.arange(face.size, dtype=np.int64) - start
    nxf = nx[face]
    col = lo_c[face] + local % nxf
    row = lo_r[face] + local // nxf
    orient = np.sign(area)[face]
    inside = np.ones(face.size, bool)
    pc = col.astype(np.float64)
    pr = row.astype(np.float64)
    for k in range(3):
        a, b = i0s[k], i1s[k]
        ex, ey = qx[b] - qx[a], qy[b] - qy[a]  # per face, canonical order
        s = sgns[k][face] * orient
        w = s * (ex[face] * (pr - qy[a][face]) - ey[face] * (pc - qx[a][face]))
        inside &= (w > 0) | ((w == 0) & (s > 0))
    return face[inside], col[inside], row[inside]


def mesh_path_lengths(intrinsics: Intrinsics, vertices_cam_mm: np.ndarray, faces: np.ndarray, *,
                      supersample: int = 1) -> tuple[np.ndarray, np.ndarray, int]:
    """Path length of every pixel's ray through a closed mesh.

    Parameters
    ----------
    intrinsics : Intrinsics
        The true camera; the source is the origin of the thesis ``cam`` frame (x right in the image,
        y along the beam, z up in the image).
    vertices_cam_mm : ndarray, shape (V, 3)
        Mesh vertices in the ``cam`` frame (all in front of the source, y > 0).
    faces : ndarray, shape (F, 3) int
        Outward-oriented faces.
    supersample : int
        Sample rays per pixel along each axis; path lengths are averaged over the pixel.

    Returns
    -------
    length_mm : ndarray (H, W) float32
        Mean path length over the pixel's sample rays.
    cover : ndarray (H, W) float32
        Fraction of the pixel's sample rays that cross the solid.
    unpaired : int
        Sample rays whose entries and exits do not pair up (0 for a closed mesh).
    """
    V = np.asarray(vertices_cam_mm, np.float64)
    F = np.asarray(faces, np.int64)
    if np.any(V[:, 1] <= 1.0):
        raise ValueError("mesh reaches the source plane (y <= 1 mm in the cam frame)")
    ss = int(supersample)
    H, W = intrinsics.height_px, intrinsics.width_px
    fx, fy, cx, cy = intrinsics.fx_px, intrinsics.fy_px, intrinsics.cx_px, intrinsics.cy_px
    u = fx * V[:, 0] / V[:, 1] + cx
    v = -fy * V[:, 2] / V[:, 1] + cy
    q = np.stack([(u + 0.5) * ss - 0.5, (v + 0.5) * ss - 0.5], axis=1)
    face, col, row = rasterise(q, F, W * ss, H * ss)
    # the ray through sample (col, row) and its crossing with the face's plane
    du = ((col + 0.5) / ss - 0.5 - cx) / fx
    dv = -((row + 0.5) / ss - 0.5 - cy) / fy
    v0 = V[F[:, 0]]
    n = np.cross(V[F[:, 1]] - v0, V[F[:, 2]] - v0)
    nv0 = np.einsum("ij,ij->i", n, v0)
    nf = n[face]
    nd = nf[:, 0] * du + nf[:, 1] + nf[:, 2] * dv
    lam = nv0[face] / nd
    t = lam * np.sqrt(du * du + 1.0 + dv * dv)
    sign = np.sign(nv0[face])  # + exit (normal along the ray), - entry
    idx = row * (W * ss) + col
    n_s = H * ss * W * ss
    L = np.bincount(idx, weights=sign * t, minlength=n_s)
    parity = np.bincount(idx, weights=sign, minlength=n_s)
    unpaired = int(np.count_nonzero(np.abs(parity) > 0.5))
    L = np.maximum(L, 0.0).reshape(H, ss, W, ss)
    length = L.mean(axis=(1, 3)).astype(np.float32)
    cover = (L > 1e-6).mean(axis=(1, 3)).astype(np.float32)
    return length, cover, unpaired


def voxelize(vertices_mm: np.ndarray, faces: np.ndarray, *, origin_mm: np.ndarray, voxel_mm: float,
             shape: tuple[int, int, int], subsamples: int = 2) -> np.ndarray:
    """Partial-volume fraction of a closed mesh on a regular grid.

    Parameters
    ----------
    vertices_mm : ndarray, shape (V, 3)
        In the grid's frame (axes along i, j, k).
    faces : ndarray, shape (F, 3) int
        Outward-oriented.
    origin_mm : ndarray, shape (3,)
        Centre of voxel (0, 0, 0).
    voxel_mm : float
        Isotropic voxel size.
    shape : (I, J, K)
    subsamples : int
        Sample columns per voxel along i and j; along k the fraction is exact.

    Returns
    -------
    ndarray, shape (I, J, K) float32
        Fraction of each voxel inside the mesh, in [0, 1].

    Notes
    -----
    Columns along k are rasterised like rays (:func:`rasterise`); each crossing at height z with
    weight +1 (entry, normal against +k) or -1 (exit) adds ``w * clip((z_hi - z) / h, 0, 1)`` to every
    voxel ``[z_lo, z_hi]`` of its column: a partial term for the voxel holding it and a step for all
    above, summed with a cumulative sum.
    """
    V = np.asarray(vertices_mm, np.float64) - np.asarray(origin_mm, np.float64)
    F = np.asarray(faces, np.int64)
    h = float(voxel_mm)
    ni, nj, K = (int(n) for n in shape)
    s = int(subsamples)
    # sample (a, b) of voxel column (i, j) at i + (a + 0.5) / s - 0.5 voxels
    q = np.stack([(V[:, 0] / h + 0.5) * s - 0.5, (V[:, 1] / h + 0.5) * s - 0.5], axis=1)
    face, ci, cj = rasterise(q, F, ni * s, nj * s)
    x = ((ci + 0.5) / s - 0.5) * h
    y = ((cj + 0.5) / s - 0.5) * h
    v0 = V[F[:, 0]]
    n = np.cross(V[F[:, 1]] - v0, V[F[:, 2]] - v0)
    nf = n[face]
    z = (np.einsum("ij,ij->i", nf, v0[face]) - nf[:, 0] * x - nf[:, 1] * y) / nf[:, 2]
    w = -np.sign(nf[:, 2])  # entry along +k: normal points to -k
    zk = z / h + 0.5  # position in voxel-edge units: voxel k spans [k, k + 1)
    k0 = np.floor(zk).astype(np.int64)
    partial = (k0 + 1) - zk
    col = (ci // s) * nj + (cj // s)
    out = np.zeros((ni * nj, K + 1), np.float64)
    steps = np.zeros((ni * nj, K + 1), np.float64)
    ok = (k0 >= 0) & (k0 < K)
    np.add.at(out, (col[ok], k0[ok]), w[ok] * partial[ok])
    np.add.at(steps, (col[ok], k0[ok] + 1), w[ok])
    below = k0 < 0
    np.add.at(steps, (col[below], np.zeros(int(below.sum()), np.int64)), w[below])
    frac = (out + np.cumsum(steps, axis=1))[:, :K] / (s * s)
    return np.clip(frac, 0.0, 1.0).reshape(ni, nj, K).astype(np.float32)
