"""The shared bounded worker (fluo_common.ros.work_queue), without ROS."""

from __future__ import annotations

import threading
import time

import pytest

from fluo_common.ros.work_queue import WorkQueue

TIMEOUT_S = 5.0


def _gated(done: list, gate: threading.Event):
    def work(item):
        gate.wait(TIMEOUT_S)
        done.append(item)
    return work


def test_items_are_worked_in_arrival_order():
    done: list[int] = []
    q = WorkQueue(done.append, maxsize=100, name="t-order")
    for i in range(50):
        q.put(i)
    assert q.wait_idle(TIMEOUT_S)
    assert done == list(range(50))
    s = q.stats
    assert (s.put, s.done, s.dropped, s.failed, s.pending, s.busy) == (50, 50, 0, 0, 0, False)
    assert q.stop()


def test_full_queue_drops_the_oldest_waiting_item_and_reports_it():
    done: list[int] = []
    dropped: list[int] = []
    gate = threading.Event()
    q = WorkQueue(_gated(done, gate), maxsize=2, name="t-drop", identify=lambda item: item["index"],
                  on_drop=dropped.append)
    q.put({"index": 0})
    t_end = time.monotonic() + TIMEOUT_S
    while not q.stats.busy and time.monotonic() < t_end:  # the worker holds item 0
        time.sleep(0.005)
    returned = [q.put({"index": i}) for i in range(1, 6)]
    assert returned == [None, None, 1, 2, 3]  # the put that made room says whom it dropped
    assert dropped == [1, 2, 3] and q.pending() == 2
    gate.set()
    assert q.wait_idle(TIMEOUT_S)
    assert [d["index"] for d in done] == [0, 4, 5]  # the newest survive, still in order
    s = q.stats
    assert (s.put, s.done, s.dropped, s.max_depth, s.dropped_ids) == (6, 3, 3, 2, (1, 2, 3))
    assert s.put == s.done + s.dropped + s.failed
    q.stop()


def test_work_errors_are_reported_and_the_worker_goes_on():
    errors: list[tuple] = []
    done: list[int] = []

    def work(i):
        if i % 3 == 0:
            raise RuntimeError(f"bad {i}")
        done.append(i)

    q = WorkQueue(work, maxsize=10, name="t-err", on_error=lambda ident, exc: errors.append((ident, str(exc))))
    for i in range(7):
        q.put(i)
    assert q.wait_idle(TIMEOUT_S)
    assert done == [1, 2, 4, 5] and errors == [(0, "bad 0"), (3, "bad 3"), (6, "bad 6")]
    s = q.stats
    assert (s.done, s.failed) == (4, 3) and isinstance(q.last_error, RuntimeError)
    assert q.stop()


def test_a_failing_error_reporter_does_not_end_the_worker():
    done: list[int] = []

    def work(i):
        if i == 0:
            raise ValueError("first")
        done.append(i)

    def reporter(ident, exc):
        raise RuntimeError("reporter broke")

    q = WorkQueue(work, maxsize=4, name="t-rep", on_error=reporter)
    q.put(0)
    q.put(1)
    assert q.wait_idle(TIMEOUT_S) and done == [1] and q.stats.failed == 1
    q.stop()


def test_stop_joins_and_discards_waiting_items_unless_draining():
    done: list[int] = []
    gate = threading.Event()
    q = WorkQueue(_gated(done, gate), maxsize=10, name="t-stop")
    for i in range(4):
        q.put(i)
    t_end = time.monotonic() + TIMEOUT_S
    while not q.stats.busy and time.monotonic() < t_end:
        time.sleep(0.005)
    threading.Timer(0.05, gate.set).start()
    assert q.stop(timeout_s=TIMEOUT_S)  # joined
    assert done == [0]  # the item in hand finished; the waiting three were discarded
    s = q.stats
    assert (s.discarded, s.dropped, s.pending) == (3, 0, 0)
    assert q.put(99) is None and q.stats.put == 4  # refused once stopped

    done2: list[int] = []
    q2 = WorkQueue(done2.append, maxsize=10, name="t-drain", start=False)
    for i in range(5):
        q2.put(i)
    q2.start()
    assert q2.stop(drain=True, timeout_s=TIMEOUT_S)
    assert done2 == [0, 1, 2, 3, 4] and q2.stats.discarded == 0


def test_stop_of_an_idle_queue_is_quick_and_repeatable():
    q = WorkQueue(lambda item: None, maxsize=1, name="t-idle")
    t0 = time.monotonic()
    assert q.stop() and q.stop()
    assert time.monotonic() - t0 < 1.0


def test_bad_maxsize_is_refused():
    with pytest.raises(ValueError, match="maxsize"):
        WorkQueue(lambda item: None, maxsize=0)


def test_outstanding_counts_waiting_and_busy_items_and_on_finished_follows_each():
    """What --fast backpressure reports (issue 15): frames not finished with, after every item."""
    gate = threading.Event()
    done: list[int] = []
    seen: list[int] = []
    holder: list[WorkQueue] = []
    q = WorkQueue(_gated(done, gate), maxsize=10, name="t-outstanding",
                  on_finished=lambda: seen.append(holder[0].outstanding()))
    holder.append(q)
    for i in range(3):
        q.put(i)
    deadline = time.monotonic() + TIMEOUT_S
    while not q.stats.busy and time.monotonic() < deadline:
        time.sleep(0.005)
    assert q.outstanding() == 3 and q.pending() == 2
    gate.set()
    assert q.wait_idle(TIMEOUT_S)
    deadline = time.monotonic() + TIMEOUT_S
    while len(seen) < 3 and time.monotonic() < deadline:
        time.sleep(0.005)
    assert seen == [2, 1, 0] and q.outstanding() == 0
    assert q.stop()


def test_busy_seconds_add_up_the_work_and_a_failing_on_finished_is_survived():
    def work(item):
        time.sleep(0.05)
        if item == 1:
            raise RuntimeError("bad frame")

    def boom():
        raise RuntimeError("reporter down")

    q = WorkQueue(work, maxsize=10, name="t-busy", on_finished=boom)
    for i in range(3):
        q.put(i)
    assert q.wait_idle(TIMEOUT_S)
    s = q.stats
    assert (s.done, s.failed) == (2, 1)
    assert 0.14 <= s.busy_s < 1.0
    assert q.stop()
