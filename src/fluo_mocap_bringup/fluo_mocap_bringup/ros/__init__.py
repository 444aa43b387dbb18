"""ROS-side tools: runner, recorder, bag player."""
