"""Start-up handshake on ``/fluo/progress``: every node of a run says ``ready`` once it is built.

The MoCap replay, the clock of a replayed session, waits for every role of the run to say ``ready``
before its first frame (``wait_for``), so a node that takes seconds to build (the registration node loads
a CT and compiles its renderer, the segmentation node a model) misses nothing, and a node that has
nothing to say (no calibration, no model) still says ``ready`` and makes nobody wait for a timeout
(issue 15). Nodes that publish their own progress (the replays, the sync:
``fluo_mocap_bringup.ros.progress.ProgressChannel``) announce through it; the others through
:func:`announce_ready`, which :func:`fluo_common.ros.node_main.run_node` and the in-process runner call
right after constructing a node (its subscriptions exist by then).

``ready`` promises that the node's readers and writers are matched to the peers the graph already knows
(:func:`wait_until_matched`): a process restarted mid-run (``fluo run --processes``) says ``ready`` only once
its reader of ``/sync/markers`` is matched to the running sync's writer (the runner names that topic in the
node's ``ready_inputs`` parameter, so that a process that has not yet discovered anyone waits too). Before, a
successor could say ``ready`` while DDS was still matching it; the frames the sync sent in that gap never
reached it (14 of 60 in one CI run), and no one could name them. The wait is bounded (``MATCH_TIMEOUT_S``) and
otherwise waits only for peers that exist and can match (same type, compatible QoS): a node alone does not
wait.

Peers the graph does not know yet are the other half (``fluo run --processes``, where every node process starts
at once). Each node says which contract topics it reads and writes on ``/fluo/endpoints`` as soon as it is
built (:func:`announce_endpoints`: latched, one message per node, no waiting), and the runner names every
other node of the run in the ``ready_peers`` parameter (:data:`READY_PEERS_PARAM`). Such a node says ``ready``
(the MoCap replay, which says ``ready`` when built: sends its first frame) only once every named peer has
announced its endpoints, and each of its own readers and writers is matched to every peer's writer or reader
of that topic (:class:`PeerWait`). Nobody waits for anyone's ``ready`` but the MoCap replay, so there is no
deadlock, and by the time its first frame goes out, every link between the nodes is matched on both of its
ends (the runner's recorder and monitor announce what they read when built and wait for no one). A role's
node must therefore announce: :func:`fluo_common.ros.node_main.run_node` and the runners do it for every node
they start; one that never does makes the others wait ``PEERS_TIMEOUT_S``.

Before, a reader matched to its writer was taken for a matched link. In one benchmark run the sync's writer
was not yet matched to the initializer's reader, and the first 5 frames never reached the initializer. In
another run, the initializer said ``ready`` before it had discovered the calibration, and the camera came after
59 frames (29 refused "no camera pose"). This wait is bounded by ``PEERS_TIMEOUT_S``, counted from the node's
first check; if it runs out, the node logs what is missing and goes on.
"""

from __future__ import annotations

import threading
from collections.abc import Iterable

__all__ = ["ENDPOINTS_TOPIC", "FRAMES_TOPIC", "MATCH_TIMEOUT_S", "OUTSTANDING", "PEERS_TIMEOUT_S", "PROGRESS_TOPIC",
           "READY_INPUTS_PARAM", "READY_PEERS_PARAM", "PeerWait", "announce_endpoints", "announce_ready", "backlog",
           "drain", "progress_publisher", "progress_qos", "ready_peers_of", "report_frames", "report_state",
           "unmatched", "wait_until_matched"]

#: The progress / handshake topic (not part of the recorded contract).
PROGRESS_TOPIC = "/fluo/progress"
#: The stream a paced consumer counts in its reports (``count:/sync/image``), as the sync counts it.
FRAMES_TOPIC = "/sync/image"
#: The count of frames a consumer has received and not finished with, in its reports.
OUTSTANDING = "outstanding"
#: How long ``ready`` waits for DDS to match a node to the peers it already knows (s).
MATCH_TIMEOUT_S = 5.0
#: The ROS parameter naming the topics a node must have matched a writer of before it says ``ready``
#: (comma-separated; ``fluo run --processes`` passes each frame consumer its input topic).
READY_INPUTS_PARAM = "ready_inputs"
#: The ROS parameter naming the other nodes of the run (comma-separated roles; ``fluo run --processes``): the
#: node says ``ready`` once it is matched to each one's endpoints on the topics they share (:class:`PeerWait`).
READY_PEERS_PARAM = "ready_peers"
#: Where each node says which contract topics it reads and writes (latched; not part of the recorded contract).
ENDPOINTS_TOPIC = "/fluo/endpoints"
#: How long ``ready`` waits for the named peers to be built and matched (s): the node processes of a run start
#: at once on two cores, and one that imports torch or compiles a renderer takes 10-20 s.
PEERS_TIMEOUT_S = 60.0


