"""Exposure pulses: the X-ray tube sends one electrical pulse per exposure to an analog input of the MoCap.

The times of the rising edges, on the MoCap clock, are the exposure instants that pair every fluoroscopy
frame with the motion capture (thesis, section 2.1.1: "an electrical pulse was sent from the X-ray tube to
the MoCap system at each exposure").

Notes
-----
Detection, for a signal ``x`` sampled at ``rate_hz``:

1. Levels. Unless thresholds are given, the signal's own two levels are estimated robustly: a two-cluster
   split (1-D k-medians, started from the median and the maximum) gives the baseline ``L`` and the pulse
   plateau ``H``. Ramp samples and noise hardly move medians. A channel whose plateau is not clearly
   above the baseline noise (``H - L < 10 sigma``, ``sigma`` = ``MAD_TO_SIGMA`` x MAD of the baseline) is refused as
   flat rather than producing noise "pulses".
2. Hysteresis. The detector arms when ``x <= low`` and fires when ``x >= high`` (defaults ``low = L +
   0.3 (H - L)``, ``high = L + 0.7 (H - L)``), so noise around one threshold cannot double-count. A
   signal that starts inside a pulse contributes no edge for it (its rising edge was not recorded).
3. Sub-sample timing. The edge time is the crossing of the 50 % level ``m = (low + high) / 2`` (with the
   default thresholds exactly ``(L + H) / 2``), linearly interpolated between the two samples around
   the last upward crossing of ``m`` before the detector fired: ``t = j + (m - x_j) / (x_{j+1} - x_j)``
   samples. For a linear ramp this is exact; noise of standard deviation ``s`` on a ramp of slope ``g``
   per sample adds an error of about ``s / g`` samples.
4. Minimum spacing. An edge closer than ``min_spacing_s`` to the previous accepted one is a bounce or a
   glitch and is dropped (15 Hz exposures are 66.7 ms apart; the default is 20 ms).

Times are ``t0_ns + round(t / rate_hz * NS_PER_S)`` in int64 ns, ``t0_ns`` being the time of sample 0.
"""

from __future__ import annotations

import numpy as np

from fluo_common.constants import MAD_TO_SIGMA, NS_PER_S

from .c3d import C3DTrial

__all__ = ["detect_pulses", "pulse_levels", "pulse_times_from_c3d"]

_POLARITIES = ("positive", "negative")


def pulse_levels(signal: np.ndarray, *, polarity: str = "positive") -> tuple[float, float, float]:
    """Robust baseline and plateau levels of a pulse signal.

    Parameters
    ----------
    signal : ndarray, shape (S,)
    polarity : {"positive", "negative"}
        ``"negative"`` for an active-low pulse; the levels are then those of ``-signal``.

    Returns
    -------
    low_level, high_level, noise : float
        Baseline, plateau (in the units of ``signal``, of ``-signal`` for negative polarity) and the
        baseline noise standard deviation (``MAD_TO_SIGMA`` x MAD).

    Raises
    ------
    ValueError
        A flat channel, or one without a plateau clearly above the baseline noise.
    """
    x = _as_signal(signal, polarity)
    if float(np.ptp(x)) == 0.0:
        raise ValueError(f"flat channel: every sample is {x[0]:g}; no pulses can be detected")
    lo, hi = float(np.median(x)), float(np.max(x))
    for _ in range(20):
        upper = x > 0.5 * (lo + hi)
        if upper.all() or not upper.any():
            break
        new_lo, new_hi = float(np.median(x[~upper])), float(np.median(x[upper]))
        if new_lo == lo and new_hi == hi:
            break
        lo, hi = new_lo, new_hi
    base = x[x <= 0.5 * (lo + hi)]
    noise = MAD_TO_SIGMA * float(np.median(np.abs(base - np.median(base)))) if base.size else 0.0
    if not hi - lo > max(10.0 * noise, 1e-12 * max(abs(lo), abs(hi), 1.0)):
        hint = ""
        if float(np.median(x)) - float(np.min(x)) > 10.0 * max(noise, 1e-12):
            hint = "; the signal is mostly high: an active-low pulse (polarity='negative')?"
        raise ValueError(f"flat channel: no pulse level stands out of the noise (baseline {lo:g}, "
                         f"plateau {hi:g}, noise {noise:g}){hint}")
    return lo, hi, noise


