"""Watching a run: the runner's own node (it counts every contract topic and follows /fluo/progress),
the end-of-run rule, and letting the recorder catch up before the bag is closed."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Iterable
from functools import partial

from fluo_common.ros.ready import backlog
from fluo_mocap_bringup.plugin import FLUORO_REPLAY, MOCAP_REPLAY, REPLAY_ROLES, RUNNER, SYNC
from fluo_mocap_bringup.ros.runner.config import RunConfig

__all__ = ["ENDING_ROLES", "READY_STREAMS", "await_recorder", "clock_ns_of_cdr", "close_recorder", "finished",
           "frame_index_of_cdr", "make_monitor", "marker_array_index_of_cdr", "wait_for_end"]

#: role -> topics whose writers the monitor must be matched to before it reports ``ready``.
READY_STREAMS = {MOCAP_REPLAY: ("/mocap/markers", "/clock"),
                 FLUORO_REPLAY: ("/fluoro/image", "/fluoro/exposure"),
                 SYNC: ("/sync/image", "/sync/markers")}
#: Roles that end by themselves: the run is over when those of the run are done and the graph is quiet.
ENDING_ROLES = (*REPLAY_ROLES, SYNC)


def frame_index_of_cdr(raw: bytes, at: int = 4) -> int | None:
    """The acquisition index of a serialised message that starts with a ``std_msgs/Header`` whose
    ``frame_id`` is ``"<frame>#<index>"`` (Image, PoseStamped), read from the bytes without deserialising:
    4 bytes of CDR encapsulation, 8 of stamp, then the string's length (uint32) and its characters.
    ``at``: where the header starts (4; 8 in a ``MarkerArray``, :func:`marker_array_index_of_cdr`)."""
    if len(raw) < at + 12:
        return None
    little = raw[1] == 1
    n = int.from_bytes(raw[at + 8:at + 12], "little" if little else "big")
    text = bytes(raw[at + 12:at + 12 + max(n - 1, 0)]).decode("utf-8", "replace")
    _, sep, idx = text.rpartition("#")
    try:
        return int(idx) if sep else None
    except ValueError:
        return None


def marker_array_index_of_cdr(raw: bytes) -> int | None:
    """The acquisition index of a serialised ``visualization_msgs/MarkerArray`` of ``/sync/markers``: the
    ``frame_id`` of its first Marker (after the uint32 length of the sequence); None for an empty array."""
    if len(raw) < 8 or int.from_bytes(raw[4:8], "little" if raw[1] == 1 else "big") == 0:
        return None
    return frame_index_of_cdr(raw, at=8)


def clock_ns_of_cdr(raw: bytes) -> int | None:
    """The instant of a serialised ``rosgraph_msgs/Clock`` (4 bytes of CDR encapsulation, then the
    ``builtin_interfaces/Time``: int32 seconds, uint32 nanoseconds), without deserialising."""
    if len(raw) < 12:
        return None
    order = "little" if raw[1] == 1 else "big"
    sec = int.from_bytes(raw[4:8], order, signed=True)
    return sec * 1_000_000_000 + int.from_bytes(raw[8:12], order)


def make_monitor(context, roles: Iterable[str], *, skip: frozenset[str] = frozenset(),
                 indexed: Iterable[str] = (), paced: Iterable[str] = ()):
    """The runner's node ``fluo_run``.

    It counts every contract topic but ``skip`` (raw, no deserialisation) and follows /fluo/progress;
    it reports ``ready`` (as :data:`fluo_mocap_bringup.plugin.RUNNER`) once it is matched to the
    writers of the roles' streams (:data:`READY_STREAMS`).

    Parameters
    ----------
    context : rclpy.Context
        The run's context.
    roles : iterable of str
        The roles of the run.
    skip : frozenset of str
        Topics not to subscribe to (``RunConfig.not_monitored``).
    indexed : iterable of str
        Topics whose messages' acquisition indices are kept with their arrival time (``arrivals``: topic
        -> {index: time.time_ns()}), for the frames a restarted node lost (:mod:`.supervise`).
    paced : iterable of str
        Roles that report the frames they have finished with (``RoleSpec.fast_backlog``):
        ``consumers_busy()`` is true while one still owes work once the sync is done.

    Returns
    -------
    rclpy.node.Node
        With ``counts`` (topic -> messages seen), ``clock_ns`` (the latest ``/clock``), ``last_change``
        (monotonic s of the last message), ``arrivals`` (see ``indexed``), ``ready_ns`` (role -> wall ns of
        each ``ready`` it announced) and ``progress`` (:class:`fluo_mocap_bringup.ros.progress.ProgressChannel`).
    """
    from rclpy.node import Node

    from fluo_common.ros.qos import deep_qos
    from fluo_common.topics import TOPICS
    from fluo_mocap_bringup.ros.progress import ProgressChannel, drain
    from fluo_mocap_bringup.ros.recorder import import_message_type

    roles = list(roles)
    paced = list(paced)

    class RunMonitor(Node):
        def __init__(self):
            super().__init__("fluo_run", context=context, start_parameter_services=False)
            self.counts = {name: 0 for name in TOPICS}
            self.arrivals: dict[str, dict[int, int]] = {t: {} for t in indexed if t not in skip}
            self.clock_ns: int | None = None  # where a restarted fluoroscopy replay resumes (supervise)
            self.last_change = time.monotonic()
            self._by_topic: dict = {}
            self._index_of = {}
            for name, spec in TOPICS.items():
                if name in skip:
                    continue
                self._index_of[name] = (marker_array_index_of_cdr if spec.type_name.endswith("/MarkerArray")
                                        else frame_index_of_cdr)
                try:
                    cls = import_message_type(spec.type_name)
                except ImportError:
                    continue
                self._by_topic[name] = self.create_subscription(cls, name, partial(self._count, name),
                                                                deep_qos(name, 300), raw=True)
            self.ready_ns: dict[str, list[int]] = {}  # role -> wall ns of each "ready" it announced
            self.progress = ProgressChannel(self, RUNNER, callback=self._on_progress)
            self._need = [t for r in roles for t in READY_STREAMS.get(r, ()) if t not in skip]
            self._subs = {s.topic_name: s for s in self.subscriptions}
            self._ready = False
            self._timer = self.create_timer(0.05, self._check_ready)

        def _on_progress(self, role, peer):
            if peer.state == "ready":
                self.ready_ns.setdefault(role, []).append(time.time_ns())

        def consumers_busy(self) -> bool:
            """Once the sync is done, a paced consumer (``paced``) still has frames in hand by its last report
            on /fluo/progress (all the runner sees of a node in another process; a restarted process's
            ``ready`` replaces its dead predecessor's last report)."""
            sync = self.progress.peer(SYNC)
            if sync is None or sync.state != "done":
                return False
            for role in paced:
                peer = self.progress.peer(role)
                # (a role being restarted is the supervisor's to wait for: Supervisor.busy)
                if peer is not None and peer.state not in ("done", "stopped", "restarting") \
                        and backlog(peer.counts) > 0:
                    return True
            return False

        def _check_ready(self):
            if self._ready:
                return
            if all(self._subs[t].get_publisher_count() > 0 for t in self._need if t in self._subs):
                self._ready = True
                self.progress.publish("ready")
                self._timer.cancel()

        def _count(self, name, msg):
            # and whatever else is queued: one executor wake-up per burst, not per message
            keep = self.arrivals.get(name)
            if name == "/clock":
                last = msg
                for raw in drain(self._by_topic[name]):
                    self.counts[name] += 1
                    last = raw
                self.counts[name] += 1
                t = clock_ns_of_cdr(last)
                if t is not None and (self.clock_ns is None or t > self.clock_ns):
                    self.clock_ns = t
            elif keep is None:
                self.counts[name] += 1 + sum(1 for _ in drain(self._by_topic[name]))
            else:
                index_of = self._index_of[name]
                for raw in (msg, *drain(self._by_topic[name])):
                    self.counts[name] += 1
                    k = index_of(raw)
                    if k is not None:
                        keep.setdefault(k, time.time_ns())
            self.last_change = time.monotonic()

    return RunMonitor()


def finished(monitor, roles: Iterable[str], drain_s: float, busy: Callable[[], bool] | None = None) -> bool:
    """Whether the run is over: every ending role of the run (:data:`ENDING_ROLES`) reported ``done``
    or ``stopped``, no topic moved for ``drain_s`` seconds and ``busy()`` (a node still working on
    frames it has, e.g. a registration of ~1 s per frame that publishes nothing meanwhile) is false.
    A run without such roles never ends by itself (Ctrl-C, ``--timeout``)."""
    waits = [r for r in roles if r in ENDING_ROLES]
    if not waits:
        return False
    if busy is not None and busy():
        monitor.last_change = time.monotonic()  # its results still to come count as movement
        return False
    for r in waits:
        peer = monitor.progress.peer(r)
        if peer is None or peer.state not in ("done", "stopped"):
            return False
    return time.monotonic() - monitor.last_change >= drain_s


def wait_for_end(monitor, roles: Iterable[str], config: RunConfig, t0: float,
                 check: Callable[[], None] | None = None, busy: Callable[[], bool] | None = None) -> str | None:
    """Poll until the run is over (:func:`finished`) or ``--timeout``; ``check()`` may raise. Returns None,
    or ``"timeout"`` when ``--timeout`` cut the run short."""
    roles = list(roles)
    while True:
        time.sleep(0.05)
        if finished(monitor, roles, config.drain_s, busy):
            return None
        if check is not None:
            check()
        if config.timeout_s and time.monotonic() - t0 > config.timeout_s:
            print(f"fluo run: --timeout {config.timeout_s:g} s reached, stopping", file=sys.stderr)
            return "timeout"


def await_recorder(recorder, expected: Callable[[], dict[str, int]], timeout_s: float = 5.0) -> None:
    """Before the executors stop: let the recorder take what is still in its readers, until it has
    received at least ``expected()`` (topic -> count: what the runner's own counter saw, and the
    publishers' counts of topics it does not follow) on every recorded topic (or ``timeout_s``)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        received = recorder.summary().get("received", {})
        want = expected()
        behind = [t for t, n in received.items() if want.get(t, 0) > n]
        if not behind:
            return
        time.sleep(0.05)


def close_recorder(recorder) -> dict:
    """Close the bag; a failure becomes the recording's ``error`` rather than an exception at exit."""
    try:
        return recorder.close()
    except Exception as exc:
        return {"error": f"{exc.__class__.__name__}: {exc}"}