def progress_qos(depth: int = 1):
    """Reliable, transient-local QoS of ``/fluo/progress``: a late joiner (another process) sees each
    writer's last state. Writers keep 1, readers ``depth``."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


def announce_ready(node, role: str | None = None) -> bool:
    """Publish ``ready`` for ``node`` on ``/fluo/progress`` (a ``diagnostic_msgs/DiagnosticStatus`` whose
    ``name`` is the role), unless the node has its own progress channel (attribute ``progress``).

    Parameters
    ----------
    node : rclpy.node.Node
        A constructed node; the publisher is kept on it (transient-local: the announcement stays
        readable for late joiners while the node lives).
    role : str, optional
        Default: the node's name (our nodes are named after their roles).

    Returns
    -------
    bool
        True if this call announced, False if the node announces through its own channel.
    """
    if getattr(node, "progress", None) is not None:
        announce_endpoints(node, role)  # (it gates its own "ready" or first frame: PeerWait)
        return False
    if not node.has_parameter(READY_INPUTS_PARAM):
        node.declare_parameter(READY_INPUTS_PARAM, "")
    inputs = [t for t in str(node.get_parameter(READY_INPUTS_PARAM).value).split(",") if t]
    peers = ready_peers_of(node, role)  # (announces the node's endpoints)
    if peers:
        PeerWait(node, peers).wait()  # (not spun yet: it takes the announcements itself)
    wait_until_matched(node, inputs)
    report_state(node, role, "ready", {})
    return True


def ready_peers_of(node, role: str | None = None) -> list[str]:
    """Announce ``node``'s endpoints (:func:`announce_endpoints`) and return the roles of its
    ``ready_peers`` parameter (declared here if the node has not; empty: wait for no one)."""
    announce_endpoints(node, role)
    if not node.has_parameter(READY_PEERS_PARAM):
        node.declare_parameter(READY_PEERS_PARAM, "")
    return [r.strip() for r in str(node.get_parameter(READY_PEERS_PARAM).value).split(",") if r.strip()]


def _contract_topics() -> frozenset[str]:
    from fluo_common.topics import TOPICS

    return frozenset(t for t in TOPICS if not t.startswith("/fluo/"))


def _endpoints_qos():
    """Reliable, transient-local, keep the last: a late joiner reads every node's announcement."""
    return progress_qos(1)


def announce_endpoints(node, role: str | None = None, also: Iterable = ()) -> None:
    """Say on :data:`ENDPOINTS_TOPIC` which contract topics ``node`` reads and writes (once per node; a
    ``diagnostic_msgs/DiagnosticStatus``: ``name`` the role, ``hardware_id`` the node's fully qualified
    name, values ``reads`` / ``writes`` with comma-separated topics and ``nodes``, the fully qualified names
    of the node and of the helper nodes in ``also`` whose endpoints it counts as its own, e.g. the hidden
    reader of :class:`fluo_common.ros.raw_take.RawReader`). Call it once the node is built."""
    if getattr(node, "_fluo_endpoints_pub", None) is not None:
        return
    from diagnostic_msgs.msg import DiagnosticStatus, KeyValue

    topics = _contract_topics()
    owners = [node, *also]
    reads = sorted({s.topic_name for n in owners for s in n.subscriptions if s.topic_name in topics})
    writes = sorted({p.topic_name for n in owners for p in n.publishers if p.topic_name in topics})
    pub = node.create_publisher(DiagnosticStatus, ENDPOINTS_TOPIC, _endpoints_qos())
    node._fluo_endpoints_pub = pub
    msg = DiagnosticStatus()
    msg.name = role or node.get_name()
    msg.message = "endpoints"
    msg.hardware_id = node.get_fully_qualified_name()
    msg.values = [KeyValue(key="reads", value=",".join(reads)), KeyValue(key="writes", value=",".join(writes)),
                  KeyValue(key="nodes", value=",".join(n.get_fully_qualified_name() for n in owners))]
    pub.publish(msg)


