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
its reader of ``/sync/markers`` is matched to the running sync's writer. Before, a successor could say
``ready`` while DDS was still matching it; the frames the sync sent in that gap never reached it (14 of 60 in
one CI run), and no one could name them. The wait is bounded and only waits for peers that exist: a node
alone, or first up, does not wait.
"""

from __future__ import annotations

__all__ = ["FRAMES_TOPIC", "MATCH_TIMEOUT_S", "OUTSTANDING", "PROGRESS_TOPIC", "announce_ready", "backlog",
           "progress_qos", "report_frames", "report_state", "unmatched", "wait_until_matched"]

#: The progress / handshake topic (not part of the recorded contract).
PROGRESS_TOPIC = "/fluo/progress"
#: The stream a paced consumer counts in its reports (``count:/sync/image``), as the sync counts it.
FRAMES_TOPIC = "/sync/image"
#: The count of frames a consumer has received and not finished with, in its reports.
OUTSTANDING = "outstanding"
#: How long ``ready`` waits for DDS to match a node to the peers it already knows (s).
MATCH_TIMEOUT_S = 5.0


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
        return False
    wait_until_matched(node)
    report_state(node, role, "ready", {})
    return True


def unmatched(node) -> list[str]:
    """The node's readers and writers that DDS has not yet matched to every peer the graph knows.

    A reader of topic ``t`` is unmatched while ``node.count_publishers(t)`` (the writers discovery knows,
    this node's own among them) exceeds the writers it is matched to plus this node's own writers of ``t``;
    a writer likewise with readers. Peers with incompatible QoS never match: :func:`wait_until_matched`
    bounds the wait for them.

    Parameters
    ----------
    node : rclpy.node.Node

    Returns
    -------
    list of str
        ``"reader /sync/markers (1 of 2 writers)"``-style descriptions; empty when all are matched.
    """
    own_pubs: dict[str, int] = {}
    own_subs: dict[str, int] = {}
    pubs, subs = list(node.publishers), list(node.subscriptions)
    for pub in pubs:
        own_pubs[pub.topic_name] = own_pubs.get(pub.topic_name, 0) + 1
    for sub in subs:
        own_subs[sub.topic_name] = own_subs.get(sub.topic_name, 0) + 1
    out = []
    for sub in subs:
        known = node.count_publishers(sub.topic_name) - own_pubs.get(sub.topic_name, 0)
        matched = sub.get_publisher_count() - own_pubs.get(sub.topic_name, 0)
        if matched < known:
            out.append(f"reader {sub.topic_name} ({max(matched, 0)} of {known} writers)")
    for pub in pubs:
        known = node.count_subscribers(pub.topic_name) - own_subs.get(pub.topic_name, 0)
        matched = pub.get_subscription_count() - own_subs.get(pub.topic_name, 0)
        if matched < known:
            out.append(f"writer {pub.topic_name} ({max(matched, 0)} of {known} readers)")
    return out


def wait_until_matched(node, timeout_s: float = MATCH_TIMEOUT_S, poll_s: float = 0.01) -> list[str]:
    """Wait until :func:`unmatched` is empty (DDS matches on its own threads: nothing is spun), at most
    ``timeout_s``; a wait that runs out is logged with what is still unmatched.

    Parameters
    ----------
    node : rclpy.node.Node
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
    left = unmatched(node)
    while left and time.monotonic() < deadline:
        time.sleep(poll_s)
        left = unmatched(node)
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


def report_state(node, role: str | None, state: str, counts: dict[str, int]) -> None:
    """Publish ``state`` and ``counts`` for ``role`` (default: the node's name) on ``/fluo/progress``. The
    runner of ``fluo run --processes`` speaks for a dead node this way (``restarting``, with every frame
    outstanding, so that the replay waits for its successor)."""
    import threading

    from diagnostic_msgs.msg import DiagnosticStatus, KeyValue

    pub = getattr(node, "_fluo_ready_pub", None)
    if pub is None:
        pub = node.create_publisher(DiagnosticStatus, PROGRESS_TOPIC, progress_qos())
        node._fluo_ready_pub = pub
        node._fluo_ready_lock = threading.Lock()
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
