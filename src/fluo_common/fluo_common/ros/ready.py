"""Start-up handshake on ``/fluo/progress``: every node of a run says ``ready`` once it is built.

The MoCap replay, the clock of a replayed session, waits for every role of the run to say ``ready``
before its first frame (``wait_for``), so a node that takes seconds to build (the registration node loads
a CT and compiles its renderer, the segmentation node a model) misses nothing, and a node that has
nothing to say (no calibration, no model) still says ``ready`` and makes nobody wait for a timeout
(issue 15). Nodes that publish their own progress (the replays, the sync:
``fluo_mocap_bringup.ros.progress.ProgressChannel``) announce through it; the others through
:func:`announce_ready`, which :func:`fluo_common.ros.node_main.run_node` and the in-process runner call
right after constructing a node (its subscriptions exist by then).
"""

from __future__ import annotations

__all__ = ["FRAMES_TOPIC", "OUTSTANDING", "PROGRESS_TOPIC", "announce_ready", "backlog", "progress_qos",
           "report_frames", "report_state"]

#: The progress / handshake topic (not part of the recorded contract).
PROGRESS_TOPIC = "/fluo/progress"
#: The stream a paced consumer counts in its reports (``count:/sync/image``), as the sync counts it.
FRAMES_TOPIC = "/sync/image"
#: The count of frames a consumer has received and not finished with, in its reports.
OUTSTANDING = "outstanding"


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
    report_state(node, role, "ready", {})
    return True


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
