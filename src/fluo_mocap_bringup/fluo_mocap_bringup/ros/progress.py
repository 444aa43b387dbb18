"""``/fluo/progress``: how far each node of the replay graph has got, for flow control and shutdown.

Each participating node publishes a ``diagnostic_msgs/DiagnosticStatus`` on ``/fluo/progress``:

* ``name`` = the node's role (``mocap_replay``, ``fluoro_replay``, ``sync``, ...),
* ``message`` = ``ready`` (subscriptions up, nothing processed), ``running`` or ``done`` (the node's
  stream has ended and everything it will ever publish is out),
* ``values``: ``t_ns`` = the MoCap-clock instant up to which the node has processed (published or
  consumed) everything, and ``count:<topic>`` = how many messages it has published on ``<topic>``.
  A producer that knows its schedule may promise ahead: the fluoroscopy replay reports the instant
  just before its next scheduled pulse or image. Topics are not ordered against each other (DDS,
  asynchronous publishing, other processes), so a report carries the count of what it covers and a
  consumer applies ``t_ns`` only once it holds that many messages (the sync does, for pulses and
  images).

Uses:

* ``--fast`` flow control (a credit scheme): the MoCap replay, the clock source, does not run more than a
  window ahead of the slowest role it waits for, so no reliable depth-10 queue ever overflows.
* The end of a replay: the sync node finishes when its inputs are ``done`` and it has received the counts
  they announce; the runner stops when every replay role and the sync are done.

Not part of the recorded contract (the recorder records contract topics); the writer is transient-local
so a late joiner (another process) sees each node's last state.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

from diagnostic_msgs.msg import DiagnosticStatus, KeyValue

from fluo_common.ros.ready import PROGRESS_TOPIC, drain, progress_qos

__all__ = ["PROGRESS_TOPIC", "Peer", "ProgressChannel", "drain", "format_counts", "parse_counts", "parse_roles"]

_PUB_QOS = progress_qos(1)
_SUB_QOS = progress_qos(200)


def parse_roles(text: str) -> list[str]:
    """``"a, b,c"`` -> ``["a", "b", "c"]`` (string parameters hold comma-separated role lists)."""
    return [r.strip() for r in str(text).split(",") if r.strip()]


def parse_counts(text: str, *, what: str = "resume_counts") -> dict[str, int]:
    """``"/mocap/markers:120, /clock:24"`` -> ``{"/mocap/markers": 120, "/clock": 24}`` (a string parameter
    holding per-topic counts: where a restarted replay resumes, :mod:`fluo_mocap_bringup.ros.runner.supervise`).

    Raises
    ------
    ValueError
        An item that is not ``name:N`` with ``N >= 0`` (the message names the parameter ``what``).
    """
    out = {}
    for item in parse_roles(text):
        name, sep, n = item.rpartition(":")
        try:
            value = int(n)
        except ValueError:
            value = -1
        if not sep or not name.strip() or value < 0:
            raise ValueError(f"parameter {what!r}: item {item!r} must be name:N with N >= 0")
        out[name.strip()] = value
    return out


def format_counts(counts: dict[str, int]) -> str:
    """The inverse of :func:`parse_counts`."""
    return ",".join(f"{k}:{int(v)}" for k, v in counts.items())


@dataclass
class Peer:
    """The last progress report of one role."""

    state: str = "unknown"
    t_ns: int | None = None
    counts: dict[str, int] = field(default_factory=dict)


class ProgressChannel:
    """Publish this node's progress and follow everyone else's.

    Parameters
    ----------
    node : rclpy.node.Node
    role : str
    callback : callable, optional
        ``callback(role, peer)`` after each report from another node (on the executor thread).
    """

    def __init__(self, node, role: str, *, callback=None, callback_group=None):
        self.role = role
        self._node = node
        self._cond = threading.Condition()
        self.peers: dict[str, Peer] = {}
        self._callback = callback
        self._pub = node.create_publisher(DiagnosticStatus, PROGRESS_TOPIC, _PUB_QOS)
        self._sub = node.create_subscription(DiagnosticStatus, PROGRESS_TOPIC, self._on_msg, _SUB_QOS,
                                             callback_group=callback_group)

    def publish(self, state: str, t_ns: int | None = None, counts: dict[str, int] | None = None) -> None:
        msg = DiagnosticStatus()
        msg.name = self.role
        msg.message = state
        msg.hardware_id = self._node.get_fully_qualified_name()
        vals = [] if t_ns is None else [KeyValue(key="t_ns", value=str(int(t_ns)))]
        vals += [KeyValue(key=f"count:{k}", value=str(int(v))) for k, v in (counts or {}).items()]
        msg.values = vals
        try:
            self._pub.publish(msg)
        except Exception:  # context shut down at exit
            pass

    def _on_msg(self, msg: DiagnosticStatus) -> None:
        if msg.name == self.role:
            return
        peer = Peer(state=msg.message)
        for kv in msg.values:
            if kv.key == "t_ns":
                peer.t_ns = int(kv.value)
            elif kv.key.startswith("count:"):
                peer.counts[kv.key[6:]] = int(kv.value)
        with self._cond:
            old = self.peers.get(msg.name)
            # reports of one role arrive in order; never step back from done
            if old is not None and old.state == "done" and peer.state != "done":
                return
            self.peers[msg.name] = peer
            self._cond.notify_all()
        if self._callback is not None:
            self._callback(msg.name, peer)

    def peer(self, role: str) -> Peer | None:
        with self._cond:
            return self.peers.get(role)

    def all_present(self, roles: list[str]) -> bool:
        with self._cond:
            return all(r in self.peers for r in roles)

    def all_done(self, roles: list[str]) -> bool:
        with self._cond:
            return all(r in self.peers and self.peers[r].state == "done" for r in roles)

    def min_progress_ns(self, roles: list[str]) -> int | None:
        """Slowest ``t_ns`` among ``roles`` (a done role counts as infinitely far); None if unknown."""
        with self._cond:
            ts = []
            for r in roles:
                p = self.peers.get(r)
                if p is None:
                    return None
                if p.state == "done":
                    continue
                if p.t_ns is None:
                    return None
                ts.append(p.t_ns)
            return min(ts) if ts else 2**62

    def wait(self, predicate, timeout_s: float, stop: threading.Event | None = None) -> bool:
        """Block (not on an executor thread!) until ``predicate()`` holds; False on timeout or stop."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while not predicate():
                if stop is not None and stop.is_set():
                    return False
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(min(left, 0.05))
            return True