def detect_pulses(
    signal: np.ndarray,
    rate_hz: float,
    t0_ns: int = 0,
    *,
    high: float | None = None,
    low: float | None = None,
    min_spacing_s: float = 0.02,
    polarity: str = "positive",
) -> np.ndarray:
    """Rising-edge times of the pulses of an analog signal.

    Parameters
    ----------
    signal : ndarray, shape (S,)
        Analog samples (any unit).
    rate_hz : float
        Sampling rate.
    t0_ns : int
        Time of sample 0 (ns on the MoCap clock).
    high, low : float, optional
        Hysteresis thresholds in the units of ``signal``; give both or neither (default: 70 % and 30 %
        of the way from the estimated baseline to the plateau, see the module notes). With negative
        polarity give them as they appear in ``signal`` (``high`` is then the lower value).
    min_spacing_s : float
        Edges closer than this to the previous accepted edge are dropped.
    polarity : {"positive", "negative"}
        ``"negative"`` detects the falling edges of an active-low pulse.

    Returns
    -------
    ndarray, shape (P,), int64
        Edge times in ns.

    Raises
    ------
    ValueError
        Bad arguments or a flat channel.
    """
    x = _as_signal(signal, polarity)
    if not rate_hz > 0:
        raise ValueError(f"rate_hz must be positive, got {rate_hz!r}")
    if min_spacing_s < 0:
        raise ValueError(f"min_spacing_s must be >= 0, got {min_spacing_s!r}")
    if (high is None) != (low is None):
        raise ValueError("give both high and low thresholds, or neither")
    if high is None:
        lo_level, hi_level, _ = pulse_levels(x)
        span = hi_level - lo_level
        hi_thr, lo_thr = lo_level + 0.7 * span, lo_level + 0.3 * span
    else:
        hi_thr, lo_thr = float(high), float(low)
        if polarity == "negative":
            hi_thr, lo_thr = -hi_thr, -lo_thr
        if not hi_thr > lo_thr:
            raise ValueError(f"the high threshold must exceed the low one (in the pulse direction); "
                             f"got high={high!r}, low={low!r}")
    mid = 0.5 * (hi_thr + lo_thr)

    # State per sample: 1 above high, 0 below low, carried forward through the band between.
    state = np.full(x.shape, -1, dtype=np.int8)
    state[x >= hi_thr] = 1
    state[x <= lo_thr] = 0
    defined = state >= 0
    if not defined.any():
        return np.zeros(0, dtype=np.int64)
    idx = np.where(defined, np.arange(x.size), 0)
    np.maximum.accumulate(idx, out=idx)
    first_defined = int(np.argmax(defined))
    idx[:first_defined] = first_defined
    state = state[idx]
    fire = np.flatnonzero((state[1:] == 1) & (state[:-1] == 0)) + 1

    # Last sample below the 50 % level at or before each firing sample; x[j + 1] >= mid by construction.
    below = np.where(x < mid, np.arange(x.size), -1)
    np.maximum.accumulate(below, out=below)
    j = below[fire]
    j = j[j >= 0]
    x0, x1 = x[j], x[j + 1]
    t_samples = j + (mid - x0) / (x1 - x0)

    keep: list[float] = []
    min_gap = min_spacing_s * rate_hz
    for t in t_samples:
        if not keep or t - keep[-1] >= min_gap:
            keep.append(float(t))
    offsets = np.round(np.asarray(keep, dtype=np.float64) * (NS_PER_S / rate_hz)).astype(np.int64)
    return np.int64(t0_ns) + offsets


def pulse_times_from_c3d(trial: C3DTrial, channel: str, **kwargs) -> np.ndarray:
    """Exposure-pulse times (int64 ns, MoCap clock) from analog channel ``channel`` of a C3D trial.

    Keyword arguments go to :func:`detect_pulses`.

    Raises
    ------
    KeyError
        The channel does not exist (the message lists those that do).
    ValueError
        A flat channel; the message names the file and the channel.
    """
    samples = trial.analog_channel(channel)
    times = trial.analog_times_ns()
    try:
        return detect_pulses(samples, float(trial.analog_rate_hz), int(times[0]) if times.size else 0, **kwargs)
    except ValueError as exc:
        raise ValueError(f"{trial.path}: analog channel {channel!r}: {exc}") from None


def _as_signal(signal: np.ndarray, polarity: str) -> np.ndarray:
    if polarity not in _POLARITIES:
        raise ValueError(f"polarity must be one of {', '.join(_POLARITIES)}; got {polarity!r}")
    x = np.asarray(signal, dtype=np.float64)
    if x.ndim != 1:
        raise ValueError(f"signal must be one-dimensional, got shape {x.shape}")
    if x.size < 2:
        raise ValueError(f"signal has {x.size} samples; at least 2 are needed")
    if not np.isfinite(x).all():
        raise ValueError("signal contains NaN or infinite samples")
    return -x if polarity == "negative" else x
