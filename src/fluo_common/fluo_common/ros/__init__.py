"""The ROS side of the shared contract: QoS profiles, message conversions, environment set-up.

Only modules under ``*/ros/`` and ``*/nodes/`` may import rclpy or message packages (a test checks it).
"""

from fluo_common.ros.env import ensure_ros_environment

ensure_ros_environment()