def _split_fqn(fqn: str) -> tuple[str, str]:
    """``"/ns/name"`` -> ``("name", "/ns")``; ``"/name"`` -> ``("name", "/")``."""
    ns, _, name = fqn.rpartition("/")
    return name, ns or "/"


class PeerWait:
    """Whether ``node`` is matched to every named peer (module docstring), polled without an executor.

    Parameters
    ----------
    node : rclpy.node.Node
        A built node; :meth:`pending` reads the peers' announcements from a subscription of its own that no
        executor spins (taken here).
    peers : list of str
        Roles whose endpoints must be announced and matched.
    timeout_s : float
        For :meth:`wait` and :meth:`done`.
    also : iterable of rclpy.node.Node
        Helper nodes whose readers and writers are the node's too (as in :func:`announce_endpoints`).
    """

    def __init__(self, node, peers: Iterable[str], timeout_s: float = PEERS_TIMEOUT_S, also: Iterable = ()):
        from diagnostic_msgs.msg import DiagnosticStatus

        self._node = node
        self._owners = [node, *also]
        self.peers = [p for p in peers if p != node.get_name()]
        self._known: dict[str, tuple[set, set[str], set[str]]] = {}  # role -> ({(name, ns)}, reads, writes)
        self._lock = threading.Lock()
        # a spun node's executor hands the announcements to _record; an unspun one's are taken in _take
        self._sub = None if not self.peers else node.create_subscription(
            DiagnosticStatus, ENDPOINTS_TOPIC, self._record, progress_qos(200))
        self._started: float | None = None  # the bound runs from the first check (done, wait), not from here
        self._deadline = 0.0
        self._timeout_s = timeout_s
        self.finished = not self.peers
        self.left: list[str] = []

    def _take(self) -> None:
        if self._sub is not None:
            for msg in drain(self._sub, 256):
                self._record(msg)

    def _record(self, msg) -> None:
        vals = {kv.key: kv.value for kv in msg.values}
        nodes = {_split_fqn(f) for f in [msg.hardware_id, *vals.get("nodes", "").split(",")] if f}
        with self._lock:
            self._known[msg.name] = (nodes, {t for t in vals.get("reads", "").split(",") if t},
                                     {t for t in vals.get("writes", "").split(",") if t})

    def pending(self) -> list[str]:
        """What is not yet there: ``"sync (not built)"``, ``"reader /sync/markers: sync's writer"``-style
        descriptions, then :func:`unmatched`'s; empty once everything is matched."""
        self._take()
        with self._lock:
            known = dict(self._known)
        out = [f"{p} (not built)" for p in self.peers if p not in known]
        for role in self.peers:
            if role not in known:
                continue
            nodes, reads, writes = known[role]
            for own in self._owners:
                for sub in list(own.subscriptions):
                    if sub.topic_name in writes and not any(
                            (i.node_name, i.node_namespace) in nodes for i in own.get_publishers_info_by_topic(
                                sub.topic_name)):
                        out.append(f"reader {sub.topic_name}: {role}'s writer not discovered")
                for pub in list(own.publishers):
                    if pub.topic_name in reads and not any(
                            (i.node_name, i.node_namespace) in nodes for i in own.get_subscriptions_info_by_topic(
                                pub.topic_name)):
                        out.append(f"writer {pub.topic_name}: {role}'s reader not discovered")
        if out:
            return out
        return [u for own in self._owners for u in unmatched(own)]

    def done(self) -> bool:
        """Non-blocking: True once matched, or once the wait ran out (logged with what was missing)."""
        import time

        if self.finished:
            return True
        if self._started is None:
            self._started = time.monotonic()
            self._deadline = self._started + self._timeout_s
        self.left = self.pending()
        if self.left:
            self._last_left = self.left
        if not self.left:
            self.finished = True
            waited = time.monotonic() - self._started
            if waited > 1.0:  # worth a line in the log: what the node waited for
                self._node.get_logger().info(f"matched to {len(self.peers)} peers after {waited:.1f} s (last "
                                             f"missing: {', '.join(getattr(self, '_last_left', []))})")
        elif time.monotonic() >= self._deadline:
            self.finished = True
            self._node.get_logger().warning(f"ready after {self._timeout_s:.0f} s without: {', '.join(self.left)}")
        if self.finished and self._sub is not None:
            sub, self._sub = self._sub, None
            try:
                self._node.destroy_subscription(sub)
            except Exception:  # destroyed with the node already
                pass
        return self.finished

    def wait(self, poll_s: float = 0.05, stop: threading.Event | None = None) -> list[str]:
        """Block (not on an executor thread) until :meth:`done`; returns what was still missing."""
        import time

        while not self.done():
            if stop is not None and stop.is_set():
                break
            time.sleep(poll_s)
        return self.left


