"""Analytic shapes of the phantom leg: femur, tibia, fibula, patella, soft tissue, marker beads.

Every shape is a convex primitive (ellipsoid, finite elliptic cylinder or cuboid) fixed in a body
segment's frame. The X-ray renderer (:mod:`.xray`) intersects rays with these primitives exactly;
the bone model writer (:mod:`.bone`) samples the same femur primitives on a voxel grid. The images
are therefore formed from the analytic geometry, never from the NIfTI the registration will use.

Segment frames (all millimetres, axes RAS when the subject stands in the neutral pose):

* ``femur``: origin at the knee centre (midpoint of the bone epicondyles), x to the subject's right,
  y anterior, z along the femoral shaft towards the hip; the hip centre is at ``(0, 0, femur_length)``.
  The bone frame of the NIfTI (RAS, origin at the volume centre) is this frame shifted by a constant
  offset (see :mod:`.bone`).
* ``tibia``: coincides with ``femur`` at zero knee flexion; the knee flexes about the axis through
  the condyle centres (:attr:`LegAnatomy.flexion_centre`).
* ``patella``: coincides with ``femur`` at zero flexion and rotates about the same axis by a fraction
  of the knee flexion.

Left and right legs are mirror images: ``side = -1`` for left (lateral is -x), ``+1`` for right.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = [
    "MU_PER_MM",
    "LegAnatomy",
    "Primitive",
    "build_leg",
    "inside",
]

#: Linear attenuation coefficients (1/mm) at an effective energy near 60 keV. Soft tissue is water-like;
#: bone values are *excess* over soft tissue because bone always lies inside soft tissue.
MU_PER_MM = {
    "soft": 0.020,
    "cortical": 0.048,  # cortical bone minus soft tissue (cortical ~0.068 /mm)
    "cancellous": 0.014,  # cancellous bone / marrow minus soft tissue
    "marker": 0.60,  # radio-opaque marker bead (metal)
    "pmma": 0.022,  # calibration box walls
}


@dataclass(frozen=True)
class Primitive:
    """A convex analytic solid in a segment frame.

    Attributes
    ----------
    kind : str
        ``"ellipsoid"`` (semi-axes ``semi``), ``"cylinder"`` (elliptic cross-section with semi-axes
        ``semi[0], semi[1]``, local z from ``-semi[2]`` to ``+semi[2]``) or ``"cuboid"`` (half sizes).
    segment : str
        The segment frame it is fixed in (``femur``, ``tibia``, ``patella``, ``box``, ...).
    tissue : str
        ``soft``, ``bone`` (outer surface), ``inner`` (cancellous / marrow core of a bone), ``marker``,
        ``pmma``, ``pmma_inner`` (hollow of the box).
    group : str
        Union group: the path length of a ray is computed for the union of the primitives of one group.
    center_mm : ndarray, shape (3,)
        Centre in the segment frame.
    R : ndarray, shape (3, 3)
        Columns are the local axes expressed in the segment frame.
    semi_mm : ndarray, shape (3,)
    """

    kind: str
    segment: str
    tissue: str
    group: str
    center_mm: np.ndarray
    semi_mm: np.ndarray
    R: np.ndarray = field(default_factory=lambda: np.eye(3))

    def __post_init__(self) -> None:
        if self.kind not in ("ellipsoid", "cylinder", "cuboid"):
            raise ValueError(f"kind must be ellipsoid, cylinder or cuboid, got {self.kind!r}")
        object.__setattr__(self, "center_mm", np.asarray(self.center_mm, float).reshape(3))
        object.__setattr__(self, "semi_mm", np.asarray(self.semi_mm, float).reshape(3))
        object.__setattr__(self, "R", np.asarray(self.R, float).reshape(3, 3))

    @property
    def bounding_radius_mm(self) -> float:
        if self.kind == "ellipsoid":
            return float(self.semi_mm.max())
        if self.kind == "cylinder":
            return float(np.hypot(self.semi_mm[:2].max(), self.semi_mm[2]))
        return float(np.linalg.norm(self.semi_mm))


def inside(prim: Primitive, points_seg_mm: np.ndarray) -> np.ndarray:
    """Boolean (N,) mask of points (N, 3) in the segment frame lying inside ``prim``."""
    q = (np.asarray(points_seg_mm, float) - prim.center_mm) @ prim.R / prim.semi_mm
    if prim.kind == "ellipsoid":
        return np.einsum("ij,ij->i", q, q) <= 1.0
    if prim.kind == "cylinder":
        return (q[:, 0] ** 2 + q[:, 1] ** 2 <= 1.0) & (np.abs(q[:, 2]) <= 1.0)
    return np.all(np.abs(q) <= 1.0, axis=1)


def _rx(deg: float) -> np.ndarray:
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], float)


@dataclass(frozen=True)
class LegAnatomy:
    """One leg's shapes and the landmarks markers are placed on.

    Attributes
    ----------
    side : int
        -1 left, +1 right (sign of the lateral direction along x).
    femur_length_mm, tibia_length_mm : float
        Hip centre to knee centre; knee centre to ankle centre.
    primitives : list[Primitive]
    flexion_centre_mm : ndarray, shape (3,)
        Point of the knee flexion axis (parallel to x) in the femur frame.
    epicondyle_lateral_mm, epicondyle_medial_mm : ndarray, shape (3,)
        Most lateral / medial bone points of the epicondyles (femur frame).
    distal_cut_mm : float
        The segmented femur model (NIfTI) covers the femur up to this height above the knee centre.
    thigh_halfwidth_mm(z), thigh_front_mm(z) : callables
        Skin distance from the shaft axis laterally / anteriorly at height ``z`` (femur frame).
    """

    side: int
    femur_length_mm: float
    tibia_length_mm: float
    primitives: list[Primitive]
    flexion_centre_mm: np.ndarray
    epicondyle_lateral_mm: np.ndarray
    epicondyle_medial_mm: np.ndarray
    distal_cut_mm: float
    thigh_center_mm: np.ndarray
    thigh_semi_mm: np.ndarray
    shank_center_mm: np.ndarray
    shank_semi_mm: np.ndarray
    knee_soft_center_mm: np.ndarray
    knee_soft_semi_mm: np.ndarray
    femur_mesh: Any = None  # femur.MeshFemur when the femur is a real mesh (then no femur primitives)
    group_prefix: str = ""
    thigh_rotation: np.ndarray = field(default_factory=lambda: np.eye(3))

    def thigh_skin_mm(self, z: float, direction: np.ndarray) -> float:
        """Distance from the femur axis point ``(0, 0, z)`` to the thigh's skin along ``direction``."""
        return self.skin_offset_mm(self.thigh_center_mm, self.thigh_semi_mm, z, direction, self.thigh_rotation)

    @property
    def femur_source(self) -> str:
        return "mesh" if self.femur_mesh is not None else "procedural"

    def femur_solids(self) -> list:
        """The mesh femur as render solids (outer bone, inner cancellous core); empty if procedural."""
        from fluo_mocap_bringup.phantom.meshray import MeshSolid

        m = self.femur_mesh
        if m is None:
            return []
        gp = self.group_prefix
        return [MeshSolid("femur", "bone", gp + "femur", m.vertices_mm, m.faces),
                MeshSolid("femur", "inner", gp + "femur_inner", m.inner_vertices_mm, m.faces)]

    def femur_primitives(self, *, tissue: str | None = None) -> list[Primitive]:
        return [p for p in self.primitives if p.segment == "femur" and p.group.startswith("femur")
                and (tissue is None or p.tissue == tissue)]

    def skin_offset_mm(self, center: np.ndarray, semi: np.ndarray, z: float, direction: np.ndarray,
                       R: np.ndarray | None = None) -> float:
        """Distance from ``(0, 0, z)`` to the surface of the soft-tissue ellipsoid (axes ``R``, columns
        in the segment frame; identity by default) along ``direction`` (a unit vector perpendicular to z)."""
        # point p = (0,0,z) + s*d on ellipsoid: |R^T (p - c) / semi| = 1, solve for s > 0.
        Rm = np.eye(3) if R is None else np.asarray(R, float)
        o = (Rm.T @ (np.array([0.0, 0.0, z]) - center)) / semi
        d = (Rm.T @ np.asarray(direction, float)) / semi
        a, b, c = d @ d, 2 * o @ d, o @ o - 1.0
        return float((-b + np.sqrt(max(b * b - 4 * a * c, 0.0))) / (2 * a))


