"""ROS nodes of fluo_calib (thin adapters around the cores)."""
