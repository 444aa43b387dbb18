"""Per-node health on ``/fluo/status`` (diagnostic_msgs/DiagnosticArray, 1 Hz).

Usage inside a node's ``__init__``::

    self.status = StatusReporter(self, "sync")
    self.status.increment("pairs")
    self.status.set("clock_offset_ms", 1.25)
    self.status.warn("image 17 has no pulse")      # level WARN until the next publish

Counters and values are published as key/value pairs; the level is OK, WARN or ERROR depending on the
worst message since the last publish (messages are kept in ``recent`` for summaries).
"""

from __future__ import annotations

import threading
from collections import deque

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

from fluo_common.ros.qos import qos_for

__all__ = ["StatusReporter"]

_LEVELS = {"ok": DiagnosticStatus.OK, "warn": DiagnosticStatus.WARN, "error": DiagnosticStatus.ERROR}


class StatusReporter:
    """Collects a node's counters and problems and publishes them on ``/fluo/status``.

    Parameters
    ----------
    node : rclpy.node.Node
    name : str
        Status name (``DiagnosticStatus.name``), usually the node's role.
    period_s : float
        Publish period.
    """

    def __init__(self, node, name: str, *, period_s: float = 1.0, keep: int = 200):
        self._node = node
        self.name = name
        self._lock = threading.Lock()
        self._values: dict[str, object] = {}
        self._level = DiagnosticStatus.OK
        self._message = ""
        self.recent: deque[tuple[str, str]] = deque(maxlen=keep)
        self._pub = node.create_publisher(DiagnosticArray, "/fluo/status", qos_for("/fluo/status"))
        self._timer = node.create_timer(period_s, self.publish)

    def set(self, key: str, value: object) -> None:
        with self._lock:
            self._values[key] = value

    def increment(self, key: str, by: int = 1) -> int:
        with self._lock:
            v = int(self._values.get(key, 0)) + by
            self._values[key] = v
            return v

    def get(self, key: str, default: object = None) -> object:
        with self._lock:
            return self._values.get(key, default)

    def values(self) -> dict[str, object]:
        with self._lock:
            return dict(self._values)

    def _note(self, level: str, message: str) -> None:
        with self._lock:
            self.recent.append((level, message))
            if _LEVELS[level] > self._level:
                self._level = _LEVELS[level]
            self._message = message

    def warn(self, message: str) -> None:
        self._node.get_logger().warning(message)
        self._note("warn", message)

    def error(self, message: str) -> None:
        self._node.get_logger().error(message)
        self._note("error", message)

    def publish(self) -> None:
        with self._lock:
            st = DiagnosticStatus()
            st.level = self._level
            st.name = self.name
            st.message = self._message or "ok"
            st.hardware_id = self._node.get_fully_qualified_name()
            st.values = [KeyValue(key=k, value=str(v)) for k, v in self._values.items()]
            self._level = DiagnosticStatus.OK
            self._message = ""
        msg = DiagnosticArray()
        msg.header.stamp = self._node.get_clock().now().to_msg()
        msg.status = [st]
        try:
            self._pub.publish(msg)
        except Exception:  # context already shut down at exit: nothing to report to
            pass
