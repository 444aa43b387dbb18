"""Playback timing (no ROS): when a bag message is due, with rate, pause, resume and step.

A message logged at bag time ``t`` is due at wall time ``w0 + (t - t0) / rate``, where ``(t0, w0)``
is the anchor set at start. Pausing freezes bag time; resuming re-anchors at the frozen bag time, so
no message is rushed out after a pause; stepping (``play_next``) moves the frozen time to the
stepped message (rosbag2's behaviour).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

__all__ = ["PlaybackClock"]


class PlaybackClock:
    """Bag time <-> wall time for a player.

    Parameters
    ----------
    rate : float
        Playback speed (1.0 = as recorded; 2.0 = twice as fast). Must be > 0.
    now_ns : callable
        Monotonic wall clock in ns (tests pass a fake).
    """

    def __init__(self, rate: float = 1.0, *, now_ns: Callable[[], int] = time.monotonic_ns):
        if not rate > 0:
            raise ValueError(f"rate must be > 0, got {rate}")
        self.rate = float(rate)
        self._now = now_ns
        self._cv = threading.Condition()
        self._bag0 = 0
        self._wall0 = now_ns()
        self._paused = False
        self._frozen: int | None = None

    def anchor(self, bag_ns: int) -> None:
        """Bag time ``bag_ns`` is now."""
        with self._cv:
            self._bag0, self._wall0 = int(bag_ns), self._now()
            if self._paused:
                self._frozen = int(bag_ns)
            self._cv.notify_all()

    def bag_now_ns(self) -> int:
        """The bag time that corresponds to now (frozen while paused)."""
        with self._cv:
            if self._paused and self._frozen is not None:
                return self._frozen
            return self._bag0 + int((self._now() - self._wall0) * self.rate)

    def due_in_ns(self, bag_ns: int) -> int:
        """Wall nanoseconds until ``bag_ns`` is due (<= 0: due now); a large value while paused."""
        with self._cv:
            if self._paused:
                return 1 << 62
            return int((bag_ns - self._bag0) / self.rate) - (self._now() - self._wall0)

    @property
    def paused(self) -> bool:
        return self._paused

    def pause(self) -> bool:
        """Freeze bag time; False when already paused."""
        with self._cv:
            if self._paused:
                return False
            self._frozen = self._bag0 + int((self._now() - self._wall0) * self.rate)
            self._paused = True
            self._cv.notify_all()
            return True

    def resume(self) -> bool:
        """Continue from the frozen bag time; False when not paused."""
        with self._cv:
            if not self._paused:
                return False
            self._bag0, self._wall0 = int(self._frozen or 0), self._now()
            self._paused = False
            self._frozen = None
            self._cv.notify_all()
            return True

    def step_to(self, bag_ns: int) -> None:
        """While paused: bag time jumps to ``bag_ns`` (the message just stepped out)."""
        with self._cv:
            if self._paused:
                self._frozen = int(bag_ns)

    def wait(self, timeout_s: float) -> None:
        """Sleep up to ``timeout_s`` or until pause/resume/anchor changes (interruptible)."""
        with self._cv:
            self._cv.wait(timeout=max(0.0, timeout_s))

    def notify(self) -> None:
        with self._cv:
            self._cv.notify_all()
