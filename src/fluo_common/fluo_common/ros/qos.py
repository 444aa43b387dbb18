"""QoS profiles for the contract's topics."""

from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from fluo_common.topics import QosSpec, topic

__all__ = ["IMAGE_BURST_DEPTH", "deep_qos", "qos_for", "qos_profile"]

#: History of the fluoroscopy image writer and of the sync's image reader: a ``fluo run --fast`` credit
#: window (150 MoCap frames: 1.25-1.5 s at 100-120 Hz) of a 30 Hz cine is up to 45 images sent in a few
#: ticks, plus the images of one tick. With 30, a real 30 Hz cine lost 15 of 96 images in --fast (issue 17).
IMAGE_BURST_DEPTH = 64


def qos_profile(spec: QosSpec) -> QoSProfile:
    if spec.reliability not in ("reliable", "best_effort"):
        raise ValueError(f"reliability must be 'reliable' or 'best_effort', got {spec.reliability!r}")
    if spec.durability not in ("volatile", "transient_local"):
        raise ValueError(f"durability must be 'volatile' or 'transient_local', got {spec.durability!r}")
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=spec.depth,
        reliability=ReliabilityPolicy.RELIABLE if spec.reliability == "reliable" else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL
        if spec.durability == "transient_local"
        else DurabilityPolicy.VOLATILE,
    )


def qos_for(topic_name: str) -> QoSProfile:
    """The contract's QoS profile for ``topic_name``."""
    return qos_profile(topic(topic_name).qos)


def deep_qos(topic_name: str, depth: int) -> QoSProfile:
    """The contract's QoS of ``topic_name`` with a history of at least ``depth`` messages.

    Depth is not part of QoS matching; a consumer that may stall (a loaded machine, the GIL) keeps up
    to ``depth`` messages instead of losing the oldest after the contract's depth, and a publisher
    that bursts keeps them for late or slow readers.
    """
    q = qos_for(topic_name)
    q.depth = max(q.depth, int(depth))
    return q
