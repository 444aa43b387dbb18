"""ROS nodes of fluo_init (thin adapters around the cores)."""
