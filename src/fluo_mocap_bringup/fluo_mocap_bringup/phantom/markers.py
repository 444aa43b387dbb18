"""CGM2.5 lower-body markers on the phantom, soft-tissue artefact, noise and occlusion gaps.

Marker centres sit on the skin surface plus 7 mm (a 14 mm marker); over the epicondyles the skin is
taken as 6 mm thick, so KNE/KNM centres are 13 mm outside the bone epicondyles along the femur x axis.

Two placements:

* realistic (default): anatomical placement (PHANTOM-FACTS.md) with operator placement errors of a
  few mm, a soft-tissue artefact (STA) and 0.3 mm noise, occlusion gaps;
* ideal (``--ideal-markers``): femur markers exactly where the thesis initializer (section 2.2.4)
  is exact for the NIfTI it is given (see :func:`ideal_femur_markers`), no STA, no noise, no gaps.

Soft-tissue artefact (Moissenet/Dumas 2017, Bonci 2014, Lahkar 2021): every skin marker is displaced
in its segment frame by ``d(t) = a_m * u_m * g(t)`` with ``g = 0.75 k(t) + 0.25 h(t)``, ``k`` and
``h`` the knee and hip flexion normalised to [-0.5, 0.5] over 0-60 deg and -15-35 deg, and ``u_m``
a unit direction with long-axis : AP : ML components 1 : 0.6 : 0.3 (random signs per marker), plus a
damped 15 Hz wobble after each heel strike (15 % of ``a_m``). The peak-to-peak amplitude ``a_m`` of
LTHI is ``--sta-mm``; the others scale as in PHANTOM-FACTS: KNE/KNM 0.66, THAD 0.86, THAP 0.8, shank
markers 0.4, pelvis 0.2, foot 0.15 (times a per-marker factor U(0.8, 1.2)).

Rigid mode (``sta_rigid``; Ancillao 2021, PHANTOM-FACTS): the thigh cluster (THI, THAP, THAD, and
KNE/KNM at weight 0.6) also moves as one rigid body over the bone, driven by the same ``g(t)``: a
translation of peak-to-peak ``0.8 sta_mm`` along a per-subject direction (long axis : AP : ML about
1 : 0.7 : 0.4) and a rotation of peak-to-peak ``0.4 deg/mm x sta_mm`` about an axis close to the
medial-lateral axis with some long-axis part (Moissenet/Dumas 2017: the main modes are long-axis
translation and rotation about the medial-lateral axis), about the cluster centroid.
The per-marker part then has peak-to-peak ``0.4 sta_mm x ratio``. ``--sta-mm`` scales the whole.

Placement (realistic markers): KNE/KNM sit on the skin over the epicondyles, ``skin_lateral_mm`` /
``skin_medial_mm`` thick (the medial side is thicker), with a per-subject palpation error of SD
``knee_axis_sd_mm`` along the epicondylar axis and ``placement_sd_mm`` across it; THI/THAP/THAD with
``2 placement_sd_mm`` across the thigh. Every marker's placement error is recorded
(:attr:`MarkerSpec.placement_error_mm`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from fluo_common.constants import BEAD_DIAMETER_MM
from fluo_mocap_bringup.phantom.anatomy import LegAnatomy

__all__ = [
    "MARKER_RADIUS_MM",
    "TUBE_LABELS",
    "TUBE_MARKERS_CAM_MM",
    "MarkerSpec",
    "RigidSTA",
    "cgm25_markers",
    "ideal_femur_markers",
    "occlusion_mask",
    "trajectories",
]

MARKER_RADIUS_MM = 7.0
#: Radius of the radio-opaque bead rendered at each marker centre (mm).
BEAD_RADIUS_MM = BEAD_DIAMETER_MM / 2
SKIN_OVER_EPICONDYLE_MM = 6.0
TUBE_LABELS = ("XR_TUBE1", "XR_TUBE2", "XR_TUBE3", "XR_TUBE4")
#: Tube cluster in the thesis camera frame (origin at the focal spot), fixed to the tube housing.
TUBE_MARKERS_CAM_MM = np.array([
    [-140.0, -60.0, 170.0],
    [150.0, -40.0, 150.0],
    [110.0, -90.0, -140.0],
    [-95.0, -30.0, -185.0],
])

STA_RATIO = {"KNE": 0.66, "KNM": 0.66, "THI": 1.0, "THAD": 0.86, "THAP": 0.8,
             "TIB": 0.4, "TIAP": 0.4, "TIAD": 0.4, "ANK": 0.3, "HEE": 0.15, "TOE": 0.15, "FMH": 0.15,
             "VMH": 0.15, "ASI": 0.2, "PSI": 0.2}


@dataclass(frozen=True)
class MarkerSpec:
    """A marker fixed in a segment frame.

    Attributes
    ----------
    label : str
        Without prefix (``LKNE``).
    segment : str
        Key of the pose provider: ``("L", "femur")`` style tuples are flattened to ``"L.femur"``;
        ``"pelvis"``, ``"cam"`` (tube cluster), ``"box"``, ``"pendulum"``.
    pos_mm : ndarray, shape (3,)
        Position in the segment frame.
    sta_pp_mm : float
        Peak-to-peak STA amplitude (0 for rigid markers).
    sta_dir : ndarray, shape (3,)
        Unit STA direction in the segment frame.
    wobble_dir : ndarray, shape (3,)
    side : str
        ``"L"``, ``"R"`` or ``""`` (which leg's angles drive the STA).
    """

    label: str
    segment: str
    pos_mm: np.ndarray
    sta_pp_mm: float = 0.0
    sta_dir: np.ndarray | None = None
    wobble_dir: np.ndarray | None = None
    side: str = ""
    placement_error_mm: np.ndarray | None = None
    rigid: RigidSTA | None = None
    rigid_weight: float = 0.0


@dataclass(frozen=True)
class RigidSTA:
    """The thigh cluster's rigid soft-tissue motion over the femur (segment frame, mm / deg).

    ``d(t) = g(t) * (translation_pp_mm * direction) `` and ``R(t) = rot(g(t) * rotation_pp_deg * axis)``
    about ``centre_mm``, with ``g`` the normalised knee/hip drive of :func:`trajectories`.
    """

    centre_mm: np.ndarray
    direction: np.ndarray
    translation_pp_mm: float
    axis: np.ndarray
    rotation_pp_deg: float


def ideal_femur_markers(p_medial_bone: np.ndarray, p_lateral_bone: np.ndarray, *, femur_length_mm: float,
                        offset_mm: float = 13.0, thigh_lateral_mm: float = 75.0,
                        thigh_anterior_mm: float = 80.0) -> dict[str, np.ndarray]:
    """Femur markers (in the bone frame) that make both thesis cube constructions exact.

    Parameters
    ----------
    p_medial_bone, p_lateral_bone : ndarray, shape (3,)
        The initializer's landmarks p1/p2 computed from the NIfTI (:func:`.bone.epicondyle_landmarks`):
        mean of the 1 % most medial / lateral voxels (value >= 0.5) with |y| <= 10 mm.

    Returns
    -------
    dict with KNE, KNM, THI, THAP, THAD positions (bone frame, mm).

    Notes
    -----
    With ``u`` the unit medial->lateral axis, ``m`` the landmark midpoint, ``v`` the bone +z axis made
    orthogonal to ``u`` and ``w = u x v`` (anterior for a right leg, posterior for a left one; we use
    the anterior sign): KNE = p_lat + offset u, KNM = p_med - offset u (so the marker midpoint is
    ``m`` and the rescaled MoCap cube equals the bone cube); THI = m + thigh_lateral u + Lf/2 v (its
    perpendicular foot on the epicondylar axis lies on it, so strategy 2 yields ``v``);
    THAP = m + a w_ant + 2 Lf/3 v and THAD = m + a w_ant + Lf/3 v (THAD->THAP is parallel to ``v``,
    strategy 1).
    """
    p1 = np.asarray(p_medial_bone, float)
    p2 = np.asarray(p_lateral_bone, float)
    u = (p2 - p1) / np.linalg.norm(p2 - p1)
    m = 0.5 * (p1 + p2)
    h = np.array([0.0, 0.0, 1.0])
    v = h - (h @ u) * u
    v /= np.linalg.norm(v)
    w = np.cross(u, v)
    w_ant = w if w[1] >= 0 else -w
    return {
        "KNE": p2 + offset_mm * u,
        "KNM": p1 - offset_mm * u,
        "THI": m + thigh_lateral_mm * u + 0.5 * femur_length_mm * v,
        "THAP": m + thigh_anterior_mm * w_ant + (2.0 / 3.0) * femur_length_mm * v,
        "THAD": m + thigh_anterior_mm * w_ant + (1.0 / 3.0) * femur_length_mm * v,
    }


def _sta_dir(rng: np.random.Generator) -> np.ndarray:
    d = np.array([0.3, 0.6, 1.0]) * rng.choice([-1.0, 1.0], 3)
    return d / np.linalg.norm(d)


def cgm25_markers(
    legs: dict[str, LegAnatomy],
    *,
    rng: np.random.Generator,
    sta_mm: float,
    asis_width_mm: float,
    ideal_target: dict[str, np.ndarray] | None = None,
    target: str = "L",
    placement_sd_mm: float = 4.0,
    sta_rigid: bool = False,
    knee_axis_sd_mm: float = 0.0,
    skin_lateral_mm: float = SKIN_OVER_EPICONDYLE_MM,
    skin_medial_mm: float = SKIN_OVER_EPICONDYLE_MM,
) -> list[MarkerSpec]:
    """CGM2.5 lower-body markers for both legs (pelvis, thigh, knee, shank, ankle, foot).

    Parameters
    ----------
    legs : {"L": LegAnatomy, "R": LegAnatomy}
    ideal_target : dict, optional
        Femur-frame positions for the target leg's KNE, KNM, THI, THAP, THAD (ideal placement); the
        target leg's markers then carry no STA and no placement error.
    sta_rigid : bool
        Add the thigh cluster's rigid mode (module docstring).
    knee_axis_sd_mm, skin_lateral_mm, skin_medial_mm : float
        KNE/KNM palpation error along the epicondylar axis and skin over the epicondyles.
    """
    specs: list[MarkerSpec] = []
    per_marker = 0.4 if sta_rigid else 1.0

    def add(label, seg, pos, key, side, ideal=False, error=None):
        pp = 0.0 if ideal else per_marker * sta_mm * STA_RATIO[key] * rng.uniform(0.8, 1.2)
        err_mm = np.zeros(3) if error is None else np.asarray(error, float)
        specs.append(MarkerSpec(label, seg, np.asarray(pos, float) + err_mm, pp, _sta_dir(rng), _sta_dir(rng),
                                side, placement_error_mm=err_mm))

    for side in ("L", "R"):
        a = legs[side]
        lat = float(a.side)
        Lf, Lt = a.femur_length_mm, a.tibia_length_mm
        seg_f, seg_t, seg_ft = f"{side}.femur", f"{side}.tibia", f"{side}.foot"
        ideal = ideal_target is not None and side == target

        def err(n=3, _ideal=ideal):
            return np.zeros(n) if _ideal else rng.normal(0.0, placement_sd_mm, n)

        if ideal:
            for key in ("KNE", "KNM", "THI", "THAP", "THAD"):
                add(side + key, seg_f, ideal_target[key], key, side, ideal=True)
        else:
            ax_sd = np.array([knee_axis_sd_mm, placement_sd_mm, placement_sd_mm])
            out_lat = np.array([lat * (skin_lateral_mm + MARKER_RADIUS_MM), 0.0, 0.0])
            out_med = np.array([-lat * (skin_medial_mm + MARKER_RADIUS_MM), 0.0, 0.0])
            add(side + "KNE", seg_f, a.epicondyle_lateral_mm + out_lat, "KNE", side,
                error=rng.normal(0.0, 1.0, 3) * ax_sd)
            add(side + "KNM", seg_f, a.epicondyle_medial_mm + out_med, "KNM", side,
                error=rng.normal(0.0, 1.0, 3) * ax_sd)
            z = 0.5 * Lf
            r = a.thigh_skin_mm(z, np.array([lat, 0, 0]))
            add(side + "THI", seg_f, [lat * (r + MARKER_RADIUS_MM), 0.0, z], "THI", side,
                error=[0.0, rng.normal(0, 2 * placement_sd_mm), rng.normal(0, 2 * placement_sd_mm)])
            for key, frac in (("THAP", 2.0 / 3.0), ("THAD", 1.0 / 3.0)):
                z = frac * Lf
                r = a.thigh_skin_mm(z, np.array([0, 1.0, 0]))
                add(side + key, seg_f, [0.0, r + MARKER_RADIUS_MM, z], key, side,
                    error=[rng.normal(0, 2 * placement_sd_mm), 0.0, rng.normal(0, placement_sd_mm)])
            if sta_rigid and sta_mm > 0:
                _attach_rigid(specs, side, rng, sta_mm)
        # shank (tibia frame, knee centre origin)
        z = -0.5 * Lt
        r = a.skin_offset_mm(a.shank_center_mm, a.shank_semi_mm, z, np.array([lat, 0, 0]))
        add(side + "TIB", seg_t, np.array([lat * (r + MARKER_RADIUS_MM), 0, z]) + err(), "TIB", side)
        for key, z in (("TIAP", -80.0 * Lt / 400.0), ("TIAD", -0.5 * Lt)):
            r = a.skin_offset_mm(a.shank_center_mm, a.shank_semi_mm, z, np.array([0, 1.0, 0]))
            add(side + key, seg_t, np.array([0, r + MARKER_RADIUS_MM, z]) + err(), key, side)
        add(side + "ANK", seg_t, np.array([lat * 47.0, -10.0, -Lt]) + err(), "ANK", side)
        # foot (foot frame, origin at the ankle centre)
        add(side + "HEE", seg_ft, np.array([0.0, -62.0, -40.0]) + err(), "HEE", side)
        add(side + "TOE", seg_ft, np.array([lat * 3.0, 80.0, -22.0]) + err(), "TOE", side)
        add(side + "FMH", seg_ft, np.array([-lat * 35.0, 150.0, -58.0]) + err(), "FMH", side)
        add(side + "VMH", seg_ft, np.array([lat * 37.0, 128.0, -62.0]) + err(), "VMH", side)
    hw = asis_width_mm / 2
    for side, sx in (("L", -1.0), ("R", 1.0)):
        add(side + "ASI", "pelvis", np.array([sx * hw, 10.0, 0.0]) + rng.normal(0, 2, 3), "ASI", "")
        add(side + "PSI", "pelvis", np.array([sx * 45.0, -165.0, 25.0]) + rng.normal(0, 2, 3), "PSI", "")
    return specs


def _attach_rigid(specs: list[MarkerSpec], side: str, rng: np.random.Generator, sta_mm: float) -> None:
    """Give the thigh cluster of ``side`` (the last five specs) one shared rigid STA."""
    from dataclasses import replace

    idx = [i for i, s in enumerate(specs) if s.side == side and s.label[1:] in ("KNE", "KNM", "THI", "THAP", "THAD")]
    centre = np.mean([specs[i].pos_mm for i in idx if specs[i].label[1:] in ("THI", "THAP", "THAD")], axis=0)
    d = np.array([0.4, 0.7, 1.0]) * rng.choice([-1.0, 1.0], 3)
    axis = np.array([1.0, rng.normal(0, 0.3), rng.normal(0, 0.6)]) * rng.choice([-1.0, 1.0])
    rig = RigidSTA(centre_mm=centre, direction=d / np.linalg.norm(d), translation_pp_mm=0.8 * sta_mm,
                   axis=axis / np.linalg.norm(axis), rotation_pp_deg=0.4 * sta_mm)
    for i in idx:
        w = 0.6 if specs[i].label[1:] in ("KNE", "KNM") else 1.0
        specs[i] = replace(specs[i], rigid=rig, rigid_weight=w)


def trajectories(
    specs: list[MarkerSpec],
    poses: dict[str, np.ndarray],
    *,
    knee_deg: dict[str, np.ndarray] | None = None,
    hip_deg: dict[str, np.ndarray] | None = None,
    phase: dict[str, np.ndarray] | None = None,
    t_s: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """True (rigid) and skin (with STA) marker positions in ``mocap``.

    Parameters
    ----------
    specs : list[MarkerSpec]
    poses : dict segment -> ndarray (N, 4, 4) or (4, 4)
        ``T_mocap_from_<segment>`` at the N instants.
    knee_deg, hip_deg, phase : dict side -> (N,)
        Drive the STA of markers with a ``side``.

    Returns
    -------
    (rigid, skin) : ndarray, shape (N, M, 3) each
    """
    n = next(np.asarray(p).shape[0] for p in poses.values() if np.asarray(p).ndim == 3) \
        if any(np.asarray(p).ndim == 3 for p in poses.values()) else 1
    rigid = np.empty((n, len(specs), 3))
    skin = np.empty((n, len(specs), 3))
    for j, s in enumerate(specs):
        T = np.asarray(poses[s.segment], float)
        if T.ndim == 2:
            T = np.broadcast_to(T, (n, 4, 4))
        disp = np.zeros((n, 3))
        if s.sta_pp_mm > 0 and s.side and knee_deg is not None:
            k = (knee_deg[s.side] - 30.0) / 60.0
            h = (hip_deg[s.side] - 10.0) / 50.0
            g = 0.75 * k + 0.25 * h
            disp = s.sta_pp_mm * g[:, None] * s.sta_dir[None, :]
            if s.rigid is not None:
                r = s.rigid
                rot = Rotation.from_rotvec(np.radians(r.rotation_pp_deg) * g[:, None] * r.axis[None, :])
                moved = rot.apply(s.pos_mm - r.centre_mm) + r.centre_mm + r.translation_pp_mm * g[:, None] * r.direction
                disp = disp + s.rigid_weight * (moved - s.pos_mm)
            if phase is not None and t_s is not None:
                since = np.mod(phase[s.side], 1.0)  # fraction of cycle since foot strike
                tau = since / 0.95  # ~seconds at about 1 Hz strides
                wob = 0.15 * s.sta_pp_mm * np.exp(-tau / 0.06) * np.sin(2 * np.pi * 15.0 * tau)
                disp = disp + wob[:, None] * s.wobble_dir[None, :]
        elif s.sta_pp_mm > 0 and s.segment == "pelvis" and phase is not None:
            g = 0.5 * np.sin(2 * np.pi * phase["L"])
            disp = s.sta_pp_mm * g[:, None] * s.sta_dir[None, :]
        rigid[:, j] = np.einsum("nij,j->ni", T[:, :3, :3], s.pos_mm) + T[:, :3, 3]
        skin[:, j] = np.einsum("nij,nj->ni", T[:, :3, :3], s.pos_mm[None, :] + disp) + T[:, :3, 3]
    return rigid, skin


def occlusion_mask(labels: list[str], n_frames: int, rng: np.random.Generator, *, rate_hz: float = 0.12,
                   rate_of: dict[str, float] | None = None, rate_frames: float = 100.0) -> np.ndarray:
    """Visibility (F, M) with realistic gaps: per marker a Poisson number of gaps of 3-40 frames.

    The medial knee markers (occluded by the other leg in swing) get a three times higher rate; the
    tube cluster a third. ``rate_of`` overrides per label.
    """
    vis = np.ones((n_frames, len(labels)), bool)
    dur = n_frames / rate_frames
    for j, lab in enumerate(labels):
        r = rate_hz
        if lab.endswith("KNM"):
            r *= 3.0
        elif lab.startswith("XR_TUBE"):
            r /= 3.0
        if rate_of and lab in rate_of:
            r = rate_of[lab]
        for _ in range(rng.poisson(r * dur)):
            length = int(rng.integers(3, 41))
            start = int(rng.integers(1, max(2, n_frames - length - 1)))
            vis[start:start + length, j] = False
    return vis
