"""Environment that the PyPI rclpy wheels need and nothing sets for us."""

from __future__ import annotations

import os
import sys
from pathlib import Path

__all__ = ["ensure_ros_environment", "share_dir"]

def ensure_ros_environment() -> None:
    """Point ``AMENT_PREFIX_PATH`` at this interpreter's prefix when unset or lacking it.

    The message definitions (``share/<pkg>/msg/*.msg``) of the ``ros-jazzy-*`` wheels live under
    ``sys.prefix``; ament_index lookups (and our MCAP schema builder) search ``AMENT_PREFIX_PATH``.
    """
    prefix = sys.prefix
    current = os.environ.get("AMENT_PREFIX_PATH", "")
    parts = [p for p in current.split(os.pathsep) if p]
    if prefix not in parts and (Path(prefix) / "share").is_dir():
        os.environ["AMENT_PREFIX_PATH"] = os.pathsep.join([*parts, prefix])
    os.environ.setdefault("ROS_PYTHON_CHECK_FIELDS", "0")


def share_dir(package: str) -> Path:
    """``share/<package>`` of the first prefix in ``AMENT_PREFIX_PATH`` that has it."""
    ensure_ros_environment()
    for prefix in os.environ["AMENT_PREFIX_PATH"].split(os.pathsep):
        d = Path(prefix) / "share" / package
        if d.is_dir():
            return d
    raise FileNotFoundError(
        f"package {package!r} not found under AMENT_PREFIX_PATH={os.environ['AMENT_PREFIX_PATH']!r}"
    )
