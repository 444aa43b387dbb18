"""Shared test fixtures.

Real third-party files are read from ``../shared/data`` next to the repository (or ``FLUO_SHARED_DATA``);
tests that need them skip with the reason when the folder or file is absent, and fail instead when
``CI=true`` (CI always has ``shared/`` beside its clone: a missing file there is a breakage).
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from fluo_common.domains import TEST_DOMAINS, pick_domain_id

REPO_ROOT = Path(__file__).resolve().parents[1]

# Real rclpy + Fast DDS in tests: one ROS domain per test process, discovery on this host only, so two
# test runs on one machine (or CI beside a developer) never talk to each other.
os.environ.setdefault("ROS_DOMAIN_ID", str(pick_domain_id(TEST_DOMAINS)))
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")


def _shared_data_dir() -> Path:
    env = os.environ.get("FLUO_SHARED_DATA")
    if env:
        return Path(env)
    return REPO_ROOT.parent / "shared" / "data"


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO_ROOT


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The folder of real third-party files; skips the test when it is absent."""
    d = _shared_data_dir()
    if not d.is_dir():
        _absent(f"real test data not found at {d} (set FLUO_SHARED_DATA)")
    return d


def _absent(reason: str) -> None:
    """Skip with ``reason``; under ``CI=true`` fail with it."""
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail(f"CI=true: {reason}")
    pytest.skip(reason)


@pytest.fixture
def ctx():
    """A fresh rclpy context for one test (shut down afterwards)."""
    import rclpy

    context = rclpy.context.Context()
    rclpy.init(context=context)
    yield context
    if context.ok():
        rclpy.shutdown(context=context)


def shared_file(shared_data: Path, rel: str) -> Path:
    p = shared_data / rel
    if not p.is_file():
        _absent(f"real test file {rel} not found under {shared_data}")
    return p