def build_leg(*, side: int, scale: float = 1.0, group_prefix: str = "", femur_mesh: Any = None,
              thigh_tilt_deg: float = 0.0) -> LegAnatomy:
    """The analytic leg of a male adult (distal femur about 85 mm wide), scaled by ``scale``.

    Parameters
    ----------
    side : int
        -1 for the left leg, +1 for the right leg.
    scale : float
        Isotropic subject size factor (about 0.9-1.1).
    group_prefix : str
        Prefix of the union groups (``""`` for the target leg, ``"contra_"`` for the other leg), so
        the two legs' bones are kept apart (the femur mask is the target femur only).
    femur_mesh : femur.MeshFemur, optional
        A real femur (already mirrored and scaled for this leg): it replaces the femur primitives and
        gives the femur length, the epicondyles and the flexion axis (through the centre of the
        posterior condyles, 20 mm x scale above their lowest and in front of their most posterior
        point).
    thigh_tilt_deg : float
        The thigh's soft tissue tilted forwards by this angle about the medial-lateral axis through a
        point 60 mm above the knee centre: its anterior skin slopes away from the femoral shaft going up,
        as the conical thigh of a real subject does (0 = the symmetric ellipsoid).

    Notes
    -----
    The femur is a union of seven primitives: two condyle ellipsoids, two epicondyle bumps, a
    metaphysis and a trochlea ellipsoid, and a shaft cylinder reaching the hip; its cancellous core
    is the union of the same ellipsoids shrunk by 20 % plus a marrow cylinder. Dimensions follow
    typical adult values (epicondylar width 85 mm, condyle AP depth 60 mm, shaft diameter 27 mm).
    """
    if side not in (-1, 1):
        raise ValueError(f"side must be -1 (left) or +1 (right), got {side!r}")
    s = float(scale)
    lat = float(side)
    gp = group_prefix
    Lf = 430.0 * s
    Lt = 400.0 * s
    P: list[Primitive] = []

    def add(kind, seg, tissue, group, c, semi, R=None):
        P.append(Primitive(kind, seg, tissue, gp + group, np.asarray(c, float) * s,
                           np.asarray(semi, float) * s, np.eye(3) if R is None else R))

    # --- femur (frame origin at the knee centre) ---
    fem_outer = [
        ("ellipsoid", (lat * 21.0, -9.0, -5.0), (17.0, 27.0, 23.0)),   # lateral condyle
        ("ellipsoid", (-lat * 21.0, -10.0, -6.0), (18.0, 28.0, 23.0)),  # medial condyle
        ("ellipsoid", (lat * 33.0, -3.0, 2.0), (9.0, 13.0, 13.0)),    # lateral epicondyle
        ("ellipsoid", (-lat * 34.0, -4.0, 3.0), (9.5, 13.0, 13.0)),   # medial epicondyle
        ("ellipsoid", (0.0, -2.0, 26.0), (34.0, 24.0, 38.0)),         # metaphysis
        ("ellipsoid", (0.0, 10.0, 4.0), (24.0, 17.0, 24.0)),          # trochlea / anterior condyles
    ]
    if femur_mesh is not None:
        Lf = float(femur_mesh.femur_length_mm)
    else:
        for kind, c, semi in fem_outer:
            add(kind, "femur", "bone", "femur", c, semi)
            add(kind, "femur", "inner", "femur_inner", c, np.asarray(semi) * 0.8)
        shaft_top = Lf / s  # hip height in unscaled units
        add("cylinder", "femur", "bone", "femur", (0.0, 2.0, (45.0 + shaft_top) / 2),
            (13.5, 13.0, (shaft_top - 45.0) / 2))
        add("cylinder", "femur", "inner", "femur_inner", (0.0, 2.0, (75.0 + shaft_top - 40) / 2),
            (8.0, 7.5, (shaft_top - 40 - 75.0) / 2))
    # --- tibia and fibula (frame coincides with femur at zero flexion) ---
    add("ellipsoid", "tibia", "bone", "tibia", (0.0, -4.0, -41.0), (38.0, 26.0, 11.0))       # plateau
    add("ellipsoid", "tibia", "bone", "tibia", (0.0, 2.0, -62.0), (27.0, 21.0, 26.0))        # proximal metaphysis
    add("cylinder", "tibia", "bone", "tibia", (0.0, 2.0, -(60.0 + Lt / s) / 2), (12.0, 13.0, (Lt / s - 60) / 2))
    add("cylinder", "tibia", "inner", "tibia_inner", (0.0, 2.0, -(90.0 + Lt / s - 30) / 2),
        (7.0, 7.5, (Lt / s - 120) / 2))
    add("ellipsoid", "tibia", "inner", "tibia_inner", (0.0, -4.0, -43.0), (30.0, 20.0, 8.0))
    add("cylinder", "tibia", "bone", "fibula", (lat * 30.0, -14.0, -(55.0 + Lt / s) / 2), (6.5, 6.5, (Lt / s - 55) / 2))
    add("ellipsoid", "tibia", "bone", "fibula", (lat * 31.0, -15.0, -60.0), (10.0, 10.0, 12.0))
    # --- patella ---
    add("ellipsoid", "patella", "bone", "patella", (0.0, 38.0, 22.0), (21.0, 10.0, 23.0))
    add("ellipsoid", "patella", "inner", "patella_inner", (0.0, 38.0, 22.0), (16.0, 6.5, 18.0))
    # --- soft tissue ---
    thigh_c, thigh_s = np.array([-lat * 8.0, -6.0, 235.0]), np.array([72.0, 80.0, 300.0])
    knee_c, knee_s = np.array([0.0, 2.0, 0.0]), np.array([52.0, 54.0, 85.0])
    shank_c, shank_s = np.array([-lat * 4.0, -18.0, -165.0]), np.array([50.0, 55.0, 245.0])
    thigh_R = _rx(-thigh_tilt_deg)  # local z leans anteriorly going up
    pivot = np.array([0.0, 0.0, 60.0])
    thigh_c = pivot + thigh_R @ (thigh_c - pivot)
    add("ellipsoid", "femur", "soft", "soft", thigh_c, thigh_s, thigh_R)
    add("ellipsoid", "femur", "soft", "soft", knee_c, knee_s)
    add("ellipsoid", "tibia", "soft", "soft", shank_c, shank_s)
    epi_lat = np.array([lat * 42.0, -3.0, 2.0]) * s
    epi_med = np.array([-lat * 43.5, -4.0, 3.0]) * s
    flex = np.array([0.0, -9.5, -5.5]) * s
    if femur_mesh is not None:
        epi_lat = np.asarray(femur_mesh.epicondyle_lateral_mm, float)
        epi_med = np.asarray(femur_mesh.epicondyle_medial_mm, float)
        flex = np.array([0.0, femur_mesh.posterior_y_mm + 20.0 * s, femur_mesh.distal_z_mm + 20.0 * s])
    return LegAnatomy(
        side=side, femur_length_mm=Lf, tibia_length_mm=Lt, primitives=P,
        flexion_centre_mm=flex, femur_mesh=femur_mesh, group_prefix=gp, thigh_rotation=thigh_R,
        epicondyle_lateral_mm=epi_lat, epicondyle_medial_mm=epi_med, distal_cut_mm=150.0 * s,
        thigh_center_mm=thigh_c * s, thigh_semi_mm=thigh_s * s,
        shank_center_mm=shank_c * s, shank_semi_mm=shank_s * s,
        knee_soft_center_mm=knee_c * s, knee_soft_semi_mm=knee_s * s,
    )


def patella_rotation(knee_flexion_deg: float) -> np.ndarray:
    """Rotation of the patella frame in the femur frame: it follows the trochlea, turning about the
    flexion axis by 70 % of the knee flexion."""
    return _rx(-0.7 * knee_flexion_deg)
