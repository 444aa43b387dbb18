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
5. Polarity check. An exposure pulse is short beside the gap between two exposures (a few ms of every
   66.7 ms at 15 Hz). With estimated thresholds, a channel that sits at its pulse level for more than
   ``MAX_ACTIVE_FRACTION`` of its samples is refused: read with the wrong polarity, an active-low pulse
   train looks like wide pulses whose "rising edges" are the ends of the real pulses, off by the pulse
   width, and nothing else would show it.

Times are ``t0_ns + round(t / rate_hz * NS_PER_S)`` in int64 ns, ``t0_ns`` being the time of sample 0.

A pulse file
------------
Some labs log the exposure times apart from the C3D (the X-ray system's trigger log, a data logger on the
MoCap's sync output). A session then names a CSV file instead of an analog channel (``files.pulses``,
read by :func:`read_pulse_csv`)::

    time_s
    2.5012
    2.5679

* one header row naming the columns; the column ``time_s`` holds the exposure times, other columns
  (a frame number, a comment) are allowed and ignored; comma-separated, UTF-8;
* ``time_s``: seconds on the MoCap clock, the time base of the C3D frame times (frame ``i`` of the file
  is at ``(first_frame + i) / frame_rate_hz`` s, ``first_frame`` counting from 0 as
  :meth:`C3DTrial.frame_times_ns` does), one row per exposure, strictly increasing;
* blank lines and lines starting with ``#`` are skipped.

A row that is not a finite number, a time not greater than the one before (duplicates included: the
file is never reordered) or a file without a single time is refused with the file and the line.
"""

from __future__ import annotations

import csv
from decimal import Decimal, InvalidOperation
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from fluo_common.constants import MAD_TO_SIGMA, NS_PER_S

from .c3d import C3DTrial, read_c3d

if TYPE_CHECKING:
    from fluo_common.session import Session

__all__ = ["MAX_ACTIVE_FRACTION", "POLARITIES", "PULSE_CSV_COLUMN", "PulseCsvError", "detect_pulses", "pulse_levels",
           "pulse_times_from_c3d", "read_pulse_csv", "session_pulse_times"]

#: Pulse polarities: ``"positive"`` (active-high, the rising edge is the exposure; the default) and
#: ``"negative"`` (active-low, e.g. a foot-switch style digital input: the falling edge).
POLARITIES = ("positive", "negative")
#: Largest fraction of the samples at the pulse level (at or above the 50 % level) for a channel read with
#: estimated thresholds; more is refused as a likely wrong polarity (module notes, 5).
MAX_ACTIVE_FRACTION = 0.5
#: The column of a pulse CSV file that holds the exposure times (s, MoCap clock).
PULSE_CSV_COLUMN = "time_s"


class PulseCsvError(ValueError):
    """A pulse CSV file that cannot be read; the message names the file and the line."""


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
    return _levels(_as_signal(signal, polarity), polarity)


def _levels(x: np.ndarray, polarity: str) -> tuple[float, float, float]:
    """:func:`pulse_levels` of ``x``, already flipped for ``polarity`` (named in the hint)."""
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
            other = _other(polarity)
            kind = "an active-low" if other == "negative" else "an active-high"
            hint = (f"; the signal is mostly at its pulse level: {kind} pulse? set polarity='{other}' "
                    f"(pulse_polarity: {other} in session.yaml, --pulse-polarity {other} for fluo info)")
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
        Bad arguments, a flat channel, or (estimated thresholds) a channel at its pulse level for more than
        ``MAX_ACTIVE_FRACTION`` of the time: likely the wrong polarity (module notes, 5).
    """
    x = _as_signal(signal, polarity)
    if not rate_hz > 0:
        raise ValueError(f"rate_hz must be positive, got {rate_hz!r}")
    if min_spacing_s < 0:
        raise ValueError(f"min_spacing_s must be >= 0, got {min_spacing_s!r}")
    if (high is None) != (low is None):
        raise ValueError("give both high and low thresholds, or neither")
    if high is None:
        lo_level, hi_level, _ = _levels(x, polarity)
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
    if high is None:
        active = float(np.mean(x >= mid))
        if active > MAX_ACTIVE_FRACTION:
            raise ValueError(f"the signal is at its pulse level for {100 * active:.0f} % of the samples: pulses "
                             f"longer than the gaps between them, as an active-low channel read as active-high "
                             f"(or the reverse) looks; set polarity='{_other(polarity)}' (pulse_polarity in "
                             f"session.yaml, --pulse-polarity for fluo info) or give the thresholds")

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


