"""Pairing fluoroscopy images with their exposure pulses, and markers at an exposure instant (ROS-free).

Two clocks
----------
Images are stamped on the fluoroscope's own clock ``t_f`` and carry their acquisition index (with gaps
where frames were dropped). Exposure pulses are detected in a C3D analog channel and stamped on the
MoCap clock ``t_m`` (some are dropped, some are spurious, all jitter a little). The two clocks are
related by an offset and a drift::

    t_m = a + (1 + d) * t_f

with ``a`` up to many seconds (the fluoroscope clock starts at its own zero or at its acquisition time)
and ``|d|`` up to ~100 ppm.

Algorithm (:class:`PulseImageSynchronizer`)
-------------------------------------------
1. *Lock.* With the first ``lock_images`` images and the first ``lock_images + lock_extra_pulses``
   pulses, every (image, pulse) pair proposes an offset ``a = t_m - t_f``. Each hypothesis is scored by
   the number of lock images that find a distinct pulse within ``tolerance_fraction`` of the frame
   period (a RANSAC-style consensus). The best score wins; on a tie, a clearly smaller residual wins,
   then the earliest offset (the first image pairs with the earliest pulse that explains it). The
   winner's inliers give the first least-squares estimate of ``a`` and ``d``.
2. *Assign.* Images are decided in arrival (acquisition) order. An image is decided once the MoCap side
   has advanced past its predicted exposure instant plus the tolerance (a later pulse, or a watermark
   given with :meth:`PulseImageSynchronizer.advance`), so every pulse that could belong to it has been
   seen. It takes the closest unclaimed pulse within the tolerance (one-to-one); the clock model is then
   refined by least squares over every pair so far (drift clipped to ``max_drift_ppm``).
3. *Report.* An image without a pulse and a pulse that no later image can claim are emitted as
   :class:`UnpairedImage` / :class:`UnpairedPulse` events: nothing is dropped silently.

Streaming and offline give the same answer: the lock uses a fixed set of samples (the first images and
pulses, not "whatever arrived so far"), and an image is decided only when every pulse that could belong
to it is known, so the interleaving of the two streams does not change any decision.
:func:`pair_offline` is the same machine fed everything at once.

Limits (documented, not hidden): with perfectly regular timing on both clocks, a dropped *first* pulse
is indistinguishable from a fluoroscope that started one exposure later (each explains every image but
one: the first or the last). The lock then prefers the earliest offset (first image with the earliest
pulse that fits), and :meth:`PulseImageSynchronizer.finish` sets ``ambiguous`` when the clock shifted
by one frame period either way would pair as many images. Exposure jitter that both clocks see
resolves it through the residual.

Markers (:class:`MarkerBuffer`)
-------------------------------
Markers at the exposure instant follow the project's one rule, :mod:`fluo_common.markers` (linear
between the bracketing visible samples when at most ``max_gap_ns`` apart, else absent; never
extrapolated): the buffer keeps the recent frames and applies :func:`fluo_common.markers.markers_at` to
the few around the instant, so streaming and the offline evaluations agree.
"""

from __future__ import annotations

import bisect
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fluo_common.constants import MAD_TO_SIGMA, NS_PER_MS, NS_PER_S
from fluo_common.markers import DEFAULT_MAX_GAP_NS, markers_at, window_bounds

__all__ = [
    "ClockModel",
    "MarkerBuffer",
    "Paired",
    "PairingResult",
    "PulseImageSynchronizer",
    "SyncConfig",
    "UnpairedImage",
    "UnpairedPulse",
    "estimate_frame_period_ns",
    "pair_offline",
]


