"""Replay schedules and pacing, ROS-free: what is published when, on the MoCap clock.

The MoCap clock is the master (DESIGN.md). The MoCap replay publishes frame ``i`` of the C3D at its
recorded instant ``(first_frame + i) / rate`` and is the source of the simulated ``/clock``. The
fluoroscopy replay publishes each exposure pulse at its detected instant and each image when the
simulated clock passes the image's *schedule* time: the fluoroscope stamps are on another clock, so
the schedule anchors the first image at the first pulse (plus an optional read-out latency) and keeps
the fluoroscope's own spacing after it. The schedule only decides *when* an image is sent; its stamp
stays the fluoroscope's, and pairing (:mod:`fluo_mocap_bringup.sync`) does not depend on it.

:class:`Pacer` maps wall time to simulated time at a rate (1.0 = real time).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from fluo_common.constants import NS_PER_S

__all__ = ["FluoroSchedule", "MocapSchedule", "Pacer", "due_until", "image_schedule_ns"]


@dataclass(frozen=True)
class MocapSchedule:
    """Marker frames to publish.

    Attributes
    ----------
    times_ns : ndarray, shape (F,), int64
        MoCap-clock instant of each frame.
    frame_numbers : ndarray, shape (F,), int64
        C3D frame number (ezc3d first frame + i), carried in ``frame_id`` as ``mocap#<n>``.
    """

    times_ns: np.ndarray
    frame_numbers: np.ndarray

    @classmethod
    def from_trial(cls, trial) -> MocapSchedule:
        """From a :class:`fluo_common.io.c3d.C3DTrial`."""
        t = np.asarray(trial.frame_times_ns(), dtype=np.int64)
        return cls(t, trial.first_frame + np.arange(t.size, dtype=np.int64))

    @property
    def duration_ns(self) -> int:
        return int(self.times_ns[-1] - self.times_ns[0]) if self.times_ns.size else 0


def image_schedule_ns(
    image_stamps_ns: np.ndarray, anchor_ns: int, *, latency_ns: int = 0
) -> np.ndarray:
    """When each image is sent, on the MoCap clock: the first at ``anchor_ns + latency_ns``, the rest
    with the fluoroscope's own spacing.

    Parameters
    ----------
    image_stamps_ns : ndarray, shape (F,)
        Fluoroscope-clock stamps.
    anchor_ns : int
        MoCap-clock instant of the first image (the first pulse, or the first MoCap frame when there
        are no pulses).
    """
    t = np.asarray(image_stamps_ns, dtype=np.int64)
    if t.size == 0:
        return t.copy()
    return (t - t[0]) + np.int64(anchor_ns) + np.int64(latency_ns)


@dataclass(frozen=True)
class FluoroSchedule:
    """Pulses and images to publish, both on the MoCap clock.

    Attributes
    ----------
    pulse_times_ns : ndarray, shape (P,)
    image_send_ns : ndarray, shape (F,)
        Schedule time of each image (:func:`image_schedule_ns`).
    """

    pulse_times_ns: np.ndarray
    image_send_ns: np.ndarray

    @classmethod
    def build(cls, pulse_times_ns, image_stamps_ns, *, fallback_anchor_ns: int = 0,
              latency_ns: int = 0) -> FluoroSchedule:
        p = np.asarray(pulse_times_ns, dtype=np.int64).reshape(-1)
        anchor = int(p[0]) if p.size else int(fallback_anchor_ns)
        return cls(p, image_schedule_ns(image_stamps_ns, anchor, latency_ns=latency_ns))

    @property
    def end_ns(self) -> int:
        ends = [int(a[-1]) for a in (self.pulse_times_ns, self.image_send_ns) if a.size]
        return max(ends) if ends else 0


def due_until(times_ns: np.ndarray, cursor: int, now_ns: int) -> int:
    """New cursor: every entry of the sorted ``times_ns`` from ``cursor`` up to ``now_ns`` is due."""
    return max(cursor, int(np.searchsorted(times_ns, now_ns, side="right")))


class Pacer:
    """Simulated time from wall time: ``sim = start + (wall - wall0) * rate``.

    Parameters
    ----------
    start_ns : int
        Simulated instant at :meth:`start`.
    rate : float
        1.0 is real time, 2.0 twice as fast.
    """

    def __init__(self, start_ns: int, rate: float = 1.0):
        if not rate > 0:
            raise ValueError(f"rate must be positive, got {rate}")
        self.start_ns = int(start_ns)
        self.rate = float(rate)
        self._wall0: float | None = None

    def start(self, wall_s: float | None = None) -> None:
        self._wall0 = time.monotonic() if wall_s is None else wall_s

    def now_ns(self, wall_s: float | None = None) -> int:
        if self._wall0 is None:
            raise RuntimeError("Pacer.start() first")
        w = time.monotonic() if wall_s is None else wall_s
        return self.start_ns + int((w - self._wall0) * self.rate * NS_PER_S)

    def wall_at(self, sim_ns: int) -> float:
        """Monotonic wall time at which the simulated clock reaches ``sim_ns``."""
        if self._wall0 is None:
            raise RuntimeError("Pacer.start() first")
        return self._wall0 + (int(sim_ns) - self.start_ns) / (self.rate * NS_PER_S)