def read_pulse_csv(path: str | Path) -> np.ndarray:
    """Exposure times from a pulse CSV file (format in the module notes).

    Parameters
    ----------
    path : str or Path
        The CSV file: a header row with a ``time_s`` column, then one exposure per row.

    Returns
    -------
    ndarray, shape (P,), int64
        Exposure times in ns on the MoCap clock, in file order (strictly increasing, P >= 1).

    Raises
    ------
    PulseCsvError
        A missing or unreadable file, no ``time_s`` column, a row without a finite number in it, a time not
        greater than the previous one, or no time at all; the message names the file and the line.

    Notes
    -----
    Seconds are converted with decimal arithmetic, ``round(time_s * 10**9)`` ns, so a time written with up
    to nine decimals is kept to the nanosecond however large it is.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise PulseCsvError(f"{path}: cannot read the pulse file ({exc.__class__.__name__}: {exc})") from None
    column: int | None = None
    times: list[int] = []
    prev_line = 0
    for line_no, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            continue
        row = [cell.strip() for cell in next(csv.reader([line]))]
        where = f"{path}: line {line_no}"
        if column is None:
            if PULSE_CSV_COLUMN not in row:
                raise PulseCsvError(f"{where}: the header row must name a column {PULSE_CSV_COLUMN!r} "
                                    f"(exposure times, s on the MoCap clock); got {', '.join(map(repr, row))}")
            column = row.index(PULSE_CSV_COLUMN)
            continue
        cell = row[column] if column < len(row) else ""
        try:
            value = Decimal(cell)
        except InvalidOperation:
            value = None
        if value is None or not value.is_finite():
            raise PulseCsvError(f"{where}: {PULSE_CSV_COLUMN} must be a finite number of seconds, got {cell!r}")
        t_ns = int((value * NS_PER_S).to_integral_value())
        if times and t_ns <= times[-1]:
            what = "repeats" if t_ns == times[-1] else "is earlier than"
            raise PulseCsvError(f"{where}: {PULSE_CSV_COLUMN} {cell} {what} the time on line {prev_line}; "
                                f"exposure times must be strictly increasing (the file is never reordered)")
        times.append(t_ns)
        prev_line = line_no
    if column is None:
        raise PulseCsvError(f"{path}: empty pulse file; expected a header row with a column "
                            f"{PULSE_CSV_COLUMN!r} and one exposure time (s) per row")
    if not times:
        raise PulseCsvError(f"{path}: no exposure times below the header row")
    return np.asarray(times, dtype=np.int64)


def session_pulse_times(session: Session, trial: C3DTrial | None = None, *, channel: str | None = None,
                        polarity: str | None = None) -> np.ndarray:
    """The exposure times of a session, from whichever source it names.

    The one place that decides where a session's pulses come from: ``files.pulses`` (a CSV file,
    :func:`read_pulse_csv`) or the C3D analog channel ``pulse_channel`` with ``pulse_polarity``
    (:func:`pulse_times_from_c3d`). The fluoroscopy replay, ``fluo info`` and the evaluations call it.

    Parameters
    ----------
    session : Session
    trial : C3DTrial, optional
        The session's C3D, if already read (read on demand for a channel source).
    channel : str, optional
        Detect on this analog channel instead of the session's source (``fluo info --pulse-channel``).
    polarity : {"positive", "negative"}, optional
        Override the session's ``pulse_polarity`` (applies to a channel only).

    Returns
    -------
    ndarray, shape (P,), int64
        Exposure times in ns on the MoCap clock.

    Raises
    ------
    KeyError
        The channel does not exist in the C3D.
    ValueError
        A flat channel, a bad pulse file (:class:`PulseCsvError`) or a polarity given for a pulse file.
    """
    if channel is None and session.pulses_path is not None:
        if polarity is not None:
            raise ValueError(f"{session.root / 'session.yaml'}: the pulses come from files.pulses "
                             f"({session.pulses_path}); a polarity applies to an analog pulse channel only")
        return read_pulse_csv(session.pulses_path)
    channel = channel if channel is not None else session.pulse_channel
    if trial is None:
        trial = read_c3d(session.c3d_path)
    return pulse_times_from_c3d(trial, channel, polarity=polarity or session.pulse_polarity)


def _other(polarity: str) -> str:
    return POLARITIES[1 - POLARITIES.index(polarity)]


def _as_signal(signal: np.ndarray, polarity: str) -> np.ndarray:
    if polarity not in POLARITIES:
        raise ValueError(f"polarity must be one of {', '.join(POLARITIES)}; got {polarity!r}")
    x = np.asarray(signal, dtype=np.float64)
    if x.ndim != 1:
        raise ValueError(f"signal must be one-dimensional, got shape {x.shape}")
    if x.size < 2:
        raise ValueError(f"signal has {x.size} samples; at least 2 are needed")
    if not np.isfinite(x).all():
        raise ValueError("signal contains NaN or infinite samples")
    return -x if polarity == "negative" else x
