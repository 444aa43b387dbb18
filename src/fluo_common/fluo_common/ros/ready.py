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

__all__ = ["FRAMES_TOPIC", "PROGRESS_TOPIC", "announce_ready", "progress_qos", "report_frames"]

#: The progress / handshake topic (not part of the recorded contract).
PROGRESS_TOPIC = "/fluo/progress"
#: The stream a paced consumer counts in its reports (``count:/sync/image``), as the sync counts it.
FRAMES_TOPIC = "/sync/image"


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
    _publish(node, role, "ready", {})
    return True


def report_frames(node, finished: int, role: str | None = None) -> None:
    """Report on ``/fluo/progress`` how many ``/sync/image`` frames ``node`` has finished with
    (``running``, ``count:/sync/image`` = ``finished``): worked, failed, dropped, left to another worker
    or parked waiting for an input. ``fluo run --fast`` holds the MoCap replay back while the sync's count
    runs more than the role's ``fast_backlog`` ahead of it (:class:`fluo_common.plugins.RoleSpec`).
    Thread-safe; called on a worker thread after each frame."""
    _publish(node, role, "running", {FRAMES_TOPIC: int(finished)})


def _publish(node, role: str | None, state: str, counts: dict[str, int]) -> None:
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
