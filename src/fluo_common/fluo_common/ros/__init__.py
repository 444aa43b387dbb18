"""The ROS side of the shared contract: QoS profiles (``qos``), message conversions (``messages``),
ROS parameters from config dataclasses (``params``), the bounded worker queue (``work_queue``),
environment set-up (``env``).

Only modules under ``*/ros/`` and ``*/nodes/`` may import rclpy or message packages (a test checks it).
"""

from fluo_common.ros.env import ensure_ros_environment

ensure_ros_environment()