# ---------------------------------------------------------------- configuration and results
@dataclass(frozen=True)
class SyncConfig:
    """Every default of the pairing in one place.

    Attributes
    ----------
    frame_period_ns : int or None
        Nominal fluoroscopy frame period; None = estimated from the lock images' stamps and indices.
    tolerance_fraction : float
        A pulse pairs with an image when within this fraction of the frame period of its predicted
        exposure instant (0.3 of 66.7 ms = 20 ms: far above pulse jitter, far below half a period).
    lock_images : int
        Images used to lock the clock model.
    lock_extra_pulses : int
        The lock also waits for ``lock_images + lock_extra_pulses`` pulses (room for spurious ones).
    max_pending_images : int
        Bounded look-ahead: when more images wait undecided, the oldest is decided with what is known.
    max_drift_ppm : float
        Drift estimates are clipped to this magnitude (early fits over short spans are noisy).
    drift_prior_ppm : float
        Spread of the drift prior: the least-squares drift is shrunk towards 0 as a ridge
        regression with this standard deviation (a few pulses over a short span say little).
    sigma_factor : float
        Once locked, a pulse pairs only within ``sigma_factor`` robust standard deviations of the
        residuals seen at the lock (at least ``min_tolerance_ns``, at most the wide tolerance): a
        spurious pulse near a dropped one is then rarely taken for it.
    min_tolerance_ns : int
        Floor of that tight tolerance.
    """

    frame_period_ns: int | None = None
    tolerance_fraction: float = 0.3
    lock_images: int = 16
    lock_extra_pulses: int = 8
    max_pending_images: int = 64
    max_drift_ppm: float = 500.0
    drift_prior_ppm: float = 200.0
    sigma_factor: float = 8.0
    min_tolerance_ns: int = 2_000_000

    def __post_init__(self) -> None:
        if self.frame_period_ns is not None and self.frame_period_ns <= 0:
            raise ValueError(f"frame_period_ns must be positive, got {self.frame_period_ns}")
        if not 0.0 < self.tolerance_fraction < 0.5:
            raise ValueError(f"tolerance_fraction must be in (0, 0.5), got {self.tolerance_fraction}")
        if self.lock_images < 2:
            raise ValueError(f"lock_images must be at least 2, got {self.lock_images}")
        if self.lock_extra_pulses < 0:
            raise ValueError(f"lock_extra_pulses must be >= 0, got {self.lock_extra_pulses}")
        if self.max_pending_images < 1:
            raise ValueError(f"max_pending_images must be >= 1, got {self.max_pending_images}")
        if self.max_drift_ppm < 0:
            raise ValueError(f"max_drift_ppm must be >= 0, got {self.max_drift_ppm}")


@dataclass(frozen=True)
class ClockModel:
    """``t_m = offset_ns + (1 + drift) * t_f`` (integer ns in, integer ns out).

    Stored relative to a reference fluoroscope instant for numerical conditioning.
    """

    ref_f_ns: int
    ref_m_ns: float
    drift: float

    def to_mocap_ns(self, t_f_ns: int) -> int:
        return round(self.ref_m_ns + (1.0 + self.drift) * (int(t_f_ns) - self.ref_f_ns))

    @property
    def offset_ns(self) -> float:
        """``a`` of the model: the MoCap time of fluoroscope time zero."""
        return self.ref_m_ns - (1.0 + self.drift) * self.ref_f_ns

    @property
    def offset_ms(self) -> float:
        return self.offset_ns / NS_PER_MS

    @property
    def drift_ppm(self) -> float:
        return self.drift * 1e6


@dataclass(frozen=True)
class Paired:
    """Image ``image_index`` was exposed at ``exposure_ns`` (MoCap clock), pulse ``pulse_index``."""

    image_index: int
    pulse_index: int
    exposure_ns: int
    image_stamp_ns: int
    residual_ns: int
    payload: Any = field(default=None, repr=False, compare=False)


@dataclass(frozen=True)
class UnpairedImage:
    """No pulse explains image ``image_index``; ``predicted_ns`` is its estimated exposure (or None)."""

    image_index: int
    image_stamp_ns: int
    predicted_ns: int | None
    reason: str
    payload: Any = field(default=None, repr=False, compare=False)


@dataclass(frozen=True)
class UnpairedPulse:
    """Pulse ``pulse_index`` at ``stamp_ns`` (MoCap clock) belongs to no image."""

    pulse_index: int
    stamp_ns: int
    reason: str


@dataclass(frozen=True)
class PairingResult:
    """What :func:`pair_offline` (or a flushed synchronizer) found."""

    pairs: list[Paired]
    unpaired_images: list[UnpairedImage]
    unpaired_pulses: list[UnpairedPulse]
    clock: ClockModel | None
    ambiguous: bool
    reason: str

    @property
    def ok(self) -> bool:
        return self.clock is not None

    def pair_map(self) -> dict[int, int]:
        """image index -> pulse index."""
        return {p.image_index: p.pulse_index for p in self.pairs}


