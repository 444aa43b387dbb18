"""The one bounded work queue with a worker thread that every slow stage uses (STYLE.md 2 and 13).

A callback converts its message and :meth:`WorkQueue.put` s the item; one worker thread takes the
items in arrival order and runs the work function. Pure Python (no rclpy): the nodes of
segmentation and registration use it, and its tests need no ROS.

Overflow policy: **drop the oldest**. When ``maxsize`` items already wait, the oldest waiting item
is removed to make room for the new one: a live stage would rather process the newest frame than
fall further behind. Every drop is counted and the dropped item's identity (a frame's acquisition
index) goes to ``on_drop``, so a node reports which frame it lost (never silently, DESIGN.md "Time").
An exception raised by the work function is counted and handed to ``on_error``; the worker goes on
with the next item.

Example::

    q = WorkQueue(segment, maxsize=4, name="segmentation", identify=lambda item: item.index,
                  on_drop=lambda index: status.warn(f"frame {index} dropped"),
                  on_error=lambda index, exc: status.error(f"frame {index}: {exc}"))
    q.put(item)          # from a callback: never blocks
    ...
    q.stop()             # at close: the worker ends after the item in hand; waiting items are dropped
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable, Hashable
from dataclasses import dataclass
from typing import Generic, TypeVar

__all__ = ["QueueStats", "WorkQueue", "counting_reporters"]

Item = TypeVar("Item")


@dataclass(frozen=True)
class QueueStats:
    """A snapshot of a :class:`WorkQueue`'s counters.

    Attributes
    ----------
    put : int
        Items offered with :meth:`WorkQueue.put` (before it was stopped).
    done : int
        Items whose work function returned.
    failed : int
        Items whose work function raised (reported to ``on_error``).
    dropped : int
        Items removed unprocessed because the queue was full (the oldest waiting one each time).
    discarded : int
        Items still waiting when the queue was stopped without draining (not counted in ``dropped``).
    max_depth : int
        Most items ever waiting at once (at most ``maxsize``).
    pending : int
        Items waiting now (the one in the worker's hands not included).
    busy : bool
        The worker is running the work function now.
    dropped_ids : tuple
        Identities of the dropped items, oldest drop first (see ``identify``; at most ``keep_ids``).
    busy_s : float
        Wall seconds the worker spent in the work function so far (a stage's own throughput: the
        runner's ``bottleneck`` in ``fluo run --fast``).
    """

    put: int
    done: int
    failed: int
    dropped: int
    discarded: int
    max_depth: int
    pending: int
    busy: bool
    dropped_ids: tuple
    busy_s: float = 0.0


class WorkQueue(Generic[Item]):
    """A bounded drop-oldest queue served by one worker thread.

    Parameters
    ----------
    work : callable(item) -> None
        Runs on the worker thread for every item, in arrival order.
    maxsize : int
        Items that may wait (>= 1). Putting one more drops the oldest waiting item.
    name : str
        Thread name (shows in stack dumps and profilers).
    identify : callable(item) -> hashable, optional
        What identifies an item in reports (default: the item itself); e.g. a frame's acquisition
        index. Called under no lock, once per dropped or failed item.
    on_drop : callable(identity) -> None, optional
        Called with the dropped item's identity, on the thread that called :meth:`put`, after the
        new item is queued.
    on_error : callable(identity, exception) -> None, optional
        Called on the worker thread when ``work`` raised; the worker carries on. Without it the
        exception is only counted in ``failed`` and kept as :attr:`last_error`.
    on_finished : callable() -> None, optional
        Called on the worker thread after each item's work returned or raised, with no lock held
        (e.g. to report progress: :meth:`outstanding` no longer counts that item).
    keep_ids : int, optional
        Most dropped identities kept for :attr:`stats` (the count stays exact), default 10000.
    start : bool, optional
        Start the worker now (default); else call :meth:`start`.

    Notes
    -----
    ``put`` never blocks on the work: it holds the queue's lock only to append (and perhaps pop).
    Exceptions raised by ``on_drop`` / ``on_error`` themselves propagate to their caller (``put``)
    or are swallowed on the worker thread (the worker must not die of its reporter).
    """

    def __init__(self, work: Callable[[Item], None], *, maxsize: int, name: str = "work-queue",
                 identify: Callable[[Item], Hashable] | None = None,
                 on_drop: Callable[[Hashable], None] | None = None,
                 on_error: Callable[[Hashable, BaseException], None] | None = None,
                 on_finished: Callable[[], None] | None = None,
                 keep_ids: int = 10_000, start: bool = True):
        if int(maxsize) < 1:
            raise ValueError(f"maxsize must be >= 1, got {maxsize}")
        self._work = work
        self.maxsize = int(maxsize)
        self.name = name
        self._identify = identify or (lambda item: item)
        self._on_drop = on_drop
        self._on_error = on_error
        self._on_finished = on_finished
        self._cond = threading.Condition()
        self._items: deque[Item] = deque()
        self._stopping = False
        self._busy = False
        self._put = self._done = self._failed = self._dropped = self._discarded = self._max_depth = 0
        self._busy_s = 0.0
        self._dropped_ids: deque[Hashable] = deque(maxlen=max(int(keep_ids), 0))
        self.last_error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        if start:
            self.start()

    # ------------------------------------------------------------ producer side
    def start(self) -> None:
        """Start the worker thread (once)."""
        if not self._thread.is_alive() and not self._stopping:
            self._thread.start()

    def put(self, item: Item) -> Hashable | None:
        """Queue ``item``; returns the identity of the item dropped to make room, or None.

        After :meth:`stop` the item is refused (ignored, returns None): a closing node may still
        receive a message or two.
        """
        dropped = None
        with self._cond:
            if self._stopping:
                return None
            self._put += 1
            if len(self._items) >= self.maxsize:
                dropped = self._items.popleft()
                self._dropped += 1
            self._items.append(item)
            self._max_depth = max(self._max_depth, len(self._items))
            self._cond.notify_all()
        if dropped is None:
            return None
        ident = self._identify(dropped)
        with self._cond:
            self._dropped_ids.append(ident)
        if self._on_drop is not None:
            self._on_drop(ident)
        return ident

    def pending(self) -> int:
        """Items waiting now (not the one being worked on)."""
        with self._cond:
            return len(self._items)

    def outstanding(self) -> int:
        """Items not finished with: waiting, plus the one being worked on."""
        with self._cond:
            return len(self._items) + int(self._busy)

    def idle(self) -> bool:
        """Nothing waits and the worker is not busy."""
        with self._cond:
            return not self._items and not self._busy

    def wait_idle(self, timeout_s: float | None = None) -> bool:
        """Block until :meth:`idle` (or the worker ended) or ``timeout_s`` seconds; True if idle."""
        with self._cond:
            return self._cond.wait_for(lambda: (not self._items and not self._busy)
                                       or not self._thread.is_alive(), timeout_s)

    @property
    def stats(self) -> QueueStats:
        """The counters now (:class:`QueueStats`)."""
        with self._cond:
            return QueueStats(put=self._put, done=self._done, failed=self._failed, dropped=self._dropped,
                              discarded=self._discarded, max_depth=self._max_depth, pending=len(self._items),
                              busy=self._busy, dropped_ids=tuple(self._dropped_ids), busy_s=self._busy_s)

    def stop(self, *, drain: bool = False, timeout_s: float | None = 5.0) -> bool:
        """Stop taking items and end the worker; returns True when the thread has ended.

        Parameters
        ----------
        drain : bool
            False (default): the worker finishes the item in hand; waiting items are discarded
            (counted in ``discarded``). True: it works through every waiting item first.
        timeout_s : float or None
            Longest wait for the thread, in seconds (None = as long as it takes).
        """
        with self._cond:
            self._stopping = True
            if not drain:
                self._discarded += len(self._items)
                self._items.clear()
            self._cond.notify_all()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout_s)
        return not self._thread.is_alive()

    # ------------------------------------------------------------ worker side
    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._items and not self._stopping:
                    self._cond.wait()
                if not self._items:  # stopping, nothing (left) to drain
                    self._cond.notify_all()
                    return
                item = self._items.popleft()
                self._busy = True
            t_work = time.monotonic()
            try:
                self._work(item)
            except Exception as exc:  # a bad item must not end the worker: count, report, go on
                with self._cond:
                    self._failed += 1
                    self.last_error = exc
                if self._on_error is not None:
                    try:
                        self._on_error(self._identify(item), exc)
                    except Exception:  # the reporter failing must not end the worker either
                        pass
            else:
                with self._cond:
                    self._done += 1
            finally:
                with self._cond:
                    self._busy = False
                    self._busy_s += time.monotonic() - t_work
                    self._cond.notify_all()
            if self._on_finished is not None:
                try:
                    self._on_finished()
                except Exception:  # a reporter failing must not end the worker
                    pass


def counting_reporters(status, counts: dict, lock, what: str):
    """``on_drop`` and ``on_error`` callbacks of a node's :class:`WorkQueue`: each counts in
    ``counts["dropped"]`` / ``counts["failed"]`` (under ``lock``) and says it on ``/fluo/status``
    (``status``: :class:`fluo_common.ros.status.StatusReporter`), naming the frame and ``what`` failed.

    Returns
    -------
    (on_drop, on_error)
    """
    def on_drop(index) -> None:
        with lock:
            counts["dropped"] += 1
            n = counts["dropped"]
        status.set("dropped", n)
        status.warn(f"{what} queue full: frame {index} dropped")

    def on_error(index, exc: BaseException) -> None:
        with lock:
            counts["failed"] += 1
        status.error(f"frame {index}: {what} failed: {exc.__class__.__name__}: {exc}")

    return on_drop, on_error
