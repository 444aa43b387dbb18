"""Temporal-synchronisation assessment on a pendulum trial (thesis 2.1.2 and 3.1.1).

Steps, as the thesis describes them:

1. The marker is found in every fluoroscopy frame (Hough circles) and its vertical image coordinate
   taken (as a *height*: up positive, so it moves like the MoCap Z coordinate).
2. Frames are paired with the exposure pulses recorded by the MoCap system
   (:func:`pair_frames_to_pulses`; dropped frames and spurious pulses are tolerated and counted).
3. Pulse-vs-frame timing: with the first paired pulse and frame as time zero, the difference between
   every frame timestamp (fluoroscope clock) and its pulse timestamp (MoCap clock); mean, SD and
   maximum of its magnitude (:func:`timing_statistics`).
4. The fluoroscopy heights, placed at their pulse times, are interpolated with a cubic spline to the
   MoCap frame times; both signals are normalised to [0, 1] and mean-centred; the Pearson
   correlation is computed for lags within +-50 ms (+-5 samples at 100 Hz) (:func:`cross_correlate`).
   The peak lag is refined by a parabola through the three samples around it.
5. Beyond the thesis: the exposure instant of each frame is estimated as its pulse time plus a
   common offset fitted continuously (:func:`fit_exposure_offset`): ``h_i ~ a z(t_i + tau) + b``
   with the MoCap trajectory ``z`` interpolated by a cubic spline, which is not limited to the
   10 ms MoCap sample grid.

Sign convention: a positive lag or offset means the image was taken *after* its pulse
(``exposure = pulse + offset``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.optimize import minimize_scalar

from fluo_calib.detect import detect_discs
from fluo_common.constants import NS_PER_S

__all__ = [
    "PendulumTrack",
    "SyncAssessment",
    "XCorr",
    "cross_correlate",
    "fit_exposure_offset",
    "fit_r2",
    "normalise",
    "pair_frames_to_pulses",
    "timing_statistics",
    "track_marker",
]

NS_PER_MS = 1_000_000


@dataclass(frozen=True)
class PendulumTrack:
    """The marker found per frame.

    Attributes
    ----------
    centres_px : ndarray, shape (F, 2)
        ``(u, v)`` per frame, NaN where not found.
    radii_px : ndarray, shape (F,)
    found : ndarray, shape (F,) bool
    """

    centres_px: np.ndarray
    radii_px: np.ndarray
    found: np.ndarray

    @property
    def heights_px(self) -> np.ndarray:
        """Vertical image coordinate as a height (``-v``: up positive)."""
        return -self.centres_px[:, 1]


def track_marker(frames, *, min_radius_px: float = 3.0, max_radius_px: float = 60.0,
                 polarity: str = "auto", search_px: float = 80.0) -> PendulumTrack:
    """Detect the (single) pendulum marker in every frame.

    The first frame is searched whole; later frames in a window of ``search_px`` (plus 1.5 times the
    last frame-to-frame motion) around the constant-velocity prediction (falling back to the whole
    frame when it is lost), with the radius range narrowed to +-40 % of the first radius found.
    """
    centres, radii = [], []
    prev = None
    vel = np.zeros(2)
    r_range = (min_radius_px, max_radius_px)
    for img in frames:
        img = np.asarray(img)
        discs = None
        if prev is not None:
            # constant-velocity prediction: a pendulum moves up to ~150 px between 15 Hz frames
            u, v = prev + vel
            w = search_px + 1.5 * float(np.linalg.norm(vel))
            roi = (int(u - w), int(v - w), int(u + w) + 1, int(v + w) + 1)
            discs = detect_discs(img, min_radius_px=r_range[0], max_radius_px=r_range[1], polarity=polarity,
                                 max_discs=4, roi=roi)
        if discs is None or len(discs) == 0:
            discs = detect_discs(img, min_radius_px=r_range[0], max_radius_px=r_range[1], polarity=polarity,
                                 max_discs=4)
        if len(discs) == 0:
            centres.append([np.nan, np.nan])
            radii.append(np.nan)
            continue
        i = 0
        if prev is not None and len(discs) > 1:
            i = int(np.argmin(np.linalg.norm(discs.centres_px - (prev + vel), axis=1)))
        centres.append(discs.centres_px[i])
        radii.append(discs.radii_px[i])
        if prev is None:
            r0 = float(discs.radii_px[i])
            r_range = (max(1.0, 0.6 * r0), 1.4 * r0 + 1)
        if prev is not None:
            vel = discs.centres_px[i] - prev
        prev = discs.centres_px[i]
    c = np.array(centres, float).reshape(-1, 2)
    return PendulumTrack(c, np.array(radii, float), np.all(np.isfinite(c), axis=1))


def pair_frames_to_pulses(frame_times_ns: np.ndarray, pulse_times_ns: np.ndarray, *,
                          tolerance: float = 0.3, n_start: int = 4) -> np.ndarray:
    """Pair fluoroscopy frames (own clock) with MoCap pulses.

    Parameters
    ----------
    frame_times_ns : ndarray, shape (F,)
        Frame timestamps on the fluoroscope clock (any origin), increasing.
    pulse_times_ns : ndarray, shape (P,)
        Pulse times on the MoCap clock, increasing.
    tolerance : float
        A frame pairs with the nearest pulse within this fraction of the frame period.
    n_start : int
        Candidate start pairings tried (first frames x first pulses), so that a missing first pulse
        or a spurious one does not shift every pair.

    Returns
    -------
    ndarray, shape (F,) int
        Pulse index of every frame, -1 where no pulse pairs.

    Notes
    -----
    For each start hypothesis the clock offset is fixed, pairs are made, then the clock map
    ``pulse = a * frame + b`` is fitted to the pairs (it absorbs drift) and the pairing redone; the
    hypothesis with most pairs and the smallest residual wins.
    """
    f = np.asarray(frame_times_ns, np.int64).astype(float)
    p = np.asarray(pulse_times_ns, np.int64).astype(float)
    out = -np.ones(f.size, int)
    if f.size == 0 or p.size == 0:
        return out
    period = (float(np.median(np.diff(f))) if f.size > 1
              else float(np.median(np.diff(p))) if p.size > 1 else float(NS_PER_S))
    tol = tolerance * period

    def pair(pred):
        j = np.searchsorted(p, pred)
        lo = np.clip(j - 1, 0, p.size - 1)
        hi = np.clip(j, 0, p.size - 1)
        jj = np.where(np.abs(p[lo] - pred) <= np.abs(p[hi] - pred), lo, hi)
        d = np.abs(p[jj] - pred)
        idx = np.where(d <= tol, jj, -1)
        # one pulse per frame: keep the closer frame when two claim the same pulse
        for k in np.unique(idx[idx >= 0]):
            claim = np.flatnonzero(idx == k)
            if claim.size > 1:
                keep = claim[np.argmin(d[claim])]
                idx[claim[claim != keep]] = -1
        return idx, d

    best = None
    for a_i in range(min(n_start, f.size)):
        for b_j in range(min(n_start, p.size)):
            idx, d = pair(f - f[a_i] + p[b_j])
            for _ in range(2):
                m = idx >= 0
                if m.sum() >= 2:
                    A = np.polyfit(f[m], p[idx[m]], 1)
                    idx, d = pair(np.polyval(A, f))
            m = idx >= 0
            key = (int(m.sum()), -float(np.mean(d[m])) if m.any() else 0.0)
            if best is None or key > best[0]:
                best = (key, idx.copy())
    return best[1]


def timing_statistics(frame_times_ns: np.ndarray, pulse_times_ns: np.ndarray, pulse_for_frame: np.ndarray) -> dict:
    """Thesis 2.1.2: with the first paired frame and its pulse as time zero, the difference between
    every paired frame's timestamp and its pulse's timestamp.

    Returns
    -------
    dict
        ``timing_mean_ms``, ``timing_sd_ms``, ``timing_max_ms`` (of the magnitude),
        ``timing_signed_mean_ms``, ``pairs``, ``differences_ms`` (ndarray per paired frame).
    """
    f = np.asarray(frame_times_ns, np.int64)
    p = np.asarray(pulse_times_ns, np.int64)
    idx = np.asarray(pulse_for_frame, int)
    m = idx >= 0
    if m.sum() < 2:
        raise ValueError(f"need at least two frames paired with pulses, got {int(m.sum())}")
    i0 = int(np.flatnonzero(m)[0])
    d_ms = ((p[idx[m]] - p[idx[i0]]) - (f[m] - f[i0])).astype(float) / NS_PER_MS
    a = np.abs(d_ms)
    return {
        "timing_mean_ms": float(a.mean()), "timing_sd_ms": float(a.std(ddof=1)) if a.size > 1 else 0.0,
        "timing_max_ms": float(a.max()), "timing_signed_mean_ms": float(d_ms.mean()),
        "pairs": int(m.sum()), "differences_ms": d_ms,
    }


def normalise(x: np.ndarray) -> np.ndarray:
    """Min-max normalisation to [0, 1] (thesis 2.1.2); NaN stays NaN."""
    x = np.asarray(x, float)
    lo, hi = np.nanmin(x), np.nanmax(x)
    return (x - lo) / (hi - lo) if hi > lo else np.zeros_like(x)


@dataclass(frozen=True)
class XCorr:
    """Cross-correlation of the two normalised, mean-centred signals.

    Attributes
    ----------
    lags_ms : ndarray, shape (2K+1,)
    r : ndarray, shape (2K+1,)
        Pearson correlation at each lag.
    peak_lag_ms : float
        Sub-sample peak (parabolic refinement).
    peak_r : float
    t_ns : ndarray
        MoCap sample times of the overlap.
    fluoro_norm, mocap_norm : ndarray
        The normalised signals on ``t_ns`` (before mean-centring), for figure 3.1.
    """

    lags_ms: np.ndarray
    r: np.ndarray
    peak_lag_ms: float
    peak_r: float
    t_ns: np.ndarray = field(repr=False)
    fluoro_norm: np.ndarray = field(repr=False)
    mocap_norm: np.ndarray = field(repr=False)


def cross_correlate(sample_times_ns: np.ndarray, fluoro_heights: np.ndarray, mocap_times_ns: np.ndarray,
                    mocap_z: np.ndarray, *, max_lag_ms: float = 50.0) -> XCorr:
    """Thesis 2.1.2 cross-correlation.

    Parameters
    ----------
    sample_times_ns : ndarray, shape (F,)
        MoCap-clock time of each fluoroscopy sample (its pulse), increasing.
    fluoro_heights : ndarray, shape (F,)
        Marker height in the image (NaN where not found).
    mocap_times_ns, mocap_z : ndarray, shape (M,)
        MoCap frame times and the marker's vertical coordinate (NaN where occluded).
    max_lag_ms : float
        Lags within +-this are evaluated, in whole MoCap samples.

    Notes
    -----
    ``r(k) = corr(F(t_n), Z(t_{n+k}))`` over the overlap; a peak at ``k dt > 0`` means the images
    were taken ``k dt`` after the pulses.
    """
    ts = np.asarray(sample_times_ns, np.int64)
    h = np.asarray(fluoro_heights, float)
    ok = np.isfinite(h)
    if ok.sum() < 4:
        raise ValueError(f"need the marker in at least 4 paired frames, found it in {int(ok.sum())}")
    tm = np.asarray(mocap_times_ns, np.int64)
    z = np.asarray(mocap_z, float)
    okz = np.isfinite(z)
    t0 = int(ts[ok][0])
    spl = CubicSpline((ts[ok] - t0) / NS_PER_S, h[ok])
    sel = okz & (tm >= ts[ok][0]) & (tm <= ts[ok][-1])
    t = tm[sel]
    if t.size < 8:
        raise ValueError("the fluoroscopy and MoCap recordings overlap in fewer than 8 MoCap samples")
    fl = normalise(spl((t - t0) / NS_PER_S))
    mc = normalise(z[sel])
    dt_ms = float(np.median(np.diff(tm))) / NS_PER_MS
    K = int(np.floor(max_lag_ms / dt_ms + 1e-9))
    flc, mcc = fl - fl.mean(), mc - mc.mean()
    lags = np.arange(-K, K + 1)
    r = np.full(lags.size, np.nan)
    for i, k in enumerate(lags):
        a = flc[max(0, -k): flc.size - max(0, k)]
        b = mcc[max(0, k): mcc.size - max(0, -k)] if k >= 0 else mcc[: mcc.size + k]
        if a.size > 3 and a.std() > 0 and b.std() > 0:
            r[i] = float(np.corrcoef(a, b)[0, 1])
    j = int(np.nanargmax(r))
    frac = 0.0
    if 0 < j < r.size - 1 and np.all(np.isfinite(r[j - 1: j + 2])):
        den = r[j - 1] - 2 * r[j] + r[j + 1]
        if den < 0:
            frac = 0.5 * (r[j - 1] - r[j + 1]) / den
    return XCorr(lags * dt_ms, r, float((lags[j] + frac) * dt_ms), float(r[j]), t, fl, mc)


def fit_exposure_offset(sample_times_ns: np.ndarray, fluoro_heights: np.ndarray, mocap_times_ns: np.ndarray,
                        mocap_signal: np.ndarray, *, max_offset_ms: float = 50.0) -> tuple[float, float]:
    """Common exposure offset ``tau`` (ms) with ``h_i ~ a s(t_i + tau) + b``.

    Parameters
    ----------
    sample_times_ns, fluoro_heights : ndarray, shape (F,)
        Pulse time and image height of each paired frame.
    mocap_times_ns, mocap_signal : ndarray, shape (M,)
        The MoCap trajectory the heights follow (Z, or better the marker's projected height when a
        camera calibration is at hand).
    max_offset_ms : float
        Search range.

    Returns
    -------
    (tau_ms, rms)
        The offset and the RMS residual of the affine fit (in height units).
    """
    ts = np.asarray(sample_times_ns, np.int64)
    h = np.asarray(fluoro_heights, float)
    tm = np.asarray(mocap_times_ns, np.int64)
    s = np.asarray(mocap_signal, float)
    okz = np.isfinite(s)
    t0 = int(tm[okz][0])
    spl = CubicSpline((tm[okz] - t0) / NS_PER_S, s[okz])
    lo, hi = (tm[okz][0] - t0) / NS_PER_S, (tm[okz][-1] - t0) / NS_PER_S
    tt = (ts - t0) / NS_PER_S
    ok = np.isfinite(h) & (tt - max_offset_ms / 1e3 >= lo) & (tt + max_offset_ms / 1e3 <= hi)
    if ok.sum() < 4:
        raise ValueError(f"need at least 4 frames inside the MoCap recording, got {int(ok.sum())}")
    tt, hh = tt[ok], h[ok]

    def cost(tau_ms):
        x = spl(tt + tau_ms / 1e3)
        A = np.column_stack([x, np.ones_like(x)])
        coef, *_ = np.linalg.lstsq(A, hh, rcond=None)
        e = A @ coef - hh
        return float(e @ e)

    grid = np.arange(-max_offset_ms, max_offset_ms + 1e-9, 0.5)
    c = np.array([cost(g) for g in grid])
    g0 = grid[int(np.argmin(c))]
    res = minimize_scalar(cost, bounds=(max(g0 - 1.0, -max_offset_ms), min(g0 + 1.0, max_offset_ms)),
                          method="bounded", options={"xatol": 1e-4})
    return float(res.x), float(np.sqrt(res.fun / hh.size))


def fit_r2(fluoro_heights: np.ndarray, rms: float) -> float:
    """Coefficient of determination of the offset fit, from its RMS residual."""
    h = np.asarray(fluoro_heights, float)
    h = h[np.isfinite(h)]
    var = float(np.var(h)) if h.size else 0.0
    return float(1.0 - rms**2 / var) if var > 0 else 0.0


@dataclass(frozen=True)
class SyncAssessment:
    """Everything ``fluo eval sync`` reports (see :mod:`fluo_calib.evaluate_sync`)."""

    timing: dict
    xcorr: XCorr
    exposure_offset_ms: float
    exposure_times_ns: np.ndarray
    pulse_for_frame: np.ndarray
    track: PendulumTrack
    extras: dict = field(default_factory=dict)
