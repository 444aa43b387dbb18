"""QoS as rosbag2 stores it in a bag (``offered_qos_profiles``), to and from rclpy profiles."""

from __future__ import annotations

from collections.abc import Sequence

import yaml
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from fluo_common.topics import QosSpec
from fluo_mocap_bringup.bag.writer import qos_profile_dict, qos_profiles_yaml

__all__ = ["adapted_profile", "offered_yaml", "profile_dict", "profile_from_yaml", "spec_dict"]


def _name(policy) -> str:
    return getattr(policy, "name", str(policy)).lower()


def profile_dict(qos: QoSProfile) -> dict:
    """A :func:`qos_profile_dict` of an rclpy profile (e.g. a publisher's offered QoS)."""
    return qos_profile_dict(
        history=_name(qos.history),
        depth=qos.depth,
        reliability=_name(qos.reliability),
        durability=_name(qos.durability),
        deadline_ns=qos.deadline.nanoseconds,
        lifespan_ns=qos.lifespan.nanoseconds,
        liveliness=_name(qos.liveliness),
        liveliness_lease_duration_ns=qos.liveliness_lease_duration.nanoseconds,
        avoid_ros_namespace_conventions=qos.avoid_ros_namespace_conventions,
    )


def spec_dict(spec: QosSpec) -> dict:
    """A :func:`qos_profile_dict` of a contract QoS (used when no publisher is visible)."""
    return qos_profile_dict(depth=spec.depth, reliability=spec.reliability, durability=spec.durability)


def offered_yaml(profiles: Sequence[QoSProfile]) -> str:
    return qos_profiles_yaml([profile_dict(p) for p in profiles])


def adapted_profile(offered: Sequence[dict], *, depth: int) -> QoSProfile:
    """A profile that matches every offered one (rosbag2's adaptive choice).

    Reliable only if every publisher is reliable; transient-local only if every publisher is.
    """
    rel = [str(o.get("reliability", "")).lower() for o in offered]
    dur = [str(o.get("durability", "")).lower() for o in offered]
    reliable = bool(rel) and all(r in ("reliable", "1") for r in rel)
    latched = bool(dur) and all(d in ("transient_local", "1") for d in dur)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
    )


def profile_from_yaml(text: str, *, depth: int = 10) -> QoSProfile | None:
    """The publisher profile for a bag topic from its ``offered_qos_profiles``; None if absent."""
    if not text.strip():
        return None
    try:
        items = yaml.safe_load(text)
    except yaml.YAMLError:
        return None
    if not isinstance(items, list) or not items:
        return None
    items = [i for i in items if isinstance(i, dict)]
    # integers of the older (v8) form: reliability 1 = reliable, durability 1 = transient_local
    return adapted_profile(items, depth=depth) if items else None
