"""MCAP recording and playback cores (no rclpy)."""
