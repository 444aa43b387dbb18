"""Environment that the PyPI rclpy wheels need and nothing sets for us."""

from __future__ import annotations

import os
import sys
from pathlib import Path

__all__ = ["DEMO_DOMAINS", "TEST_DOMAINS", "ensure_ros_environment", "pick_domain_id", "share_dir"]

#: ROS domains ``fluo demo`` picks its graph's from (when ``ROS_DOMAIN_ID`` is not set).
DEMO_DOMAINS = range(1, 51)
#: ROS domains the tests pick theirs from: apart from the demo's, so ``make run`` beside ``make test`` (or CI)
#: never mixes graphs. ROS 2 documents 0-101 as safe on Linux; the higher ones work where no ephemeral port
#: collides (they have on these machines).
TEST_DOMAINS = range(51, 201)


def pick_domain_id(domains: range, salt: int = 0) -> int:
    """A domain of ``domains`` from this process's id (and ``salt``, for several per process).

    Parameters
    ----------
    domains : range
        :data:`DEMO_DOMAINS` or :data:`TEST_DOMAINS`.
    salt : int
        Varies the pick within one process.

    Returns
    -------
    int
    """
    return domains[(os.getpid() * 7 + salt) % len(domains)]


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
