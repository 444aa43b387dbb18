"""A real femur for the phantom: a surface mesh placed in the femur segment frame, its cortical shell,
the model error a segmentation leaves, and the bone model a lab hands over (volume + mesh).

The mesh (default ``bone/femur_r_TLEM2.stl`` of the shared data, a whole right femur segmented from
CT, mm) is put into the phantom's femur frame (:mod:`.anatomy`: origin at the knee centre = midpoint of
the epicondyles, z towards the hip centre, x to the subject's right, y anterior) by its own landmarks:

* hip centre: least-squares sphere through the femoral head (its cap near the topmost point, then
  the vertices within 2 mm of the fitted sphere, refined three times);
* long axis: principal axis of all vertices; the distal end is the end with the wider cross-section;
* epicondylar axis: principal direction of the distal 50 mm across the long axis; lateral is the side
  away from the femoral head (the head sits medial to the shaft);
* epicondyles: the most lateral / medial vertices along that axis.

A left leg mirrors x (and reverses the face winding so the normals stay outward); the subject size
scales it. ``T_femur_from_mesh`` maps the file's own coordinates to the femur frame, mirror and scale
included (a similarity, not a rigid transform).

The cortical shell: the inner (cancellous / medullary) surface is the outer one moved inwards along
the vertex normals by the cortical thickness, 1.2 mm at the epiphyses, 5 mm along the diaphysis.

Nothing here calls a stage package: the phantom's truth is its own.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import sparse

__all__ = [
    "FEMUR_MESH_NAME",
    "MeshFemur",
    "default_femur_mesh",
    "load_femur",
    "model_error",
    "vertex_normals",
]

FEMUR_MESH_NAME = "femur_r_TLEM2.stl"
#: Cortical thickness (mm) at the epiphyses and along the diaphysis.
CORTEX_EPIPHYSIS_MM = 1.2
CORTEX_DIAPHYSIS_MM = 5.0


def default_femur_mesh() -> Path | None:
    """Where the shared femur mesh is: ``$FLUO_SHARED_DATA/bone`` when that variable is set (and only
    there), else ``shared/data/bone`` beside the repository (next to the source tree, then the working
    directory); None when absent."""
    env = os.environ.get("FLUO_SHARED_DATA")
    if env:
        p = Path(env) / "bone" / FEMUR_MESH_NAME
        return p if p.is_file() else None
    cands = []
    here = Path(__file__).resolve()
    if len(here.parents) > 5:
        cands.append(here.parents[5] / "shared" / "data" / "bone" / FEMUR_MESH_NAME)
    cands.append(Path.cwd().parent / "shared" / "data" / "bone" / FEMUR_MESH_NAME)
    for c in cands:
        if c.is_file():
            return c
    return None


@dataclass(frozen=True, eq=False)
class MeshFemur:
    """The femur mesh in the femur segment frame of one leg.

    Attributes
    ----------
    path : Path
        Source mesh file.
    sha256 : str
    vertices_mm, inner_vertices_mm : ndarray (V, 3)
        Outer (periosteal) and inner (endosteal) surfaces, femur frame.
    faces : ndarray (F, 3) int
        Outward-oriented, shared by both surfaces.
    T_femur_from_mesh : ndarray (4, 4)
        File coordinates -> femur frame (mirror and scale included).
    femur_length_mm : float
        Knee centre to hip centre.
    epicondyle_lateral_mm, epicondyle_medial_mm : ndarray (3,)
    distal_z_mm : float
        Lowest point of the condyles (femur frame z, negative).
    posterior_y_mm : float
        Most posterior point of the condyles (femur frame y).
    head_radius_mm : float
    """

    path: Path
    sha256: str
    vertices_mm: np.ndarray
    inner_vertices_mm: np.ndarray
    faces: np.ndarray
    T_femur_from_mesh: np.ndarray
    femur_length_mm: float
    epicondyle_lateral_mm: np.ndarray
    epicondyle_medial_mm: np.ndarray
    distal_z_mm: float
    posterior_y_mm: float
    head_radius_mm: float


def _sphere_fit(p: np.ndarray) -> tuple[np.ndarray, float]:
    A = np.column_stack([2 * p, np.ones(len(p))])
    b = (p * p).sum(axis=1)
    x, *_ = np.linalg.lstsq(A, b, rcond=None)
    c = x[:3]
    return c, float(np.sqrt(x[3] + c @ c))


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (V, 3) of an outward-oriented mesh."""
    v = np.asarray(vertices, float)
    fn = np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, faces[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def _adjacency(n: int, faces: np.ndarray) -> sparse.csr_matrix:
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    A = sparse.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    A = ((A + A.T) > 0).astype(float)
    deg = np.asarray(A.sum(axis=1)).ravel()
    return sparse.diags(1.0 / np.maximum(deg, 1)) @ A


def load_femur(path: str | Path, *, side: int, scale: float = 1.0) -> MeshFemur:
    """Read a whole right femur mesh and place it in the femur frame of a ``side`` leg.

    Parameters
    ----------
    path : path
        STL / PLY / OBJ of a whole right femur in mm (read with trimesh).
    side : int
        -1 left (mirrored), +1 right.
    scale : float
        Subject size factor (0.85-1.15).

    Raises
    ------
    ValueError
        The mesh is not closed, or its landmarks cannot be found (message names the file).
    """
    import trimesh

    path = Path(path)
    if side not in (-1, 1):
        raise ValueError(f"side must be -1 or +1, got {side!r}")
    if not 0.85 <= scale <= 1.15:
        raise ValueError(f"femur scale must be within 0.85-1.15, got {scale}")
    m = trimesh.load(str(path), force="mesh", process=True)
    if not m.is_watertight:
        raise ValueError(f"{path}: femur mesh is open (not watertight); the phantom needs a closed surface")
    faces = np.asarray(m.faces, np.int64)
    v = np.asarray(m.vertices, float)
    if m.volume < 0:
        faces = faces[:, ::-1].copy()
    c = v.mean(axis=0)
    _, _, vt = np.linalg.svd(v - c, full_matrices=False)
    ax = vt[0]
    s = (v - c) @ ax
    # the distal end is the wider one (condyles vs head and neck)
    def spread(sel):
        q = v[sel] - c
        q = q - np.outer(q @ ax, ax)
        return float(np.prod(np.ptp(q @ vt[1:].T, axis=0)))

    lo_end = s < s.min() + 40
    hi_end = s > s.max() - 40
    if spread(hi_end) > spread(lo_end):
        ax, s = -ax, -s
    # the head cap: near the topmost point, then the vertices on the fitted sphere (not the trochanter)
    top = v[np.argmax(s)]
    sel = (s > s.max() - 20.0) & (np.linalg.norm(v - top, axis=1) < 30.0)
    hip, r_head = _sphere_fit(v[sel])
    for _ in range(3):
        d = np.linalg.norm(v - hip, axis=1)
        sel = (np.abs(d - r_head) < 2.0) & ((v - hip) @ ax > -0.2 * r_head)
        hip, r_head = _sphere_fit(v[sel])
    if not 15 <= r_head <= 35:
        raise ValueError(f"{path}: femoral head sphere fit gave a radius of {r_head:.1f} mm (expected 15-35)")
    distal = s < s.min() + 50.0
    dq = v[distal] - v[distal].mean(axis=0)
    dq = dq - np.outer(dq @ ax, ax)
    _, _, wt = np.linalg.svd(dq, full_matrices=False)
    ml = wt[0] - (wt[0] @ ax) * ax
    ml /= np.linalg.norm(ml)
    shaft = (s > s.min() + 0.4 * np.ptp(s)) & (s < s.min() + 0.8 * np.ptp(s))
    sc = v[shaft].mean(axis=0)
    off = hip - sc
    off -= (off @ ax) * ax
    if off @ ml > 0:  # the head is medial: make ml point laterally (to the right for a right femur)
        ml = -ml
    xd = (v[distal] - c) @ ml
    p_lat = v[distal][np.argmax(xd)]
    p_med = v[distal][np.argmin(xd)]
    knee = 0.5 * (p_lat + p_med)
    z = hip - knee
    length = float(np.linalg.norm(z))
    z /= length
    x = ml - (ml @ z) * z
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])  # rows: femur axes in file coordinates
    M = np.diag([float(side), 1.0, 1.0])
    A = scale * M @ R
    T = np.eye(4)
    T[:3, :3] = A
    T[:3, 3] = -A @ knee
    verts = v @ A.T + T[:3, 3]
    if side < 0:
        faces = faces[:, ::-1].copy()
    L = length * scale
    zf = verts[:, 2]
    ramp_up = np.clip((zf - 50.0 * scale) / (70.0 * scale), 0, 1)
    ramp_down = np.clip((L - 70.0 * scale - zf) / (50.0 * scale), 0, 1)
    thick = CORTEX_EPIPHYSIS_MM + (CORTEX_DIAPHYSIS_MM - CORTEX_EPIPHYSIS_MM) * np.minimum(ramp_up, ramp_down)
    nrm = vertex_normals(verts, faces)
    inner = verts - nrm * thick[:, None]
    cond = verts[:, 2] < 0.0
    return MeshFemur(
        path=path, sha256=hashlib.sha256(path.read_bytes()).hexdigest(), vertices_mm=verts,
        inner_vertices_mm=inner, faces=faces, T_femur_from_mesh=T, femur_length_mm=L,
        epicondyle_lateral_mm=(A @ (p_lat - knee)), epicondyle_medial_mm=(A @ (p_med - knee)),
        distal_z_mm=float(verts[:, 2].min()), posterior_y_mm=float(verts[cond, 1].min()),
        head_radius_mm=r_head * scale,
    )


