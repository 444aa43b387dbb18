"""ROS nodes of fluo_mocap_bringup (thin adapters around the cores)."""