def _type_name(msg_type) -> str:
    """``sensor_msgs/msg/Image`` for the class ``sensor_msgs.msg.Image``."""
    return f"{msg_type.__module__.split('.')[0]}/msg/{msg_type.__name__}"


def unmatched(node, inputs: Iterable[str] = ()) -> list[str]:
    """The node's readers and writers that DDS has not yet matched to every peer the graph knows.

    A reader is unmatched while it is matched to fewer writers than discovery knows of its topic, counting
    only other nodes' writers of the same type whose QoS is compatible with the reader's (a foreign type on
    our topic, or a best-effort ``ros2 topic echo``, never matches and is not waited for); a writer likewise
    with readers. A reader of a topic in ``inputs`` is also unmatched while it has no writer at all: a
    process restarted mid-run waits until it has discovered, and matched, the writer of its frames.

    Parameters
    ----------
    node : rclpy.node.Node
    inputs : iterable of str
        Topics the node must have at least one matched writer of.

    Returns
    -------
    list of str
        ``"reader /sync/markers (1 of 2 writers)"``-style descriptions; empty when all are matched.
    """
    from rclpy.qos import QoSCompatibility, qos_check_compatible

    me = (node.get_name(), node.get_namespace())
    need = set(inputs)

    def peers(infos, type_name, compatible) -> int:
        n = 0
        for info in infos:
            if (info.node_name, info.node_namespace) == me or info.topic_type != type_name:
                continue
            if compatible(info.qos_profile) != QoSCompatibility.ERROR:
                n += 1
        return n

    out = []
    for sub in list(node.subscriptions):
        topic = sub.topic_name
        known = peers(node.get_publishers_info_by_topic(topic), _type_name(sub.msg_type),
                      lambda q, s=sub: qos_check_compatible(q, s.qos_profile)[0])
        own = sum(1 for p in node.publishers if p.topic_name == topic)  # a reader matches its node's writer
        matched = sub.get_publisher_count() - own
        if matched < known or (topic in need and matched < 1):
            out.append(f"reader {topic} ({max(matched, 0)} of {max(known, topic in need)} writers)")
    for pub in list(node.publishers):
        topic = pub.topic_name
        known = peers(node.get_subscriptions_info_by_topic(topic), _type_name(pub.msg_type),
                      lambda q, p=pub: qos_check_compatible(p.qos_profile, q)[0])
        own = sum(1 for s in node.subscriptions if s.topic_name == topic)
        matched = pub.get_subscription_count() - own
        if matched < known:
            out.append(f"writer {topic} ({max(matched, 0)} of {known} readers)")
    return out


def wait_until_matched(node, inputs: Iterable[str] = (), timeout_s: float = MATCH_TIMEOUT_S,
                       poll_s: float = 0.01) -> list[str]:
    """Wait until :func:`unmatched` is empty (DDS matches on its own threads: nothing is spun), at most
    ``timeout_s``; a wait that runs out is logged with what is still unmatched.

    Parameters
    ----------
    node : rclpy.node.Node
    inputs : iterable of str
        See :func:`unmatched`.
    timeout_s : float
        Bound of the wait (s).
    poll_s : float
        Interval between checks (s).

    Returns
    -------
    list of str
        What was still unmatched when the wait ended (empty when everything matched).
    """
    import time

    deadline = time.monotonic() + timeout_s
    left = unmatched(node, inputs)
    while left and time.monotonic() < deadline:
        time.sleep(poll_s)
        left = unmatched(node, inputs)
    if left:
        node.get_logger().warning(f"ready after {timeout_s:.0f} s with peers not matched: {', '.join(left)}")
    return left


