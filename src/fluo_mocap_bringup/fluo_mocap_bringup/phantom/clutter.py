"""Clutter of a real session: cables hanging through the lab and EMG leads taped on the thigh.

A cable is a polyline of thin cylinders (each cylinder's local z along its piece, slightly
overlapping its neighbours at inner joints) with a sphere of the same radius at every vertex, so
bends and ends are rounded and leave no gaps. All primitives of one cable share one union group,
so :func:`.xray.render_paths` counts their overlaps once; every cable has its own group
(``cable_lab0``, ``cable_lab1``, ``cable_lead0``, ...; never ``marker*`` / ``femur*``). The tissue is
``"cable"`` (:data:`.xray.TISSUE_MU`, 0.20 /mm).

Frames: lab cables are fixed in the ``lab`` segment, which is the MoCap frame (mm, z up, x to the
subject's right, the subject walks towards +y on the treadmill); the lateral view's beam runs along
x through the aim point. Thigh leads are fixed in the ``femur`` segment (origin at the knee centre,
z up the shaft, x to the subject's right, y anterior) and move with the thigh.
"""

from __future__ import annotations

import numpy as np

from fluo_mocap_bringup.phantom.anatomy import Primitive

__all__ = ["cable_primitives", "lab_cables", "thigh_leads"]


def _frame_along(z: np.ndarray) -> np.ndarray:
    """Rotation (3, 3) whose third column is the unit vector ``z``."""
    a = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = a - (a @ z) * z
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def cable_primitives(points_mm: np.ndarray, *, radius_mm: float, segment: str, group: str,
                     tissue: str = "cable", overlap_frac: float = 0.25) -> list[Primitive]:
    """A polyline cable as a chain of cylinders with a sphere at every vertex.

    Parameters
    ----------
    points_mm : ndarray (P, 3)
        Polyline vertices in the ``segment`` frame (mm), ``P >= 2``; repeated vertices are skipped.
    radius_mm : float
        Cable radius (mm).
    segment, group, tissue : str
        Segment frame, union group (one per cable) and tissue label of every primitive.
    overlap_frac : float
        Each cylinder reaches ``overlap_frac * radius_mm`` past every inner joint (into the joint
        sphere), so neighbours overlap.

    Returns
    -------
    list[Primitive]
        ``P - 1`` cylinders (semi-axes ``(r, r, half length)``) followed by ``P`` spheres.
    """
    p = np.asarray(points_mm, float).reshape(-1, 3)
    r = float(radius_mm)
    if r <= 0:
        raise ValueError(f"radius_mm must be > 0, got {radius_mm!r}")
    if group.startswith(("marker", "femur")):
        raise ValueError(f"a cable group must not start with 'marker' or 'femur', got {group!r}")
    keep = np.r_[True, np.linalg.norm(np.diff(p, axis=0), axis=1) > 1e-9]
    p = p[keep]
    if len(p) < 2:
        raise ValueError("a cable needs at least two distinct points")
    ext = overlap_frac * r
    out: list[Primitive] = []
    n = len(p) - 1
    for i in range(n):
        d = p[i + 1] - p[i]
        L = float(np.linalg.norm(d))
        z = d / L
        e0 = ext if i > 0 else 0.0
        e1 = ext if i < n - 1 else 0.0
        a, b = p[i] - e0 * z, p[i + 1] + e1 * z
        out.append(Primitive("cylinder", segment, tissue, group, (a + b) / 2, [r, r, (L + e0 + e1) / 2],
                             _frame_along(z)))
    out.extend(Primitive("ellipsoid", segment, tissue, group, q, [r, r, r]) for q in p)
    return out


def _resample(curve: np.ndarray, piece_mm: float) -> np.ndarray:
    """Vertices (P, 3) at about equal arc length ``piece_mm`` along a dense curve (M, 3)."""
    seg = np.linalg.norm(np.diff(curve, axis=0), axis=1)
    s = np.r_[0.0, np.cumsum(seg)]
    n = max(int(np.ceil(s[-1] / piece_mm)), 1)
    t = np.linspace(0.0, s[-1], n + 1)
    return np.column_stack([np.interp(t, s, curve[:, k]) for k in range(3)])


