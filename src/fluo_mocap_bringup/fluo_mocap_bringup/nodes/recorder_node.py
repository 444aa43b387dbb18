"""``recorder_node``: the MCAP recorder alone in its process.

Usage::

    recorder_node --ros-args -p output:=out.mcap                      # every contract topic
    python -m fluo_mocap_bringup.nodes.recorder_node --ros-args -p output:=out.mcap \\
        -p topics:="['/fluoro/image', '/fluoro/exposure']" -p zstd:=true -p split_duration_s:=60.0

SIGINT (Ctrl-C) and SIGTERM close the file cleanly (summary, indexes); after SIGKILL the complete
chunks come back with ``fluo bag recover``.
"""

from __future__ import annotations

import signal
import sys

from fluo_common.ros.node_main import run_node
from fluo_mocap_bringup.ros.recorder import RecorderNode

__all__ = ["RecorderNode", "main"]


def _sigterm_as_interrupt(signum, frame):
    raise KeyboardInterrupt


def main(args=None):
    # SIGTERM's default would end the process without closing the file; make it a Ctrl-C. Installed
    # before rclpy.init so rclpy's own handler chains to it.
    signal.signal(signal.SIGTERM, _sigterm_as_interrupt)
    return run_node(RecorderNode, args)


if __name__ == "__main__":
    sys.exit(main())