def model_error(vertices: np.ndarray, faces: np.ndarray, *, rms_mm: float, rng: np.random.Generator,
                smooth_iterations: int = 4) -> tuple[np.ndarray, float]:
    """The surface a segmentation would hand over: smooth random normal displacements of RMS
    ``rms_mm`` (correlation length a few mm) after a light Laplacian smoothing (the segmentation's
    rounding of sharp ridges).

    Returns
    -------
    vertices : ndarray (V, 3)
    rms_mm : float
        Measured RMS vertex displacement from the input surface.
    """
    v = np.asarray(vertices, float)
    if rms_mm <= 0:
        return v.copy(), 0.0
    W = _adjacency(len(v), faces)
    out = v.copy()
    for _ in range(smooth_iterations):  # Taubin lambda/mu: smooths without shrinking
        out = out + 0.5 * (W @ out - out)
        out = out - 0.53 * (W @ out - out)
    noise = rng.standard_normal(len(v))
    for _ in range(12):
        noise = W @ noise
    smooth_rms = float(np.sqrt(np.mean(np.sum((out - v) ** 2, axis=1))))
    need = max(rms_mm ** 2 - smooth_rms ** 2, (0.5 * rms_mm) ** 2)
    noise *= np.sqrt(need) / max(float(np.sqrt(np.mean(noise ** 2))), 1e-12)
    out = out + vertex_normals(out, faces) * noise[:, None]
    return out, float(np.sqrt(np.mean(np.sum((out - v) ** 2, axis=1))))
