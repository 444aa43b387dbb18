"""Bone surface meshes (STL, PLY, OBJ) and their voxelisation into a partial-volume bone model.

A closed triangle surface of the bone (e.g. exported from a segmentation tool) is read with trimesh,
checked (closed, manifold, no degenerate faces, consistently wound; turned outward when it points
inward) and, for everything that needs a bone *volume*, turned into one by :func:`mesh_to_volume`.

Units and frames
----------------
Vertex coordinates are taken as millimetres in the mesh's own axes, read as RAS (x -> Right,
y -> Anterior, z -> Superior), like the scanner coordinates of the volume the mesh was segmented from.
The voxel grid of :func:`mesh_to_volume` has exactly these axes and is symmetric about the centre of the
mesh's axis-aligned bounding box (AABB), so the bone frame of a mesh (:mod:`fluo_common.io.volume`:
RAS axes, origin at the volume centre) is::

    p_bone = p_mesh - centre_mm          centre_mm = (bounds_mm[0] + bounds_mm[1]) / 2   [mm]

exactly, whatever the voxel size, margin or sub-sampling.

Voxelisation
------------
Each voxel holds the fraction of it inside the surface, in [0, 1]. The fraction is integrated over
``subsamples x subsamples`` columns per voxel along z: each column is a line ``(x, y) = const``; the
triangles whose xy projection contains the column give the z crossings, and the exact overlap of the
inside intervals with each voxel's z range is accumulated (a winding number: a crossing through a face
whose outward normal points down enters, one pointing up leaves). No crossing is sorted: the winding
number is a sum of steps, so the overlap with voxel ``[a, b]`` is ``sum_c s_c (b - clip(z_c, a, b))``.

The point-in-triangle test is watertight: x and y of the vertices and columns are put on an integer
lattice (a few nm, relative to the AABB centre) so that the edge functions are computed exactly in
int64; each is evaluated with the edge's vertices in a canonical order (lower vertex index first) and
its sign flipped by the triangle's orientation, so the two triangles sharing an edge see exactly
opposite values; a column exactly on an edge or a vertex is decided as if moved by ``(eps, eps**2)``
(the sign of the edge function's x gradient, then its y gradient), so it is counted by exactly one of
the triangles around it and no column leaks (faces vertical in projection are never hit).

Accuracy: z is integrated exactly, x and y by the midpoint rule over the columns, so a face parallel to
z moves the volume by up to one column spacing times its area (an axis-aligned box); for curved bone
surfaces the summed fraction is within about 1e-4 of the mesh volume at 0.8 mm (TLEM 2.0 femur:
1.6e-5), and voxelising its 75k triangles takes about a second.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from functools import cached_property
from itertools import pairwise
from pathlib import Path

import numpy as np

from .volume import Volume

__all__ = ["MESH_SUFFIXES", "SurfaceMesh", "mesh_to_volume", "read_mesh"]

#: File name endings read as a surface mesh (case-insensitive).
MESH_SUFFIXES = (".stl", ".ply", ".obj")
#: A face whose area is at most this times the squared AABB diagonal counts as degenerate (zero area up
#: to rounding). Marching cubes legitimately leaves slivers of 1e-13 of it (a femur segmentation's STL:
#: 5e-9 mm² against 5e4 mm²), which are kept.
_DEGENERATE_REL_AREA = 1e-18
#: Candidate (triangle, column) pairs tested at once by :func:`mesh_to_volume` (bounds its memory).
_CHUNK_PAIRS = 4_000_000


@dataclass(frozen=True, eq=False)
class SurfaceMesh:
    """A closed, outward-oriented triangle surface of a bone.

    Attributes
    ----------
    path : Path
        The file it was read from.
    vertices_mm : ndarray, shape (V, 3), float64
        Vertex positions in the mesh's own axes (taken as RAS), mm. Duplicate vertices are merged.
    faces : ndarray, shape (F, 3), int64
        Vertex indices of each triangle, counter-clockwise seen from outside (outward normals).
    sha256 : str
        Hex SHA-256 of the file's bytes.
    """

    path: Path
    vertices_mm: np.ndarray
    faces: np.ndarray
    sha256: str

    @property
    def n_vertices(self) -> int:
        return int(self.vertices_mm.shape[0])

    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[0])

    @cached_property
    def volume_mm3(self) -> float:
        """Enclosed volume (mm³), divergence theorem; positive for outward normals."""
        v0, v1, v2 = (self.vertices_mm[self.faces[:, n]] for n in range(3))
        return float(np.einsum("ij,ij->i", v0, np.cross(v1, v2)).sum() / 6.0)

    @cached_property
    def area_mm2(self) -> float:
        """Surface area (mm²)."""
        return float(_face_areas(self.vertices_mm, self.faces).sum())

    @property
    def bounds_mm(self) -> np.ndarray:
        """Axis-aligned bounding box, shape (2, 3): row 0 the minimum, row 1 the maximum x, y, z (mm)."""
        return np.stack([self.vertices_mm.min(axis=0), self.vertices_mm.max(axis=0)])

    @property
    def extent_mm(self) -> np.ndarray:
        """AABB size along x, y, z (mm), shape (3,)."""
        b = self.bounds_mm
        return b[1] - b[0]

    @property
    def centre_mm(self) -> np.ndarray:
        """AABB centre, shape (3,) mm: the origin of the bone frame of this mesh (module docstring)."""
        b = self.bounds_mm
        return (b[0] + b[1]) / 2.0


def _face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    v0 = vertices[faces[:, 0]]
    return 0.5 * np.linalg.norm(np.cross(vertices[faces[:, 1]] - v0, vertices[faces[:, 2]] - v0), axis=1)


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def read_mesh(path: str | os.PathLike) -> SurfaceMesh:
    """Read and check a closed bone surface: STL, PLY or OBJ, coordinates in mm.

    Duplicate vertices are merged first (trimesh ``process=True``). A surface whose normals point
    inwards (negative enclosed volume) is turned outward and accepted.

    Parameters
    ----------
    path : str or path-like
        An ``.stl``, ``.ply`` or ``.obj`` file.

    Returns
    -------
    SurfaceMesh

    Raises
    ------
    FileNotFoundError
        The file does not exist.
    ValueError
        The message names the file and the problem: unreadable or not a triangle mesh, empty, not
        finite, degenerate (zero-area) faces, non-manifold edges (shared by more than two faces), open
        (boundary edges: not watertight), inconsistent winding, or no enclosed volume.
    """
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such mesh file")
    if not path.name.lower().endswith(MESH_SUFFIXES):
        raise ValueError(f"{path}: unknown mesh format (expected .stl, .ply or .obj)")
    try:
        tm = trimesh.load(str(path), force="mesh", process=True)
    except Exception as exc:  # trimesh raises many types for corrupt files (struct, ValueError, KeyError...)
        raise ValueError(f"{path}: unreadable mesh file ({exc.__class__.__name__}: {exc})") from None
    if not isinstance(tm, trimesh.Trimesh):
        raise ValueError(f"{path}: not a triangle mesh (trimesh read a {tm.__class__.__name__})")
    vertices = np.asarray(tm.vertices, dtype=np.float64)
    faces = np.asarray(tm.faces, dtype=np.int64).reshape(-1, 3)
    if faces.shape[0] == 0 or vertices.shape[0] == 0:
        raise ValueError(f"{path}: empty mesh ({vertices.shape[0]} vertices, {faces.shape[0]} faces)")
    if not np.all(np.isfinite(vertices)):
        raise ValueError(f"{path}: mesh has non-finite vertex coordinates")
    diag2 = float(np.sum((vertices.max(axis=0) - vertices.min(axis=0)) ** 2))
    n_degenerate = int(np.count_nonzero(_face_areas(vertices, faces) <= _DEGENERATE_REL_AREA * diag2))
    if n_degenerate:
        raise ValueError(f"{path}: {n_degenerate} degenerate (zero-area) face(s) of {faces.shape[0]}; "
                         f"repair the mesh (remove degenerate faces, then close it)")
    edges = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    n_nonmanifold = int(np.count_nonzero(counts > 2))
    if n_nonmanifold:
        raise ValueError(f"{path}: {n_nonmanifold} non-manifold edge(s) (shared by more than two faces); "
                         f"a bone surface must be a closed 2-manifold")
    n_boundary = int(np.count_nonzero(counts == 1))
    if n_boundary:
        raise ValueError(f"{path}: open mesh, {n_boundary} boundary edge(s) (not watertight); "
                         f"a bone surface must be closed")
    if not tm.is_winding_consistent:
        raise ValueError(f"{path}: inconsistent winding (neighbouring faces are oriented oppositely)")
    mesh = SurfaceMesh(path=path, vertices_mm=vertices, faces=faces, sha256=_sha256(path))
    vol = mesh.volume_mm3
    if not abs(vol) > _DEGENERATE_REL_AREA * diag2 ** 1.5:
        raise ValueError(f"{path}: the closed surface encloses no volume ({vol:g} mm³)")
    if vol < 0:  # inward normals: turn them outward
        mesh = SurfaceMesh(path=path, vertices_mm=vertices, faces=np.ascontiguousarray(faces[:, ::-1]),
                           sha256=mesh.sha256)
    return mesh


def mesh_to_volume(mesh: SurfaceMesh, *, voxel_mm: float = 0.8, margin_mm: float = 2.0,
                   subsamples: int = 2) -> Volume:
    """Voxelise a closed surface into a partial-volume bone fraction (see the module docstring).

    Parameters
    ----------
    mesh : SurfaceMesh
        Closed, consistently wound (either orientation; :func:`read_mesh` makes it outward).
    voxel_mm : float
        Isotropic voxel size (mm).
    margin_mm : float
        At least this much empty space between the AABB and the grid's border on every side (mm).
    subsamples : int
        Columns per voxel along x and along y (``subsamples**2`` in all); z is integrated exactly.

    Returns
    -------
    Volume
        ``data``: float32 (I, J, K) bone fraction in [0, 1]; ``spacing_mm`` = ``voxel_mm``;
        ``affine_ras``: voxel index -> mesh coordinates (mm), with
        ``affine_ras @ [centre_ijk, 1] = mesh.centre_mm``; ``mesh``: this mesh; ``path``: its file.

    Raises
    ------
    ValueError
        A non-positive voxel size, negative margin or sub-sample count below 1.
    """
    s = float(voxel_mm)
    if not (np.isfinite(s) and s > 0):
        raise ValueError(f"voxel_mm must be positive, got {voxel_mm!r}")
    if not (np.isfinite(margin_mm) and margin_mm >= 0):
        raise ValueError(f"margin_mm must be >= 0, got {margin_mm!r}")
    if int(subsamples) != subsamples or subsamples < 1:
        raise ValueError(f"subsamples must be an integer >= 1, got {subsamples!r}")
    sub = int(subsamples)
    centre = mesh.centre_mm
    frac = _winding_fraction(mesh, s, float(margin_mm), sub)
    n = np.asarray(frac.shape, dtype=np.int64)
    data = np.clip(frac, 0.0, 1.0).astype(np.float32)
    affine = np.eye(4)
    affine[:3, :3] = np.diag([s, s, s])
    affine[:3, 3] = centre - (n - 1) / 2.0 * s
    return Volume(path=mesh.path, data=np.ascontiguousarray(data), spacing_mm=np.full(3, s),
                  affine_ras=affine, mesh=mesh)


def _winding_fraction(mesh: SurfaceMesh, s: float, margin_mm: float, sub: int) -> np.ndarray:
    """The bone fraction before clipping, float64 (I, J, K): the mean winding number over each voxel.

    For a closed, consistently wound, self-intersection-free surface it lies in [0, 1] up to rounding;
    a value outside (or a non-zero border voxel) would be a missed or doubled crossing.
    """
    centre = mesh.centre_mm
    # grid: n voxels per axis, symmetric about the AABB centre, covering the AABB plus the margin
    need = (mesh.extent_mm + 2.0 * margin_mm) / s
    n = np.maximum(np.ceil(need - 1e-9), 1).astype(np.int64)
    nx, ny, nz = (int(v) for v in n)
    v = mesh.vertices_mm - centre  # centred coordinates: the grid is symmetric about 0
    h = s / sub
    Nx, Ny = nx * sub, ny * sub
    ux = (np.arange(Nx) + 0.5 - Nx / 2.0) * h  # column positions (centred, mm)
    uy = (np.arange(Ny) + 0.5 - Ny / 2.0) * h
    z_lo = -nz * s / 2.0
    faces = mesh.faces
    orient = 1.0 if mesh.volume_mm3 >= 0 else -1.0  # +1: outward normals

    # Exact predicates: x and y (vertices and columns) on an integer lattice of step 2**-k mm, fine enough
    # to be invisible (2 nm for a 400 mm bone) and coarse enough that every edge function below is
    # computed exactly in int64 (|coordinate| <= 2**28, products <= 2**58).
    reach = max(float(np.abs(v[:, :2]).max(initial=0.0)), Nx * h / 2.0, Ny * h / 2.0, 1e-300)
    unit = 2.0 ** np.ceil(np.log2(reach / 2.0**28))
    X, Y = np.rint(v[:, 0] / unit).astype(np.int64), np.rint(v[:, 1] / unit).astype(np.int64)
    UX, UY = np.rint(ux / unit).astype(np.int64), np.rint(uy / unit).astype(np.int64)

    # per-triangle edge data, canonical order (lower vertex index first); edge k is opposite vertex k
    ia = faces[:, [1, 2, 0]]
    ib = faces[:, [2, 0, 1]]
    lo, hi = np.minimum(ia, ib), np.maximum(ia, ib)
    sigma = np.where(ia < ib, 1, -1).astype(np.int64)  # (F, 3): the triangle's edge direction vs canonical
    xl, yl = X[lo], Y[lo]
    dx, dy = X[hi] - xl, Y[hi] - yl  # canonical edge vectors (F, 3)
    # the edge function E(p) = sigma * (dx (py - yl) - dy (px - xl)); its gradient sigma * (-dy, dx)
    gx, gy = -sigma * dy, sigma * dx
    tie = np.where(gx != 0, np.sign(gx), np.sign(gy))  # the sign at p + (eps, eps**2) when E(p) = 0
    fx, fy = X[faces], Y[faces]
    area2 = ((fx[:, 1] - fx[:, 0]) * (fy[:, 2] - fy[:, 0])
             - (fy[:, 1] - fy[:, 0]) * (fx[:, 2] - fx[:, 0]))  # twice the signed projected area
    vx, vy, vz = v[faces, 0], v[faces, 1], v[faces, 2]  # (F, 3)
    # candidate columns: the triangle's xy bounding box, widened by one column (the edge test decides)
    qx0 = np.clip(np.ceil(vx.min(axis=1) / h + Nx / 2.0 - 0.5).astype(np.int64) - 1, 0, Nx - 1)
    qx1 = np.clip(np.floor(vx.max(axis=1) / h + Nx / 2.0 - 0.5).astype(np.int64) + 1, 0, Nx - 1)
    qy0 = np.clip(np.ceil(vy.min(axis=1) / h + Ny / 2.0 - 0.5).astype(np.int64) - 1, 0, Ny - 1)
    qy1 = np.clip(np.floor(vy.max(axis=1) / h + Ny / 2.0 - 0.5).astype(np.int64) + 1, 0, Ny - 1)
    cy = qy1 - qy0 + 1
    count = (qx1 - qx0 + 1) * cy
    count[area2 == 0] = 0  # vertical in projection: a perturbed column never hits it
    tris = np.flatnonzero(count)

    flat_idx, part_w, step_idx, step_w = [], [], [], []
    csum = np.cumsum(count[tris])
    starts = np.searchsorted(csum, np.arange(0, csum[-1] if csum.size else 0, _CHUNK_PAIRS), side="right")
    bounds = [*starts.tolist(), tris.size]
    for a, b in pairwise(bounds):
        if a >= b:
            continue
        t_ids = tris[a:b]
        cnt = count[t_ids]
        t = np.repeat(t_ids, cnt)
        local = np.arange(t.size) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        qx = qx0[t] + local // cy[t]
        qy = qy0[t] + local % cy[t]
        px, py = UX[qx][:, None], UY[qy][:, None]
        E = sigma[t] * (dx[t] * (py - yl[t]) - dy[t] * (px - xl[t]))  # (P, 3), exact
        sgn = np.where(E != 0, np.sign(E), tie[t])
        hit = (sgn[:, 0] == sgn[:, 1]) & (sgn[:, 1] == sgn[:, 2]) & (sgn[:, 0] != 0)
        if not hit.any():
            continue
        t, qx, qy, side = t[hit], qx[hit], qy[hit], sgn[hit, 0].astype(np.float64)
        E = E[hit].astype(np.float64)
        den = E.sum(axis=1)  # twice the projected area, the sign of every E of a hit; never 0 for a hit
        z = np.where(den != 0, np.einsum("ij,ij->i", E, vz[t]) / np.where(den != 0, den, 1.0),
                     vz[t].mean(axis=1))
        z = np.clip(z, vz[t].min(axis=1), vz[t].max(axis=1))
        # side +1: counter-clockwise seen from +z, outward normal up: the column leaves the bone there
        w = -side * orient / (sub * sub)
        tc = np.clip((z - z_lo) / s, 0.0, float(nz))
        k0 = np.minimum(np.floor(tc).astype(np.int64), nz - 1)
        base = ((qx // sub) * ny + (qy // sub)) * (nz + 1)
        flat_idx.append(base + k0)
        part_w.append(w * (k0 + 1 - tc))
        step_idx.append(base + k0 + 1)
        step_w.append(w)
    size = nx * ny * (nz + 1)
    if flat_idx:
        part = np.bincount(np.concatenate(flat_idx), np.concatenate(part_w), minlength=size)
        step = np.bincount(np.concatenate(step_idx), np.concatenate(step_w), minlength=size)
        frac = part.reshape(nx, ny, nz + 1) + np.cumsum(step.reshape(nx, ny, nz + 1), axis=2)
        return frac[:, :, :nz]
    return np.zeros((nx, ny, nz))