def estimate_frame_period_ns(indices: np.ndarray, stamps_ns: np.ndarray) -> int | None:
    """Median of ``Δt / Δindex`` over consecutive images (gaps in the indices are allowed).

    Returns None when fewer than two images have distinct indices and increasing stamps.
    """
    idx = np.asarray(indices, dtype=np.int64)
    t = np.asarray(stamps_ns, dtype=np.int64)
    if idx.size < 2:
        return None
    di = np.diff(idx)
    dt = np.diff(t)
    ok = (di > 0) & (dt > 0)
    if not np.any(ok):
        return None
    return round(float(np.median(dt[ok] / di[ok])))


# ---------------------------------------------------------------- the synchronizer
@dataclass
class _Image:
    index: int
    t_f: int
    payload: Any


@dataclass
class _Pulse:
    index: int
    t_m: int
    claimed: bool = False
    decided: bool = False


class PulseImageSynchronizer:
    """Streaming image <-> pulse pairing with a bounded look-ahead (see the module docstring).

    Feed :meth:`add_image` (acquisition order) and :meth:`add_pulse` (time order) as messages arrive,
    optionally :meth:`advance` with a MoCap-clock watermark (everything on the MoCap side up to that
    instant has been seen), call :meth:`finish` at the end of the streams. Each call returns the
    events it decided, in decision order: :class:`Paired`, :class:`UnpairedImage`,
    :class:`UnpairedPulse`.

    Parameters
    ----------
    config : SyncConfig
    """

    def __init__(self, config: SyncConfig | None = None):
        self.config = config or SyncConfig()
        self._images: deque[_Image] = deque()  # undecided, in arrival order
        self._lock_images: list[_Image] = []  # first images (kept for the lock)
        self._pulses: list[_Pulse] = []  # every pulse not yet decided (time order)
        self._lock_pulses: list[tuple[int, int]] = []
        self._n_images = 0
        self._watermark_ns: int | None = None
        self._finished = False
        self.clock: ClockModel | None = None
        self.period_ns: int | None = self.config.frame_period_ns
        self.ambiguous = False
        self.lock_reason = "waiting for data"
        self._y0 = 0.0
        self._sigma_ns: float | None = None  # robust residual spread at the lock
        self._lock_n = self.config.lock_images  # lock window; grows (deterministically) on a tie
        self._all_t_f: list[int] = []  # every timed image and pulse, for the final ambiguity check
        self._all_t_m: list[int] = []
        self._all_idx: list[int] = []
        self._last_image_index: int | None = None
        self._last_t_f: int | None = None
        self._last_predicted: int | None = None
        # least squares sums over pairs: x = t_f - ref_f [s], y = t_m - y0 - (t_f - ref_f) [ns]
        self._sx = self._sy = self._sxx = self._sxy = 0.0
        self._n = 0
        self.n_pairs = 0
        self.n_unpaired_images = 0
        self.n_unpaired_pulses = 0
        self.n_late_pulses = 0
        self.max_abs_residual_ns = 0

    # ------------------------------------------------------------ input
    def add_image(self, index: int, stamp_ns: int, payload: Any = None) -> list:
        """An image with its acquisition ``index`` and its stamp on the fluoroscope clock."""
        index, stamp_ns = int(index), int(stamp_ns)
        if self._finished:
            raise RuntimeError("add_image after finish()")
        if self._last_image_index is not None and index <= self._last_image_index:
            ev = UnpairedImage(index, stamp_ns, None,
                               f"acquisition index {index} not after {self._last_image_index} "
                               "(duplicate or out of order)", payload)
            self.n_unpaired_images += 1
            return [ev]
        if self._last_t_f is not None and stamp_ns <= self._last_t_f:
            ev = UnpairedImage(index, stamp_ns, None,
                               f"stamp {stamp_ns} ns not after the previous image's {self._last_t_f} ns",
                               payload)
            self.n_unpaired_images += 1
            return [ev]
        self._last_image_index, self._last_t_f = index, stamp_ns
        img = _Image(index, stamp_ns, payload)
        self._images.append(img)
        if len(self._lock_images) < 3 * self.config.lock_images:
            self._lock_images.append(img)
        self._n_images += 1
        self._all_t_f.append(stamp_ns)
        self._all_idx.append(index)
        return self._step()

    def add_pulse(self, index: int, stamp_ns: int) -> list:
        """A pulse with its index in the C3D pulse list and its stamp on the MoCap clock."""
        index, stamp_ns = int(index), int(stamp_ns)
        if self._finished:
            raise RuntimeError("add_pulse after finish()")
        if self.clock is not None and self._last_predicted is not None and stamp_ns < (
            self._last_predicted - self._tol()
        ):
            # arrived after every image that could have claimed it was decided
            self.n_late_pulses += 1
            self.n_unpaired_pulses += 1
            return [UnpairedPulse(index, stamp_ns, "arrived after the images around it were decided")]
        bisect.insort(self._pulses, _Pulse(index, stamp_ns), key=lambda p: p.t_m)
        if len(self._lock_pulses) < 3 * self.config.lock_images + self.config.lock_extra_pulses:
            self._lock_pulses.append((index, stamp_ns))
        self._all_t_m.append(stamp_ns)
        self._bump_watermark(stamp_ns)
        return self._step()

    def advance(self, watermark_ns: int) -> list:
        """Everything on the MoCap clock up to ``watermark_ns`` has been delivered."""
        self._bump_watermark(int(watermark_ns))
        return self._step()

    def finish(self) -> list:
        """End of both streams: decide everything still waiting."""
        self._finished = True
        return self._step()

    @property
    def pending_images(self) -> int:
        return len(self._images)

    @property
    def locked(self) -> bool:
        return self.clock is not None

    def _bump_watermark(self, t: int) -> None:
        if self._watermark_ns is None or t > self._watermark_ns:
            self._watermark_ns = t

    def _tol(self) -> int:
        """Pairing tolerance: wide before the lock, tight (from the residual spread) after it."""
        wide = int(self.config.tolerance_fraction * (self.period_ns or 0))
        if self._sigma_ns is None:
            return wide
        tight = max(self.config.min_tolerance_ns, int(self.config.sigma_factor * self._sigma_ns))
        return min(wide, tight)

    # ------------------------------------------------------------ machine
    def _step(self) -> list:
        out: list = []
        if self.clock is None:
            if not self._ready_to_lock():
                c = self.config
                self.lock_reason = (
                    f"waiting for {self._lock_n} images and {self._lock_n + c.lock_extra_pulses} pulses "
                    f"({len(self._lock_images)} and {len(self._lock_pulses)} so far)")
                # bounded look-ahead even without a lock (e.g. no pulses at all): report the oldest
                while len(self._images) > self.config.max_pending_images:
                    img = self._images.popleft()
                    self.n_unpaired_images += 1
                    out.append(UnpairedImage(img.index, img.t_f, None,
                                             "clock not locked yet (" + self.lock_reason + ")",
                                             img.payload))
                return out
            self._lock()
            if self.clock is None:  # no usable model
                if self._finished:
                    while self._images:
                        img = self._images.popleft()
                        self.n_unpaired_images += 1
                        out.append(UnpairedImage(img.index, img.t_f, None, self.lock_reason, img.payload))
                    out += self._release_pulses(None)
                return out
        while self._images:
            img = self._images[0]
            predicted = self.clock.to_mocap_ns(img.t_f)
            tol = self._tol()
            known = self._watermark_ns is not None and self._watermark_ns >= predicted + tol
            if not (known or self._finished or len(self._images) > self.config.max_pending_images):
                break
            self._images.popleft()
            out += self._release_pulses(predicted - tol)
            out.append(self._decide(img, predicted, tol))
            self._last_predicted = predicted
        if self._finished and not self._images:
            out += self._release_pulses(None)
            self.ambiguous = self._shifted_explains_as_much()
        return out

    def _shifted_explains_as_much(self) -> bool:
        """Would the clock shifted by one frame period either way explain as much (images, then
        pulses of dropped frames)?"""
        if self.clock is None or not self._all_t_f or not self._all_t_m or self.n_pairs == 0:
            return False
        slots, virtual = self._slots(self._all_idx, np.array(self._all_t_f, dtype=np.int64))
        t_m = np.sort(np.array(self._all_t_m, dtype=np.int64))
        pred = np.array([self.clock.to_mocap_ns(t) for t in slots], dtype=np.int64)
        tol = self._tol()
        here = self._score(pred, t_m, 0, tol, virtual)[:2]
        for shift in (-self.period_ns, self.period_ns):
            alt = self._score(pred, t_m, shift, tol, virtual)[:2]
            if alt >= here:
                return True
        return False

    def _ready_to_lock(self) -> bool:
        c = self.config
        if self._finished:
            return True
        return len(self._lock_images) >= self._lock_n and len(self._lock_pulses) >= (
            self._lock_n + c.lock_extra_pulses
        )

    def _lock(self) -> None:
        imgs = self._lock_images[: self._lock_n]
        pulses = self._lock_pulses[: self._lock_n + self.config.lock_extra_pulses]
        if self.period_ns is None:
            self.period_ns = estimate_frame_period_ns(
                np.array([i.index for i in imgs]), np.array([i.t_f for i in imgs])
            )
            if self.period_ns is None and len(pulses) >= 2:
                self.period_ns = int(np.median(np.diff([p[1] for p in pulses])))
        if self.period_ns is None or self.period_ns <= 0:
            self.lock_reason = "cannot lock: the frame period is unknown (fewer than two timed images)"
            return
        if not imgs or not pulses:
            self.lock_reason = (f"cannot lock: {len(imgs)} images and {len(pulses)} pulses "
                                "(no pulses: is the pulse channel right?)")
            return
        tol = self._tol()
        t_f = np.array([i.t_f for i in imgs], dtype=np.int64)
        t_m = np.array([p[1] for p in pulses], dtype=np.int64)
        slots, virtual = self._slots([i.index for i in imgs], t_f, limit=self.config.lock_extra_pulses)
        offsets = sorted({int(tm - tf) for tf in t_f for tm in t_m})
        # hypotheses seeded by every (image, pulse) pair, closer ones merged; each is re-centred
        hyps: list[tuple[int, int, float, int]] = []  # (image inliers, slot inliers, spread_ns, offset)
        seen: list[int] = []
        for a in offsets:
            if seen and a - seen[-1] < tol // 4:
                continue
            seen.append(a)
            hyps.append(self._score(slots, t_m, a, tol, virtual))
        hyps.sort(key=lambda h: (-h[0], -h[1], h[3]))
        best_n, best_v = hyps[0][0], hyps[0][1]
        if best_n < 2 and not (self._finished and best_n >= 1):
            self.lock_reason = (f"cannot lock: no clock offset explains more than {best_n} of "
                                f"{len(imgs)} images with {len(pulses)} pulses")
            return
        # second pass with the tight tolerance the winner's residual spread allows; ranked by what a
        # hypothesis explains (images + pulses of dropped frames) minus the on-grid pulses it leaves
        # before acquisition index 0 (no exposure happened before the first one)
        sigma = max(MAD_TO_SIGMA * hyps[0][2], 10_000.0) if np.isfinite(hyps[0][2]) else None
        if sigma is not None:
            tight = min(tol, max(self.config.min_tolerance_ns, int(self.config.sigma_factor * sigma)))
            first_idx, first_t = imgs[0].index, int(t_f[0])
            pre_t = first_t + (np.arange(-self.config.lock_extra_pulses, 0) - first_idx) * int(self.period_ns)

            def rank(h):
                pre = len(self._assign(pre_t, t_m, h[3], tight))
                return (-(h[0] + h[1] - pre), -h[0], h[3])

            rescored = [self._score(slots, t_m, h[3], tight, virtual) for h in hyps[: 4 * len(imgs)]]
            rescored.sort(key=rank)
            if rescored and rescored[0][0] >= 2:
                hyps = rescored
                best_n, best_v = hyps[0][0], hyps[0][1]
                best_rank = rank(hyps[0])[:2]
                tol = tight
                tied = [h for h in hyps if rank(h)[:2] == best_rank]
            else:
                tied = [h for h in hyps if h[0] == best_n and h[1] == best_v]
        else:
            tied = [h for h in hyps if h[0] == best_n and h[1] == best_v]
        # distinct hypotheses (offsets at least a tolerance apart), earliest first
        distinct: list[tuple[int, int, float, int]] = []
        for h in tied:
            if all(abs(h[3] - d[3]) > tol for d in distinct):
                distinct.append(h)
        best = distinct[0]
        for h in distinct[1:]:
            # a clearly smaller residual spread beats the earlier offset
            if h[2] < 0.5 * best[2] and best[2] - h[2] > 200_000:
                best = h
        if (len(distinct) > 1 and best is distinct[0] and not self._finished
                and self._lock_n + self.config.lock_images // 2 <= 3 * self.config.lock_images):
            # a tie between offsets a frame period apart: look at more data before choosing
            self._lock_n += self.config.lock_images // 2
            self._sigma_ns = None
            self.lock_reason = f"tie between clock offsets; widening the lock window to {self._lock_n} images"
            return
        a = best[3]
        self.clock = ClockModel(ref_f_ns=int(t_f[0]), ref_m_ns=float(t_f[0] + a), drift=0.0)
        self._y0 = float(t_f[0] + a)
        self._sigma_ns = sigma
        self.lock_reason = f"locked on {best_n} of {len(imgs)} images"

    def _slots(self, indices: list[int], t_f: np.ndarray, *, limit: int | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
        """Fluoroscope times of every exposure from acquisition index 0 to the last image: the images'
        own stamps, and for missing indices (dropped frames, whose pulses still exist) the time the
        frame period puts them at. Returns (times, is_virtual), sorted. ``limit`` caps the virtual
        slots before the first image."""
        idx = np.asarray(indices, dtype=np.int64)
        have = set(idx.tolist())
        start = 0 if limit is None else max(0, int(idx[0]) - int(limit))
        missing = np.array([n for n in range(start, int(idx[-1]) + 1) if n not in have], dtype=np.int64)
        t_v = int(t_f[0]) + (missing - int(idx[0])) * int(self.period_ns)
        times = np.concatenate([np.asarray(t_f, dtype=np.int64), t_v.astype(np.int64)])
        virt = np.concatenate([np.zeros(len(t_f), bool), np.ones(missing.size, bool)])
        order = np.argsort(times, kind="stable")
        return times[order], virt[order]

    @staticmethod
    def _assign(t_f: np.ndarray, t_m: np.ndarray, a: int, tol: int) -> list[tuple[int, int]]:
        """(slot, residual) of offset ``a``: one-to-one, closest pairs first, within ``tol``."""
        pred = t_f + a
        j = np.searchsorted(t_m, pred)
        cands = []
        for k, (p, jj) in enumerate(zip(pred, j, strict=True)):
            for q in (jj - 1, jj):
                if 0 <= q < t_m.size and abs(int(t_m[q]) - int(p)) <= tol:
                    cands.append((abs(int(t_m[q]) - int(p)), k, int(q)))
        cands.sort()
        used_i, used_p, res = set(), set(), []
        for _, k, q in cands:
            if k in used_i or q in used_p:
                continue
            used_i.add(k)
            used_p.add(q)
            res.append((k, int(t_m[q]) - int(pred[k])))
        return res

    @classmethod
    def _score(cls, t_f: np.ndarray, t_m: np.ndarray, a: int, tol: int, virtual: np.ndarray | None = None
               ) -> tuple[int, int, float, int]:
        """Image inliers, virtual-slot inliers, robust spread (median absolute deviation, ns) of offset
        ``a``, and the offset re-centred on its inliers (repeatedly, so a hypothesis seeded by a
        spurious pulse settles on the real ones)."""
        virtual = np.zeros(t_f.size, bool) if virtual is None else virtual
        for _ in range(3):
            res = cls._assign(t_f, t_m, a, tol)
            if not res:
                return 0, 0, float("inf"), a
            shift = round(float(np.median([r for _, r in res])))
            if shift == 0:
                break
            a += shift
        res = cls._assign(t_f, t_m, a, tol)
        if not res:
            return 0, 0, float("inf"), a
        r = np.asarray([r for _, r in res], dtype=float)
        n_virtual = int(sum(bool(virtual[k]) for k, _ in res))
        return len(res) - n_virtual, n_virtual, float(np.median(np.abs(r - np.median(r)))), a

    def _decide(self, img: _Image, predicted: int, tol: int):
        best = None
        lo = bisect.bisect_left(self._pulses, predicted - tol, key=lambda p: p.t_m)
        for p in self._pulses[lo:]:
            if p.t_m > predicted + tol:
                break
            if p.claimed:
                continue
            r = p.t_m - predicted
            if best is None or abs(r) < abs(best.t_m - predicted):
                best = p
        if best is None:
            self.n_unpaired_images += 1
            return UnpairedImage(img.index, img.t_f, predicted,
                                 f"no pulse within {tol / NS_PER_MS:.1f} ms of the predicted exposure",
                                 img.payload)
        best.claimed = True
        residual = best.t_m - predicted
        self.max_abs_residual_ns = max(self.max_abs_residual_ns, abs(residual))
        self._refit(img.t_f, best.t_m, residual, tol)
        self.n_pairs += 1
        return Paired(img.index, best.index, best.t_m, img.t_f, residual, img.payload)

    def _refit(self, t_f: int, t_m: int, residual: int, tol: int) -> None:
        if abs(residual) > tol / 2:  # keep doubtful pairs out of the clock estimate
            return
        c = self.clock
        x = (t_f - c.ref_f_ns) / NS_PER_S
        y = t_m - self._y0 - (t_f - c.ref_f_ns)  # deviation from a unit slope [ns]
        self._sx += x
        self._sy += y
        self._sxx += x * x
        self._sxy += x * y
        self._n += 1
        n = self._n
        var = self._sxx - self._sx * self._sx / n
        span_s = np.sqrt(max(var, 0.0) / n)
        if n >= 3 and span_s > 0.05:
            # ridge: prior drift 0 with spread drift_prior_ppm; residual spread from the lock
            sig_r = self._sigma_ns or 100_000.0
            lam = (sig_r / (self.config.drift_prior_ppm * 1e-6 * NS_PER_S)) ** 2  # s^2
            slope = (self._sxy - self._sx * self._sy / n) / (var + lam)  # ns per s
            drift = float(np.clip(slope / NS_PER_S, -self.config.max_drift_ppm * 1e-6,
                                  self.config.max_drift_ppm * 1e-6))
        else:
            drift = 0.0
        intercept = (self._sy - drift * NS_PER_S * self._sx) / n
        self.clock = ClockModel(ref_f_ns=c.ref_f_ns, ref_m_ns=self._y0 + intercept, drift=drift)

    def _release_pulses(self, before_ns: int | None) -> list:
        """Decide pulses that no remaining image can claim (all when ``before_ns`` is None)."""
        out = []
        keep = []
        for p in self._pulses:
            if before_ns is None or p.t_m < before_ns:
                if not p.claimed:
                    self.n_unpaired_pulses += 1
                    out.append(UnpairedPulse(p.index, p.t_m, "no image exposed at this pulse"))
            else:
                keep.append(p)
        self._pulses = keep
        return out

    def stats(self) -> dict:
        """Counters and the clock estimate, for status and summaries."""
        c = self.clock
        return {
            "locked": c is not None,
            "lock": self.lock_reason,
            "ambiguous": self.ambiguous,
            "pairs": self.n_pairs,
            "unpaired_images": self.n_unpaired_images,
            "unpaired_pulses": self.n_unpaired_pulses,
            "late_pulses": self.n_late_pulses,
            "pending_images": len(self._images),
            "frame_period_ms": None if self.period_ns is None else self.period_ns / NS_PER_MS,
            "clock_offset_ms": None if c is None else c.offset_ms,
            "clock_drift_ppm": None if c is None else c.drift_ppm,
            "max_abs_residual_ms": self.max_abs_residual_ns / NS_PER_MS,
        }


def pair_offline(
    image_indices, image_stamps_ns, pulse_stamps_ns, *, pulse_indices=None, config: SyncConfig | None = None
) -> PairingResult:
    """Pair a whole recording at once (the same machine as streaming, fed everything).

    Parameters
    ----------
    image_indices : array_like, shape (F,)
        Acquisition indices, increasing (gaps allowed).
    image_stamps_ns : array_like, shape (F,)
        Image stamps on the fluoroscope clock.
    pulse_stamps_ns : array_like, shape (P,)
        Pulse stamps on the MoCap clock.
    pulse_indices : array_like, shape (P,), optional
        Defaults to ``0..P-1`` in time order.
    """
    sync = PulseImageSynchronizer(config)
    t_p = np.asarray(pulse_stamps_ns, dtype=np.int64).reshape(-1)
    j_p = np.arange(t_p.size) if pulse_indices is None else np.asarray(pulse_indices).reshape(-1)
    events: list = []
    for j, t in zip(j_p, t_p, strict=True):
        events += sync.add_pulse(int(j), int(t))
    for i, t in zip(np.asarray(image_indices).reshape(-1), np.asarray(image_stamps_ns).reshape(-1),
                    strict=True):
        events += sync.add_image(int(i), int(t))
    events += sync.finish()
    return result_from_events(events, sync)


def result_from_events(events: list, sync: PulseImageSynchronizer) -> PairingResult:
    """Collect events into a :class:`PairingResult` (sorted by index)."""
    pairs = sorted((e for e in events if isinstance(e, Paired)), key=lambda e: e.image_index)
    ui = sorted((e for e in events if isinstance(e, UnpairedImage)), key=lambda e: e.image_index)
    up = sorted((e for e in events if isinstance(e, UnpairedPulse)), key=lambda e: e.pulse_index)
    return PairingResult(pairs, ui, up, sync.clock, sync.ambiguous, sync.lock_reason)


# ---------------------------------------------------------------- markers at an instant
_ABSENT = np.full(3, np.nan)  # an occluded marker in the packed window (read-only)
_ABSENT.setflags(write=False)


class MarkerBuffer:
    """Recent MoCap frames, for marker positions at an arbitrary instant (:mod:`fluo_common.markers`).

    Parameters
    ----------
    max_gap_ns : int
        Longest span between two samples a marker is interpolated across (see
        :func:`fluo_common.markers.markers_at`); beyond it the marker is absent (occluded) at that instant.
    keep_ns : int
        Frames older than the newest minus this are forgotten.

    Notes
    -----
    :meth:`add` (100 Hz) only stores the frame; :meth:`at` (once per exposure, 15 Hz) packs the few
    frames around the instant (:func:`fluo_common.markers.window_bounds`) into an array and applies the
    batch rule to them, so its answer equals :func:`~fluo_common.markers.markers_at` over the recording
    once :meth:`covers` is true.
    """

    def __init__(self, *, max_gap_ns: int = DEFAULT_MAX_GAP_NS, keep_ns: int = 10 * NS_PER_S):
        if max_gap_ns <= 0:
            raise ValueError(f"max_gap_ns must be positive, got {max_gap_ns}")
        self.max_gap_ns = int(max_gap_ns)
        self.keep_ns = int(keep_ns)
        self._t: list[int] = []
        self._frames: list[dict[str, np.ndarray]] = []

    def __len__(self) -> int:
        return len(self._t)

    @property
    def latest_ns(self) -> int | None:
        return self._t[-1] if self._t else None

    def add(self, stamp_ns: int, markers_mm: dict[str, np.ndarray]) -> None:
        """One MoCap frame: ``{label: (3,) mm}`` of the visible markers (occluded ones absent/NaN)."""
        stamp_ns = int(stamp_ns)
        labels = list(markers_mm)
        # one conversion and one finiteness check per frame, not per marker (100 Hz hot path)
        xyz = np.array([markers_mm[k] for k in labels], dtype=float).reshape(len(labels), 3)
        ok = np.isfinite(xyz).all(axis=1)
        frame = {k: xyz[i] for i, k in enumerate(labels) if ok[i]}
        if self._t and stamp_ns <= self._t[-1]:
            k = bisect.bisect_left(self._t, stamp_ns)
            if k < len(self._t) and self._t[k] == stamp_ns:
                self._frames[k] = frame
                return
            self._t.insert(k, stamp_ns)
            self._frames.insert(k, frame)
        else:
            self._t.append(stamp_ns)
            self._frames.append(frame)
        cut = bisect.bisect_left(self._t, self._t[-1] - self.keep_ns)
        if cut > 0:
            del self._t[:cut]
            del self._frames[:cut]

    def covers(self, t_ns: int) -> bool:
        """True once every frame the value at ``t_ns`` can depend on is in (frames arrive in time order).

        That is the case when the newest frame is ``max_gap_ns`` or more after ``t_ns``, or, earlier,
        when a frame at or after ``t_ns`` is in and every marker seen in the ``max_gap_ns`` before it has
        been seen again since (the usual case: no occlusion, no wait beyond the next frame).
        """
        t_ns = int(t_ns)
        if not self._t or self._t[-1] < t_ns:
            return False
        if self._t[-1] >= t_ns + self.max_gap_ns:
            return True
        k = bisect.bisect_left(self._t, t_ns)  # first frame >= t
        after = set().union(*self._frames[k:])
        lo = bisect.bisect_left(self._t, t_ns - self.max_gap_ns)
        return all(set(f) <= after for f in self._frames[lo:k])

    def at(self, t_ns: int) -> dict[str, np.ndarray]:
        """Markers at ``t_ns`` (mm), by :func:`fluo_common.markers.markers_at`; absent markers (too
        long an occlusion, an instant outside the buffer) are left out. Labels in sorted order."""
        t_ns = int(t_ns)
        if not self._t or t_ns < self._t[0] or t_ns > self._t[-1]:
            return {}
        lo, hi = window_bounds(self._t, t_ns, max_gap_ns=self.max_gap_ns)
        frames = self._frames[lo:hi]
        labels = sorted(set().union(*frames))
        if not labels:
            return {}
        pts = np.array([[f.get(lab, _ABSENT) for lab in labels] for f in frames], dtype=float)
        v = markers_at(self._t[lo:hi], pts, t_ns, max_gap_ns=self.max_gap_ns)[0]
        ok = np.isfinite(v).all(axis=1)
        return {lab: v[c] for c, lab in enumerate(labels) if ok[c]}
