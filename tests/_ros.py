"""Helpers for tests that start real rclpy nodes (Fast DDS).

The test process gets its own ROS_DOMAIN_ID and localhost-only discovery (tests/conftest.py sets them
before any test module imports rclpy), so parallel test runs do not hear each other.
"""

from __future__ import annotations

import time


def spin_until(executor, cond, timeout_s: float = 10.0) -> bool:
    """Spin ``executor`` until ``cond()`` holds or ``timeout_s`` passes; returns ``cond()``."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if cond():
            return True
        executor.spin_once(timeout_sec=0.02)
    return cond()
