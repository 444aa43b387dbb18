"""In one process a callback that raises is counted, said on the node's /fluo/status and the node keeps
serving (issue 15): :class:`fluo_mocap_bringup.ros.runner.spin.Spinners`, real rclpy."""

from __future__ import annotations

import time

import pytest

pytestmark = pytest.mark.ros


@pytest.mark.timeout(60)
def test_a_raising_callback_is_reported_and_the_node_keeps_serving(ctx):
    from rclpy.node import Node

    from fluo_common.ros.status import StatusReporter
    from fluo_mocap_bringup.ros.runner.spin import Spinners

    class Flaky(Node):
        def __init__(self):
            super().__init__("flaky", context=ctx)
            self.status = StatusReporter(self, "flaky")
            self.calls = 0
            self.create_timer(0.02, self._tick)

        def _tick(self):
            self.calls += 1
            if self.calls == 3:
                raise RuntimeError("frame 3 is bad")

    node = Flaky()
    spinners = Spinners(ctx)
    spinners.add(node)
    deadline = time.monotonic() + 20
    while node.calls < 10 and time.monotonic() < deadline:
        time.sleep(0.02)
    spinners.stop()
    assert node.calls >= 10  # served after the failure
    assert spinners.errors == ["flaky: RuntimeError: frame 3 is bad"]
    assert ("error", "callback failed: RuntimeError: frame 3 is bad") in list(node.status.recent)
    node.destroy_node()
