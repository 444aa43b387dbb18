"""ROS 2 nodes of fluo_segment (the only modules here, with ros/, allowed to import rclpy)."""