def report_frames(node, finished: int, outstanding: int, role: str | None = None) -> None:
    """Report on ``/fluo/progress`` how far ``node`` is with the ``/sync/image`` frames (``running``):
    ``count:/sync/image`` = ``finished`` (worked, failed, dropped, left to another worker or parked
    waiting for an input) and ``count:outstanding`` = ``outstanding`` (received, not finished with: its
    work queue). ``fluo run --fast`` holds the MoCap replay back while a role's outstanding frames exceed
    its ``fast_backlog`` (:class:`fluo_common.plugins.RoleSpec`), and ``--processes`` ends a run only when
    no role has any. Thread-safe; called on a worker thread after each frame."""
    report_state(node, role, "running", {FRAMES_TOPIC: int(finished), OUTSTANDING: int(outstanding)})


def backlog(consumer_counts: dict) -> int:
    """The frames a consumer has in hand by its last report (:func:`report_frames`; 0 for a ``ready``).

    Its own count, not the sync's count minus what it finished: the images the sync holds (for its clock
    lock, or for the markers after their exposure) need more MoCap frames to come out, and a restarted
    process starts counting from 0; measured against the sync, both stalled the graph (240 s). The sync's
    lock releases its held images in one burst (~16 frames) on top, which the consumers' queues are sized
    for.
    """
    return int(consumer_counts.get(OUTSTANDING, 0))


def drain(subscription, limit: int = 64):
    """Yield the messages already waiting in ``subscription``'s queue (at most ``limit``), in order.

    Called from the subscription's own callback (or polled, for a subscription no executor spins yet:
    :class:`PeerWait`): rclpy's executors take one message per wake-up and
    rebuild the wait set of every entity of the node each time (~0.1-0.2 ms of Python); a 100 Hz
    stream burst in ``--fast`` is far cheaper taken in one go. Same take as the executor's
    (``raw`` subscriptions give bytes); a destroyed subscription ends the iteration.
    """
    from rclpy.exceptions import InvalidHandle

    for _ in range(limit):
        try:
            with subscription.handle:
                got = subscription.handle.take_message(subscription.msg_type, subscription.raw)
        except InvalidHandle:
            return
        if got is None:
            return
        yield got[0]


_CREATE_LOCK = threading.Lock()


def progress_publisher(node):
    """The node's ``/fluo/progress`` writer, made once (thread-safe: a recorder reports from its writer thread
    while the executor thread may report too); its lock keeps one node's reports in order.

    Parameters
    ----------
    node : rclpy.node.Node

    Returns
    -------
    rclpy.publisher.Publisher
    """
    pub = getattr(node, "_fluo_ready_pub", None)
    if pub is not None:
        return pub
    from diagnostic_msgs.msg import DiagnosticStatus

    with _CREATE_LOCK:
        if getattr(node, "_fluo_ready_pub", None) is None:
            node._fluo_ready_lock = threading.Lock()
            node._fluo_ready_pub = node.create_publisher(DiagnosticStatus, PROGRESS_TOPIC, progress_qos())
    return node._fluo_ready_pub


def report_state(node, role: str | None, state: str, counts: dict[str, int]) -> None:
    """Publish ``state`` and ``counts`` for ``role`` (default: the node's name) on ``/fluo/progress``. The
    runner of ``fluo run --processes`` speaks for a dead node this way (``restarting``, with every frame
    outstanding, so that the replay waits for its successor)."""
    from diagnostic_msgs.msg import DiagnosticStatus, KeyValue

    pub = progress_publisher(node)
    msg = DiagnosticStatus()
    msg.name = role or node.get_name()
    msg.message = state
    msg.hardware_id = node.get_fully_qualified_name()
    msg.values = [KeyValue(key=f"count:{k}", value=str(int(v))) for k, v in counts.items()]
    with node._fluo_ready_lock:  # reports of one role must leave in order
        try:
            pub.publish(msg)
        except Exception:  # context shut down at exit
            pass
