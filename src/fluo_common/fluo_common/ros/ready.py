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

__all__ = ["PROGRESS_TOPIC", "announce_ready", "progress_qos"]

#: The progress / handshake topic (not part of the recorded contract).
PROGRESS_TOPIC = "/fluo/progress"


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
    from diagnostic_msgs.msg import DiagnosticStatus

    if getattr(node, "progress", None) is not None:
        return False
    pub = getattr(node, "_fluo_ready_pub", None)
    if pub is None:
        pub = node.create_publisher(DiagnosticStatus, PROGRESS_TOPIC, progress_qos())
        node._fluo_ready_pub = pub
    msg = DiagnosticStatus()
    msg.name = role or node.get_name()
    msg.message = "ready"
    msg.hardware_id = node.get_fully_qualified_name()
    pub.publish(msg)
    return True
