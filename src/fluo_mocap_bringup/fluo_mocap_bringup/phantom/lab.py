"""Lab geometry and clocks: where the X-ray source stands, the two clocks, the exposure pulses.

Camera placement (thesis Table 2.1 and 3.1):

* lateral: the beam runs along the medial-lateral axis (mocap x) through the aim point (the mean knee
  centre of the target leg raised 40 mm, so the distal femur fills the view); the detector is on the
  lateral side of the target knee, the source ``1100 mm`` from the aim point on the medial side
  (the beam crosses the contralateral leg), nominal SID 1400 mm;
* ap: the beam runs posterior -> anterior (mocap +y), source 1750 mm behind the aim point, SID 2000 mm.

Then the whole C-arm is tilted about the aim point by a few degrees (seeded) so that no axis is exactly
aligned. Thesis camera frame: x in-plane horizontal, y along the beam, z up in the image.

Clocks. The MoCap clock is the master: C3D frame i is at ``(first_frame + i) / 100`` s. The
fluoroscope has its own clock: ``t_fluoro = t0_fluoro + (1 + drift_ppm 1e-6) t_mocap + offset``;
it exposes frame k when its clock reads ``t_fluoro(0) + k / 15 s``, so on the MoCap clock the
exposures are ``t_mocap(k) = t_mocap(0) + k / 15 s / (1 + drift)``. Each exposure sends a pulse that
rises (50 % level) at ``t_mocap(k) + latency + jitter_k``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from fluo_common.constants import NS_PER_MS, NS_PER_S
from fluo_common.transforms import RigidTransform

__all__ = [
    "DEFAULT_SID_MM",
    "DEFAULT_SOURCE_DISTANCE_MM",
    "PulseTrain",
    "camera_pose",
    "moved_camera",
    "pulse_signal",
    "pulse_train",
]

DEFAULT_SID_MM = {"lateral": 1400.0, "ap": 2000.0}
DEFAULT_SOURCE_DISTANCE_MM = {"lateral": 1100.0, "ap": 1750.0}


def camera_pose(view: str, *, leg_side: int, aim_mocap_mm: np.ndarray, source_distance_mm: float,
                rng: np.random.Generator | None = None, tilt_sd_deg: float = 1.5) -> RigidTransform:
    """``T_cam_from_mocap`` of the X-ray source for a view of the target knee.

    Parameters
    ----------
    view : ``"lateral"`` or ``"ap"``
    leg_side : int
        -1 left, +1 right (which side the detector stands on in the lateral view).
    aim_mocap_mm : ndarray (3,)
        Point on the central ray.
    source_distance_mm : float
        Source to aim point.
    """
    if view == "lateral":
        beam = np.array([float(leg_side), 0.0, 0.0])
    elif view == "ap":
        beam = np.array([0.0, 1.0, 0.0])
    else:
        raise ValueError(f"view must be 'lateral' or 'ap', got {view!r}")
    z = np.array([0.0, 0.0, 1.0])
    x = np.cross(beam, z)
    R_mocap_from_cam = np.stack([x, beam, z], axis=1)
    aim = np.asarray(aim_mocap_mm, float)
    source = aim - beam * source_distance_mm
    if rng is not None and tilt_sd_deg > 0:
        Q = Rotation.from_rotvec(np.radians(rng.normal(0.0, tilt_sd_deg, 3))).as_matrix()
        R_mocap_from_cam = Q @ R_mocap_from_cam
        source = aim + Q @ (source - aim)
    return RigidTransform(R_mocap_from_cam, source, "mocap", "cam").inverse()


def moved_camera(T_cam_from_mocap: RigidTransform, *, rng: np.random.Generator, shift_mm: float = 60.0,
                 rot_deg: float = 2.0) -> RigidTransform:
    """The source moved between trials (the tube cluster moves with it): a random rigid move of the
    C-arm of about ``shift_mm`` and ``rot_deg``, about the source."""
    T_mocap_from_cam = T_cam_from_mocap.inverse()
    dR = Rotation.from_rotvec(np.radians(rng.normal(0.0, rot_deg / np.sqrt(3), 3))).as_matrix()
    dt = rng.normal(0.0, shift_mm / np.sqrt(3), 3)
    moved = RigidTransform(T_mocap_from_cam.R @ dR, T_mocap_from_cam.t_mm + dt, "mocap", "cam")
    return moved.inverse()


@dataclass(frozen=True)
class PulseTrain:
    """Exposures and the pulses the MoCap analog input received.

    Attributes
    ----------
    exposure_ns : ndarray (K,) int64
        True exposure instants of all acquired frames (acquisition index k), MoCap clock.
    fluoro_clock_ns : ndarray (K,) int64
        What the fluoroscope's clock read at each exposure (ns since the Unix epoch, rounded to the
        microsecond as DICOM stores it).
    pulse_ns : ndarray (P,) int64
        Rising edges (50 % level) of the pulses in the analog channel, sorted.
    pulse_of_exposure : ndarray (K,) int
        Index into ``pulse_ns`` of exposure k's pulse, -1 if dropped.
    spurious : ndarray int
        Indices into ``pulse_ns`` of extra pulses.
    """

    exposure_ns: np.ndarray
    fluoro_clock_ns: np.ndarray
    pulse_ns: np.ndarray
    pulse_of_exposure: np.ndarray
    spurious: np.ndarray


def pulse_train(*, n_frames: int, first_exposure_s: float, rate_hz: float, drift_ppm: float, offset_ms: float,
                latency_ms: float, jitter_ms: float, drop_pulses: int, extra_pulses: int, window_s: tuple[float, float],
                rng: np.random.Generator, fluoro_t0_ns: int) -> PulseTrain:
    """Exposure instants, fluoroscope clock stamps and the pulse train with drops and extras."""
    k = np.arange(n_frames)
    period_mocap = (1.0 / rate_hz) / (1.0 + drift_ppm * 1e-6)
    exp_s = first_exposure_s + k * period_mocap
    exposure_ns = np.rint(exp_s * NS_PER_S).astype(np.int64)
    # fluoroscope clock = t0 + (1 + drift) t_mocap + offset: at exposure k it reads t_f(0) + k / rate
    # (DICOM DT stores microseconds: the stamps are rounded to them, in integer arithmetic)
    rel_ns = (1.0 + drift_ppm * 1e-6) * first_exposure_s * NS_PER_S + offset_ms * NS_PER_MS + k * (NS_PER_S / rate_hz)
    fluoro_clock_ns = np.int64(fluoro_t0_ns) + np.rint(rel_ns / 1000.0).astype(np.int64) * 1000
    edges = exp_s + latency_ms * 1e-3 + rng.normal(0.0, jitter_ms * 1e-3, n_frames) if jitter_ms > 0 \
        else exp_s + latency_ms * 1e-3
    if drop_pulses > n_frames:
        raise ValueError(f"--drop-pulses {drop_pulses} exceeds the {n_frames} exposures")
    dropped = np.sort(rng.choice(n_frames, size=drop_pulses, replace=False)) if drop_pulses else np.zeros(0, int)
    keep = np.ones(n_frames, bool)
    keep[dropped] = False
    extras = []
    lo, hi = window_s
    tries = 0
    while len(extras) < extra_pulses:
        tries += 1
        if tries > 10000:
            raise RuntimeError("could not place the requested extra pulses")
        t = rng.uniform(lo, hi)
        others = np.concatenate([edges[keep], np.asarray(extras)])
        if others.size == 0 or np.min(np.abs(others - t)) > 0.025:
            extras.append(t)
    times = np.concatenate([edges[keep], np.asarray(extras, float)])
    is_extra = np.concatenate([np.zeros(keep.sum(), bool), np.ones(len(extras), bool)])
    src = np.concatenate([np.flatnonzero(keep), -np.ones(len(extras), int)])
    order = np.argsort(times)
    times, is_extra, src = times[order], is_extra[order], src[order]
    pulse_of_exposure = -np.ones(n_frames, int)
    pulse_of_exposure[src[src >= 0]] = np.flatnonzero(src >= 0)
    return PulseTrain(exposure_ns, fluoro_clock_ns, np.rint(times * NS_PER_S).astype(np.int64), pulse_of_exposure,
                      np.flatnonzero(is_extra))


def pulse_signal(pulse_ns: np.ndarray, sample_t_s: np.ndarray, *, rng: np.random.Generator,
                 amplitude_v: float = 5.0, width_ms: float = 4.0, rise_ms: float = 0.3, noise_v: float = 0.03,
                 baseline_v: float = 0.05) -> np.ndarray:
    """The pulse channel sampled at ``sample_t_s``: trapezoidal pulses whose rising edge crosses
    50 % at each ``pulse_ns``, finite rise/fall time, baseline offset and Gaussian noise (volts)."""
    t = np.asarray(sample_t_s, float)
    y = np.zeros_like(t)
    r = rise_ms * 1e-3
    w = width_ms * 1e-3
    for p in np.asarray(pulse_ns, np.int64):
        e = p / NS_PER_S
        i0, i1 = np.searchsorted(t, [e - r, e + w + r])
        seg = t[i0:i1]
        up = np.clip((seg - e) / r + 0.5, 0.0, 1.0)
        down = np.clip((e + w - seg) / r + 0.5, 0.0, 1.0)
        y[i0:i1] = np.maximum(y[i0:i1], np.minimum(up, down))
    return baseline_v + amplitude_v * y + rng.normal(0.0, noise_v, t.shape)