def _quadratic_through(A: np.ndarray, C: np.ndarray, B: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Parabola through ``A`` (s=0), ``C`` (s=1/2), ``B`` (s=1); shape (len(s), 3)."""
    s = s[:, None]
    return (1 - s) * (1 - 2 * s) * A + 4 * s * (1 - s) * C + s * (2 * s - 1) * B


def _wiggle(rng: np.random.Generator, s: np.ndarray, amp_mm: float, axes: np.ndarray) -> np.ndarray:
    """Smooth random perturbation (len(s), 3) vanishing at both ends: ``sum_k a_k sin(k pi s)``
    (k = 1..3) along each row of ``axes`` (unit vectors), amplitudes ~N(0, amp / k)."""
    out = np.zeros((len(s), 3))
    for ax in np.atleast_2d(axes):
        for k in (1, 2, 3):
            out += rng.normal(0.0, amp_mm / k) * np.sin(k * np.pi * s)[:, None] * ax
    return out


def lab_cables(rng: np.random.Generator, *, aim_mocap_mm: np.ndarray, leg_side: int, n: int = 2,
               radius_mm: tuple[float, float] = (0.8, 1.6), piece_mm: float = 30.0,
               source_distance_mm: float = 1100.0, group_prefix: str = "cable_lab") -> list[Primitive]:
    """Cables hanging in the lab through the lateral view's field of view (segment ``lab``).

    Each cable sags through a random point of the central field (within 110 mm of the beam axis
    across it and -120..+80 mm vertically at the aim point's depth, scaled with the distance from
    the source elsewhere) on a parabola between two supports outside
    the view: either a loop (both ends 220-420 mm above the aim point, on opposite sides in y) or a
    drop (from 250-450 mm above to 250-450 mm below, bowing sideways), plus a smooth random wiggle.
    Along the beam it hangs, for 70 % of the cables, 140-230 mm from the aim point on the detector
    (lateral) side, clear of the target leg; otherwise 380-650 mm on the source (medial) side,
    beyond the contralateral leg (magnified and blurred by the geometry).

    Parameters
    ----------
    rng : numpy.random.Generator
    aim_mocap_mm : ndarray (3,)
        Aim point of the view (the knee region, z about 500 mm), MoCap frame.
    leg_side : int
        -1 left, +1 right target leg: the lateral beam runs along ``leg_side * x`` towards the
        detector.
    n : int
        Number of cables.
    radius_mm : (float, float)
        Range of the uniform random cable radius (mm).
    piece_mm : float
        Length of the cylinder pieces (mm).
    source_distance_mm : float
        Source to aim point (mm), to keep the crossing inside the diverging beam.
    group_prefix : str
        Groups are ``f"{group_prefix}{i}"``.

    Returns
    -------
    list[Primitive]
        All pieces of all cables, segment ``"lab"``, tissue ``"cable"``.
    """
    if leg_side not in (-1, 1):
        raise ValueError(f"leg_side must be -1 or +1, got {leg_side!r}")
    aim = np.asarray(aim_mocap_mm, float).reshape(3)
    ex, ey, _ = np.eye(3)
    s = np.linspace(0.0, 1.0, 241)
    out: list[Primitive] = []
    for i in range(n):
        if rng.random() < 0.7:
            depth = leg_side * rng.uniform(140.0, 230.0)
        else:
            depth = -leg_side * rng.uniform(380.0, 650.0)
        k = (source_distance_mm + leg_side * depth) / source_distance_mm  # the view narrows towards the source
        C = aim + np.array([depth, k * rng.uniform(-110.0, 110.0), k * rng.uniform(-120.0, 80.0)])
        if rng.random() < 0.5:  # loop: both supports above the view
            sgn = rng.choice([-1.0, 1.0])
            A = aim + np.array([depth + rng.uniform(-30, 30), sgn * rng.uniform(150, 330), rng.uniform(220, 420)])
            B = aim + np.array([depth + rng.uniform(-30, 30), -sgn * rng.uniform(150, 330), rng.uniform(220, 420)])
        else:  # drop: from above the view to below it
            A = aim + np.array([depth + rng.uniform(-30, 30), rng.uniform(-150, 150), rng.uniform(250, 450)])
            B = aim + np.array([depth + rng.uniform(-30, 30), rng.uniform(-250, 250), -rng.uniform(250, 450)])
            B[2] = max(B[2], 30.0)  # not through the treadmill belt
        curve = _quadratic_through(A, C, B, s) + _wiggle(rng, s, 12.0, np.stack([ex, ey]))
        pts = _resample(curve, piece_mm)
        out += cable_primitives(pts, radius_mm=rng.uniform(*radius_mm), segment="lab",
                                group=f"{group_prefix}{i}")
    return out


def thigh_leads(rng: np.random.Generator, *, side: int, femur_length_mm: float, skin_lateral_mm: float,
                skin_anterior_mm: float, n: int | None = None, radius_mm: tuple[float, float] = (0.6, 0.9),
                distal_skin_scale: float = 0.88, piece_mm: float = 20.0,
                group_prefix: str = "cable_lead") -> list[Primitive]:
    """EMG electrode leads taped on the thigh skin, running down towards the knee and leaving it.

    Each lead starts at an electrode at 40-60 % of the femur length above the knee centre, at an
    angle of -20..100 deg around the thigh from anterior towards lateral (rectus femoris to vastus
    lateralis / biceps femoris sites). It is taped along the skin down to 18-32 % of the femur
    length, drifting by up to 12 deg around the thigh, then peels off the skin and runs away outward
    (40-100 mm) and downward (120-220 mm) on a smooth curve, past the knee.

    Parameters
    ----------
    rng : numpy.random.Generator
    side : int
        -1 left, +1 right leg (lateral is ``side * x``).
    femur_length_mm : float
        Knee centre to hip centre (mm).
    skin_lateral_mm, skin_anterior_mm : float
        Skin distance from the shaft axis laterally and anteriorly at the electrode height (mm); the
        cross-section is taken as an ellipse with these semi-axes (the posterior one equal to the
        anterior one), shrinking linearly to ``distal_skin_scale`` of them where the lead leaves.
    n : int or None
        Number of leads; ``None``: one or two at random.
    radius_mm : (float, float)
        Range of the uniform random lead radius (mm).
    piece_mm : float
        Length of the cylinder pieces (mm).
    group_prefix : str
        Groups are ``f"{group_prefix}{i}"``.

    Returns
    -------
    list[Primitive]
        All pieces of all leads, segment ``"femur"``, tissue ``"cable"``.
    """
    if side not in (-1, 1):
        raise ValueError(f"side must be -1 or +1, got {side!r}")
    if n is None:
        n = int(rng.integers(1, 3))
    Lf = float(femur_length_mm)
    a_lat, b_ant = float(skin_lateral_mm), float(skin_anterior_mm)
    out: list[Primitive] = []
    phis: list[float] = []
    for i in range(n):
        for _ in range(20):  # keep two leads at least 25 deg apart
            phi0 = np.radians(rng.uniform(-20.0, 100.0))
            if all(abs(phi0 - q) > np.radians(25.0) for q in phis):
                break
        phis.append(phi0)
        phi1 = phi0 + np.radians(rng.uniform(-12.0, 12.0))
        z0 = rng.uniform(0.40, 0.60) * Lf
        z1 = rng.uniform(0.18, 0.32) * Lf
        r = rng.uniform(*radius_mm)
        t = np.linspace(0.0, 1.0, max(int(np.ceil((z0 - z1) / 5.0)), 2) + 1)
        z = z0 + (z1 - z0) * t
        phi = phi0 + (phi1 - phi0) * t
        k = 1.0 + (distal_skin_scale - 1.0) * t
        rho = k / np.sqrt((np.sin(phi) / a_lat) ** 2 + (np.cos(phi) / b_ant) ** 2) + r + 0.3  # on tape
        taped = np.column_stack([side * rho * np.sin(phi), rho * np.cos(phi), z])
        # leaving: quadratic Bezier, tangent-continuous with the taped part
        P0 = taped[-1]
        tan = taped[-1] - taped[-2]
        tan /= np.linalg.norm(tan)
        radial = np.array([side * np.sin(phi1), np.cos(phi1), 0.0])
        around = np.array([side * np.cos(phi1), -np.sin(phi1), 0.0])
        P1 = P0 + rng.uniform(30.0, 60.0) * tan
        P2 = (P0 + rng.uniform(40.0, 100.0) * radial - rng.uniform(120.0, 220.0) * np.array([0.0, 0.0, 1.0])
              + rng.uniform(-60.0, 60.0) * around)
        u = np.linspace(0.0, 1.0, 81)[1:, None]
        free = (1 - u) ** 2 * P0 + 2 * u * (1 - u) * P1 + u * u * P2
        pts = _resample(np.vstack([taped, free]), piece_mm)
        out += cable_primitives(pts, radius_mm=r, segment="femur", group=f"{group_prefix}{i}")
    return out
