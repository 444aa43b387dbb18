"""The graph's contract: every topic, its message type, QoS and nominal rate (DESIGN.md).

Plain data, free of ROS imports, so cores, tools and tests can read it; :mod:`fluo_common.ros.qos`
turns a :class:`QosSpec` into an ``rclpy`` profile.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["TOPICS", "QosSpec", "TopicSpec", "topic"]


@dataclass(frozen=True)
class QosSpec:
    """QoS as plain data. ``durability`` is ``"volatile"`` or ``"transient_local"`` (latched)."""

    reliability: str = "reliable"
    durability: str = "volatile"
    depth: int = 10


#: Streams: reliable, depth 10 (ENVIRONMENT.md: paced image publishing at 15 Hz keeps up).
STREAM = QosSpec()
#: Latched state: late joiners get the last message.
LATCHED = QosSpec(durability="transient_local", depth=1)


@dataclass(frozen=True)
class TopicSpec:
    """One row of the contract.

    Attributes
    ----------
    name : str
        Topic name.
    type_name : str
        ROS type as ``pkg/msg/Name``.
    qos : QosSpec
    rate_hz : float or None
        Nominal rate; None for on-change or replay-defined topics.
    description : str
    """

    name: str
    type_name: str
    qos: QosSpec
    rate_hz: float | None
    description: str


_ROWS = [
    TopicSpec("/clock", "rosgraph_msgs/msg/Clock", QosSpec(depth=10), None,
              "simulation clock published by the replay that is the clock source"),
    TopicSpec("/mocap/markers", "visualization_msgs/msg/MarkerArray", STREAM, 100.0,
              "frame 'mocap', one Marker per visible marker, ns = label, metres; occluded markers absent"),
    TopicSpec("/fluoro/exposure", "sensor_msgs/msg/TimeReference", STREAM, 15.0,
              "one per X-ray exposure detected in the C3D analog channel, stamped on the MoCap clock"),
    TopicSpec("/fluoro/image", "sensor_msgs/msg/Image", STREAM, 15.0,
              "mono16/mono8 frames in acquisition order, stamped on the fluoroscope clock"),
    TopicSpec("/fluoro/camera_info", "sensor_msgs/msg/CameraInfo", LATCHED, None,
              "nominal geometry from the session / DICOM"),
    TopicSpec("/calib/camera_info", "sensor_msgs/msg/CameraInfo", LATCHED, None,
              "calibrated intrinsics"),
    TopicSpec("/calib/camera", "geometry_msgs/msg/TransformStamped", LATCHED, None,
              "camera pose in the MoCap frame (T_mocap_from_cam)"),
    TopicSpec("/sync/image", "sensor_msgs/msg/Image", STREAM, 15.0,
              "paired image, stamped with the exposure time on the MoCap clock"),
    TopicSpec("/sync/markers", "visualization_msgs/msg/MarkerArray", STREAM, 15.0,
              "markers interpolated to the exposure instant"),
    TopicSpec("/init/pose", "geometry_msgs/msg/PoseStamped", STREAM, 15.0,
              "initial femur pose in the camera frame"),
    TopicSpec("/register/pose", "geometry_msgs/msg/PoseStamped", STREAM, 15.0,
              "registered femur pose in the camera frame"),
    TopicSpec("/segment/mask", "sensor_msgs/msg/Image", STREAM, 15.0, "mono8 femur mask"),
    TopicSpec("/register/overlay", "sensor_msgs/msg/Image", STREAM, 15.0,
              "fluoroscopy with the registered bone outline"),
    TopicSpec("/fluo/status", "diagnostic_msgs/msg/DiagnosticArray", QosSpec(depth=50), 1.0,
              "per-node health: pairing gaps, drops, failures, timings"),
]

#: name -> TopicSpec
TOPICS: dict[str, TopicSpec] = {row.name: row for row in _ROWS}


def topic(name: str) -> TopicSpec:
    """Look up a topic of the contract; the error lists the known names."""
    try:
        return TOPICS[name]
    except KeyError:
        raise KeyError(f"unknown topic {name!r}; the contract has: {', '.join(TOPICS)}") from None
