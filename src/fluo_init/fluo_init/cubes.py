"""Anatomical reference cubes of the femur, in the bone frame and in the MoCap frame (thesis 2.2.4).

The initial femur pose rests on two cubes that describe the same anatomical frame twice: once from
the segmented bone volume (frame ``bone``, RAS, origin at the volume centre) and once from skin
markers (frame ``mocap``). Their rigid alignment (:mod:`fluo_init.pose`) gives ``T_bone_from_mocap``.

One construction for both cubes
-------------------------------
Given a medial point ``m``, a lateral point ``l`` (epicondyles) and a proximal ("shaft") direction
``h``::

    u = (l - m) / |l - m|                       epicondylar axis, medial -> lateral
    v = (h - (h.u) u) / |h - (h.u) u|           shaft direction made orthogonal to u
    w = -u x v
    U, V, W = L u, L v, L w                     L = the bone's epicondylar width |p2 - p1|
    vertices = a + i U + j V + k W,   i, j, k in {0, 1}

with the anchor ``a`` = the **midpoint of the two epicondyles** for both cubes (``anchor="midpoint"``,
the default). The thesis anchors the bone cube at the medial point ``p1`` but the (rescaled) MoCap cube
at the midpoint of ``q1`` and ``q2``; that mismatch alone moves the estimated bone by ``L / 2`` along the
epicondylar axis, which is the X-ray beam direction in a lateral view, i.e. a pure depth offset of
35-45 mm for an adult femur. The thesis' mixed anchors are kept as ``construction="thesis"`` (see
:func:`cube_anchors`) only to measure that effect. The midpoint is chosen (rather than the medial
point for both) because the skin sits outside both epicondyles by similar amounts, so the skin-marker
midpoint is an unbiased estimate of the bone midpoint while ``q1`` itself is not an estimate of ``p1``.

``(u, v, w)`` with ``w = -u x v`` is a left-handed triple; that is harmless because both cubes use it,
so the least-squares fit between them is still a proper rotation.

Medial and lateral in RAS
-------------------------
``x`` points to the patient's right. For a **right** femur the medial epicondyle is the one with the
*smaller* x (towards the midline), for a **left** femur it is the one with the *larger* x. The thesis
text ("smallest x = medial") is the right-leg case; :func:`epicondyles_from_points` takes the leg and
handles both explicitly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fluo_common.frames import BONE, MOCAP

__all__ = [
    "ANCHORS",
    "CONSTRUCTIONS",
    "DISTAL_MM",
    "LEGS",
    "SHAFT_METHODS",
    "MissingMarkersError",
    "ReferenceCube",
    "bone_cube",
    "build_cube",
    "cube_anchors",
    "epicondyles_from_points",
    "mocap_cube",
    "mocap_shaft_direction",
    "required_markers",
]

LEGS = ("left", "right")
#: MoCap shaft definitions (thesis 2.2.4): THAD -> THAP, or perpendicular to the epicondylar axis
#: through THI.
SHAFT_METHODS = ("AD_AP", "THI")
#: Where a cube's vertex (0, 0, 0) sits.
ANCHORS = ("midpoint", "medial")
#: ``midpoint``: both cubes anchored at the epicondyle midpoint (ours); ``thesis``: bone cube at p1,
#: MoCap cube at the midpoint of q1 and q2 (the thesis as written, kept to measure its depth offset).
CONSTRUCTIONS = ("midpoint", "thesis")

#: Points this close to the y band's edge count as inside it (see epicondyles_from_points).
_EDGE_TOL_MM = 1e-4
#: Unit-cube corner coefficients (i, j, k) in a fixed order shared by both cubes.
_CORNERS = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], dtype=float)


class MissingMarkersError(ValueError):
    """Markers needed for a MoCap cube are absent (occluded) or not finite.

    Attributes
    ----------
    labels : tuple[str, ...]
        The missing labels, in the order they are needed.
    """

    def __init__(self, labels: list[str] | tuple[str, ...]):
        self.labels = tuple(labels)
        super().__init__(f"missing markers: {', '.join(self.labels)}")


@dataclass(frozen=True)
class ReferenceCube:
    """An anatomical cube: anchor, unit axes and side length in one frame.

    Attributes
    ----------
    anchor_mm : ndarray, shape (3,)
        Vertex (0, 0, 0).
    axes : ndarray, shape (3, 3)
        Rows ``u`` (medial -> lateral), ``v`` (proximal, orthogonal to u), ``w = -u x v``.
    length_mm : float
        Side length L.
    frame : str
        Frame of the coordinates (``bone`` or ``mocap``).
    medial_mm, lateral_mm : ndarray, shape (3,)
        The epicondyle points the cube was built from.
    """

    anchor_mm: np.ndarray
    axes: np.ndarray
    length_mm: float
    frame: str
    medial_mm: np.ndarray
    lateral_mm: np.ndarray

    @property
    def epicondyle_midpoint_mm(self) -> np.ndarray:
        """Midpoint of the two epicondyles, shape (3,): the knee point the depth-bias correction is
        measured at (:mod:`fluo_init.bias`)."""
        return (np.asarray(self.medial_mm, float) + np.asarray(self.lateral_mm, float)) / 2.0

    @property
    def u(self) -> np.ndarray:
        return self.axes[0]

    @property
    def v(self) -> np.ndarray:
        return self.axes[1]

    @property
    def w(self) -> np.ndarray:
        return self.axes[2]

    @property
    def midpoint_mm(self) -> np.ndarray:
        return 0.5 * (self.medial_mm + self.lateral_mm)

    def vertices(self) -> np.ndarray:
        """The eight vertices ``a + i U + j V + k W``, shape (8, 3), in the fixed corner order."""
        return self.anchor_mm + self.length_mm * (_CORNERS @ self.axes)


def _unit(v: np.ndarray, what: str) -> np.ndarray:
    n = float(np.linalg.norm(v))
    if not np.isfinite(n) or n < 1e-9:
        raise ValueError(f"{what} has zero or non-finite length")
    return v / n


def build_cube(
    medial_mm: np.ndarray,
    lateral_mm: np.ndarray,
    shaft_direction: np.ndarray,
    *,
    frame: str,
    length_mm: float | None = None,
    anchor: str = "midpoint",
) -> ReferenceCube:
    """The one cube construction used for both cubes (module docstring, thesis 2.2.4).

    Parameters
    ----------
    medial_mm, lateral_mm : ndarray, shape (3,)
        Medial (p1 / q1) and lateral (p2 / q2) epicondyle points.
    shaft_direction : ndarray, shape (3,)
        Proximal direction ``h`` (need not be unit nor orthogonal to the epicondylar axis).
    frame : str
        Frame the points are in.
    length_mm : float, optional
        Side length L; defaults to ``|lateral - medial|`` (the bone cube). The MoCap cube passes
        the bone cube's L (the thesis' rescaling: skin markers sit wider apart than the bone).
    anchor : {"midpoint", "medial"}
        Vertex (0, 0, 0) at the epicondyle midpoint or at the medial point.

    Returns
    -------
    ReferenceCube

    Raises
    ------
    ValueError
        Coincident epicondyles, a shaft direction parallel to the epicondylar axis, a bad anchor.

    Notes
    -----
    ``u = (l - m)/|l - m|``, ``v = (h - (h.u)u)/|...|``, ``w = -u x v``, vertices
    ``a + L (i u + j v + k w)``.
    """
    m = np.asarray(medial_mm, float).reshape(3)
    lat = np.asarray(lateral_mm, float).reshape(3)
    h = np.asarray(shaft_direction, float).reshape(3)
    if anchor not in ANCHORS:
        raise ValueError(f"anchor must be one of {', '.join(ANCHORS)}; got {anchor!r}")
    if not (np.all(np.isfinite(m)) and np.all(np.isfinite(lat)) and np.all(np.isfinite(h))):
        raise ValueError("cube inputs contain NaN/inf")
    u = _unit(lat - m, "epicondylar axis (lateral - medial)")
    h = _unit(h, "shaft direction")
    if abs(float(h @ u)) > np.cos(np.radians(5.0)):
        raise ValueError(
            f"shaft direction is within 5 deg of the epicondylar axis (cos = {float(h @ u):.3f}); "
            "the cube is undefined"
        )
    v = _unit(h - (h @ u) * u, "shaft direction orthogonal to the epicondylar axis")
    w = -np.cross(u, v)
    L = float(np.linalg.norm(lat - m)) if length_mm is None else float(length_mm)
    if not np.isfinite(L) or L <= 0:
        raise ValueError(f"length_mm must be positive, got {length_mm!r}")
    a = 0.5 * (m + lat) if anchor == "midpoint" else m
    return ReferenceCube(a, np.stack([u, v, w]), L, frame, m, lat)


def cube_anchors(construction: str) -> tuple[str, str]:
    """``(bone_anchor, mocap_anchor)`` of a construction (see :data:`CONSTRUCTIONS`)."""
    if construction == "midpoint":
        return "midpoint", "midpoint"
    if construction == "thesis":
        return "medial", "midpoint"
    raise ValueError(f"construction must be one of {', '.join(CONSTRUCTIONS)}; got {construction!r}")


# ---------------------------------------------------------------- bone cube
#: Height of the distal block searched for the epicondyles, mm above the bone's distal end (the epicondyles of
#: an adult femur sit about 20-35 mm above it).
DISTAL_MM = 50.0


def epicondyles_from_points(
    points_mm: np.ndarray,
    *,
    leg: str,
    band_halfwidth_mm: float = 10.0,
    band_centre_y_mm: float | None = 0.0,
    fraction: float = 0.01,
    distal_mm: float | None = DISTAL_MM,
) -> tuple[np.ndarray, np.ndarray]:
    """Medial and lateral epicondyle points of a segmented femur (thesis 2.2.4).

    Parameters
    ----------
    points_mm : ndarray, shape (N, 3)
        Bone-frame (RAS) coordinates of the femur voxels.
    leg : {"left", "right"}
        Which femur it is: decides which x extreme is medial (module docstring).
    band_halfwidth_mm : float
        Half width of the y (anterior) band; the thesis uses 10 mm.
    band_centre_y_mm : float or None
        Centre of the band. Default ``0``: the thesis' ``y in [-10, 10] mm`` about the volume centre,
        which assumes the volume is centred on the condyles. None centres the band on the median y
        of the distal 20 mm of the bone instead, which stays on the condyles when it is not.
    fraction : float
        Share of the band's points taken at each x extreme (thesis: the top 1 %).
    distal_mm : float or None
        Search only the bone within this many mm of its distal end (smallest z), the condyles and
        epicondyles; None = the whole band, as the thesis. Default :data:`DISTAL_MM`: on one realistic
        phantom femur (seed 8) the whole band's most lateral voxels lay on the shaft 26 mm above the
        lateral epicondyle, which tilted the epicondylar axis by 20 deg in the frontal plane and the
        initial poses by 26 deg; within the distal 40-60 mm the axis tilted 2.1-2.4 deg, and on another
        (seed 5) it moved by 0.2-0.4 deg.

    Returns
    -------
    medial_mm, lateral_mm : ndarray, shape (3,)

    Notes
    -----
    Right leg: medial = mean of the ``fraction`` smallest-x points, lateral = the largest-x ones;
    left leg: the opposite. Points tied with the cut value are all included; points within 1e-4 mm
    of the band edge count as inside.
    """
    if leg not in LEGS:
        raise ValueError(f"leg must be one of {', '.join(LEGS)}; got {leg!r}")
    if not 0.0 < fraction <= 0.5:
        raise ValueError(f"fraction must be in (0, 0.5], got {fraction}")
    p = np.asarray(points_mm, float)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] == 0:
        raise ValueError(f"points_mm must have shape (N, 3) with N > 0, got {p.shape}")
    if distal_mm is not None:
        if not distal_mm > 0:
            raise ValueError(f"distal_mm must be positive or None, got {distal_mm}")
        p = p[p[:, 2] <= p[:, 2].min() + distal_mm]
    if band_centre_y_mm is None:
        distal = p[p[:, 2] <= p[:, 2].min() + 20.0]
        band_centre_y_mm = float(np.median(distal[:, 1]))
    # Voxel centres often sit exactly on the band edge (0.8 mm voxels: y = 12.5 * 0.8 = 10 mm); a
    # voxel size stored as float32 in the file (0.80000001) must not flip a whole voxel layer.
    band = p[np.abs(p[:, 1] - band_centre_y_mm) <= band_halfwidth_mm + _EDGE_TOL_MM]
    if band.shape[0] < 2:
        raise ValueError(
            f"only {band.shape[0]} bone points in the band y = {band_centre_y_mm:.1f} +- "
            f"{band_halfwidth_mm:.1f} mm; is the volume a femur in RAS?"
        )
    # The n-th smallest / largest x is the cut; every point at the cut is taken (voxel grids have
    # many equal x), so the result does not depend on the order of the points.
    n = max(1, int(np.ceil(fraction * band.shape[0])))
    xs = np.sort(band[:, 0])
    low = band[band[:, 0] <= xs[n - 1]].mean(axis=0)
    high = band[band[:, 0] >= xs[-n]].mean(axis=0)
    return (low, high) if leg == "right" else (high, low)


def bone_cube(
    points_mm: np.ndarray,
    *,
    leg: str,
    shaft_direction: np.ndarray | None = None,
    anchor: str = "midpoint",
    band_halfwidth_mm: float = 10.0,
    band_centre_y_mm: float | None = 0.0,
    fraction: float = 0.01,
    distal_mm: float | None = DISTAL_MM,
) -> ReferenceCube:
    """The bone-model reference cube (thesis 2.2.4) in frame ``bone``.

    Parameters
    ----------
    points_mm : ndarray, shape (N, 3)
        Femur voxel coordinates in the bone frame (``Volume.bone_points(mask)``).
    leg : {"left", "right"}
    shaft_direction : ndarray, shape (3,), optional
        Proximal direction; defaults to the RAS superior axis ``[0, 0, 1]`` as in the thesis. See
        :func:`fluo_init.shaft_axis.bone_shaft_axis` for a better one.
    anchor : {"midpoint", "medial"}
        See :func:`build_cube`.
    band_halfwidth_mm, band_centre_y_mm, fraction, distal_mm
        See :func:`epicondyles_from_points`.
    """
    medial, lateral = epicondyles_from_points(
        points_mm, leg=leg, band_halfwidth_mm=band_halfwidth_mm, band_centre_y_mm=band_centre_y_mm,
        fraction=fraction, distal_mm=distal_mm,
    )
    h = np.array([0.0, 0.0, 1.0]) if shaft_direction is None else np.asarray(shaft_direction, float)
    return build_cube(medial, lateral, h, frame=BONE, anchor=anchor)


# ---------------------------------------------------------------- MoCap cube
def required_markers(method: str, prefix: str) -> tuple[str, ...]:
    """Labels a MoCap cube needs: ``KNM, KNE`` plus ``THAD, THAP`` (AD_AP) or ``THI`` (THI), each
    with the leg prefix (``"L"`` / ``"R"``), as CGM2.5 names them."""
    if method not in SHAFT_METHODS:
        raise ValueError(f"shaft method must be one of {', '.join(SHAFT_METHODS)}; got {method!r}")
    if prefix not in ("L", "R"):
        raise ValueError(f"leg prefix must be 'L' or 'R', got {prefix!r}")
    names = ("KNM", "KNE", "THAD", "THAP") if method == "AD_AP" else ("KNM", "KNE", "THI")
    return tuple(prefix + n for n in names)


def _take(markers_mm: dict[str, np.ndarray], labels: tuple[str, ...]) -> dict[str, np.ndarray]:
    missing = []
    out = {}
    for lab in labels:
        p = markers_mm.get(lab)
        p = None if p is None else np.asarray(p, float).reshape(-1)
        if p is None or p.shape != (3,) or not np.all(np.isfinite(p)):
            missing.append(lab)
        else:
            out[lab] = p
    if missing:
        raise MissingMarkersError(missing)
    return out


def mocap_shaft_direction(
    medial_mm: np.ndarray, lateral_mm: np.ndarray, markers_mm: dict[str, np.ndarray], *, method: str,
    prefix: str,
) -> np.ndarray:
    """Proximal direction of the femur from thigh markers (thesis 2.2.4).

    ``AD_AP``: ``THAP - THAD`` (anterior distal -> anterior proximal thigh marker). ``THI``: from the
    foot of the perpendicular on the epicondylar line to ``THI``, i.e. the line perpendicular to the
    epicondylar axis through the lateral thigh marker.
    """
    labels = required_markers(method, prefix)
    mk = _take(markers_mm, labels[2:])
    if method == "AD_AP":
        return mk[prefix + "THAP"] - mk[prefix + "THAD"]
    m = np.asarray(medial_mm, float)
    u = _unit(np.asarray(lateral_mm, float) - m, "epicondylar axis (KNE - KNM)")
    thi = mk[prefix + "THI"]
    foot = m + float((thi - m) @ u) * u
    return thi - foot


def mocap_cube(
    markers_mm: dict[str, np.ndarray],
    *,
    prefix: str,
    method: str = "AD_AP",
    length_mm: float,
    anchor: str = "midpoint",
) -> ReferenceCube:
    """The MoCap reference cube in frame ``mocap`` (thesis 2.2.4).

    Parameters
    ----------
    markers_mm : dict[str, ndarray (3,)]
        Marker positions (mm) at one instant; occluded markers absent or NaN.
    prefix : {"L", "R"}
        Leg prefix of the labels.
    method : {"AD_AP", "THI"}
        Shaft definition (:func:`mocap_shaft_direction`).
    length_mm : float
        The bone cube's L: the cube is rescaled to it.
    anchor : {"midpoint", "medial"}

    Raises
    ------
    MissingMarkersError
        Naming every needed marker that is absent (nothing is guessed).
    """
    labels = required_markers(method, prefix)
    missing = [lab for lab in labels if lab not in markers_mm
               or not np.all(np.isfinite(np.asarray(markers_mm[lab], float)))]
    if missing:
        raise MissingMarkersError(missing)
    q1 = np.asarray(markers_mm[prefix + "KNM"], float).reshape(3)
    q2 = np.asarray(markers_mm[prefix + "KNE"], float).reshape(3)
    h = mocap_shaft_direction(q1, q2, markers_mm, method=method, prefix=prefix)
    return build_cube(q1, q2, h, frame=MOCAP, length_mm=length_mm, anchor=anchor)
