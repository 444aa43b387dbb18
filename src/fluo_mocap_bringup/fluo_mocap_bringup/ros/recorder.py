"""MCAP recorder node: raw subscriptions (no deserialisation), rosbag2-compatible files.

Subscribes with ``raw=True``, so the callback receives the CDR bytes exactly as sent, and hands them
to a writer thread (bounded by bytes, overflow dropped and counted) that feeds
:class:`fluo_mocap_bringup.bag.writer.BagWriter`. Types of the contract topics come from
``fluo_common.topics.TOPICS``; other topics are found by graph discovery. A topic whose type is not
installed is skipped with a warning while the others keep recording.

Used by the graph runner (role ``recorder``), by ``fluo bag record`` and by the ``recorder_node``
console script.
"""

from __future__ import annotations

import importlib
import threading
import time
from collections import deque
from dataclasses import dataclass
from functools import partial
from pathlib import Path

from rclpy.node import Node
from rclpy.qos import HistoryPolicy

from fluo_common.ros.env import ensure_ros_environment
from fluo_common.ros.params import declare_config
from fluo_common.ros.qos import qos_profile
from fluo_common.ros.ready import OUTSTANDING, report_state
from fluo_common.ros.status import StatusReporter
from fluo_common.topics import TOPICS
from fluo_mocap_bringup.bag.schema import UnknownTypeError, msg_definition, share_dirs_from_env, type_hash
from fluo_mocap_bringup.bag.writer import BagWriter, WriterConfig, qos_profiles_yaml
from fluo_mocap_bringup.plugin import RECORDER, RECORDER_BACKLOG_IMAGES
from fluo_mocap_bringup.ros.qos_yaml import adapted_profile, profile_dict, spec_dict

__all__ = ["RecorderConfig", "RecorderNode", "default_topics", "import_message_type"]

#: Never recorded unless named: ROS's own bookkeeping topics.
_HIDDEN = ("/rosout", "/parameter_events")
#: The message type whose queued messages the recorder reports as its ``--fast`` backlog.
IMAGE_TYPE = "sensor_msgs/msg/Image"
#: While image messages wait, the writer reports its backlog at least every this many images written.
REPORT_EVERY_IMAGES = 16
#: Subscription depth for streams: a recorder must ride out bursts (images at 15 Hz, markers at 100 Hz).
_STREAM_DEPTH = 100
#: Seconds of a stream of small messages (markers, pulses, poses) its subscription holds: 3000 marker frames
#: at 100 Hz, about 15 MB of a 30-marker set.
SMALL_STREAM_S = 30


def default_topics() -> list[str]:
    """Every topic of the contract except ``/clock``."""
    return [name for name in TOPICS if name != "/clock"]


def import_message_type(type_name: str):
    """The Python class of ``pkg/msg/Name`` (importlib of ``pkg.msg``).

    Raises
    ------
    ImportError
        With a message naming the type, when it is not installed.
    """
    parts = type_name.split("/")
    if len(parts) == 2:
        parts = [parts[0], "msg", parts[1]]
    if len(parts) != 3:
        raise ImportError(f"message type {type_name!r} is not of the form pkg/msg/Name")
    pkg, kind, name = parts
    try:
        module = importlib.import_module(f"{pkg}.{kind}")
        return getattr(module, name)
    except (ImportError, AttributeError) as exc:
        raise ImportError(f"message type {type_name} is not installed here ({exc})") from None


@dataclass(frozen=True)
class RecorderConfig:
    """Recorder options (ROS parameters and ``fluo bag record`` flags fill it).

    Attributes
    ----------
    output : str
        ``.mcap`` path; "" gives ``recording_<YYYYmmdd-HHMMSS>.mcap`` in the working directory.
    topics : tuple of str
        Topics to record; empty = every contract topic except ``/clock``.
    all_topics : bool
        Also record every other topic that appears on the graph (not /rosout, /parameter_events).
    zstd, split_size_mb, split_duration_s : see :class:`~fluo_mocap_bringup.bag.writer.WriterConfig`.
    max_queue_mb : float
        Messages waiting for the writer thread beyond this many MB are dropped (and counted).
    discovery_period_s : float
        How often the graph is searched for topics not subscribed yet.
    """

    output: str = ""
    topics: tuple[str, ...] = ()
    all_topics: bool = False
    zstd: bool = False
    split_size_mb: float = 0.0
    split_duration_s: float = 0.0
    max_queue_mb: float = 512.0
    discovery_period_s: float = 0.5

    def __post_init__(self) -> None:
        if self.max_queue_mb <= 0:
            raise ValueError(f"max_queue_mb must be > 0, got {self.max_queue_mb}")
        if self.discovery_period_s <= 0:
            raise ValueError(f"discovery_period_s must be > 0, got {self.discovery_period_s}")
        for t in self.topics:
            if not t.startswith("/"):
                raise ValueError(f"topic {t!r} in 'topics' must be absolute (start with '/')")

    def output_path(self) -> Path:
        if self.output:
            return Path(self.output)
        return Path(f"recording_{time.strftime('%Y%m%d-%H%M%S')}.mcap")


class RecorderNode(Node):
    """Record topics to MCAP (ros2 profile; opens in Foxglove, rosbag2 tooling and rosbags).

    Parameters (ROS)
    ----------------
    output, topics, all, zstd, split_size_mb, split_duration_s, max_queue_mb, discovery_period_s
        The fields of :class:`RecorderConfig` (``all`` is ``all_topics``), with its types and
        defaults (declared from the dataclass by :func:`fluo_common.ros.params.declare_config`):
        ``output`` string ("" = ``recording_<date-time>.mcap``; with splitting ``<stem>_<i>.mcap``),
        ``topics`` string array (unset = every contract topic except /clock), ``all`` bool (also
        any other topic seen on the graph), ``zstd`` bool (zstd-compressed chunks, slower, ~18 %
        smaller on fluoroscopy frames), ``split_size_mb`` / ``split_duration_s`` double (0 = off),
        ``max_queue_mb`` double (backlog limit of the writer thread; beyond it messages are dropped
        and counted), ``discovery_period_s`` double.
    session : string
        Accepted (the runner passes it to every node) and unused.

    Example::

        python -m fluo_mocap_bringup.nodes.recorder_node --ros-args -p output:=out.mcap \\
            -p topics:="['/fluoro/image', '/sync/image']"

    ``close()`` finishes the file (SIGINT/SIGTERM do it in ``recorder_node``) and returns the
    summary: ``files``, ``topics`` (topic -> messages written), ``bytes``, ``dropped`` ...
    """

    #: rclpy's events executor fails on raw callbacks that take the message info (fluo_common.ros.executors)
    EXECUTOR = "single"

    def __init__(self, **kwargs):
        super().__init__(kwargs.pop("node_name", "recorder"), **kwargs)
        ensure_ros_environment()
        self.declare_parameter("session", "")
        # every option and default from RecorderConfig (field all_topics is the parameter "all")
        self.config = declare_config(self, RecorderConfig, names={"all_topics": "all"})
        self._share_dirs = share_dirs_from_env()
        self.output = self.config.output_path()
        self._bag = BagWriter(
            self.output,
            WriterConfig(
                zstd=self.config.zstd,
                split_size_mb=self.config.split_size_mb,
                split_duration_s=self.config.split_duration_s,
            ),
        )
        self._lock = threading.Condition()
        self._queue: deque = deque()
        self._queued_bytes = 0
        self._max_queue_bytes = int(self.config.max_queue_mb * 1e6)
        self._received: dict[str, int] = {}
        self._last_log_ns = 0
        self._written: dict[str, int] = {}
        self._dropped: dict[str, int] = {}
        self._skipped: dict[str, str] = {}
        self._pending: dict[str, tuple[str, str]] = {}  # topic -> (type, schema) until first message
        self._announced: set[str] = set()
        self._subs: dict[str, object] = {}
        self._types: dict[str, str] = {}
        # --fast backpressure (issue 15): image messages queued for the writer, reported on /fluo/progress
        self._image_topics: set[str] = set()
        self._queued_images = 0
        self._images_written = 0
        self._max_queued_images = 0
        self._closing = False
        self._summary: dict | None = None
        self._error: str | None = None
        self.status = StatusReporter(self, "recorder")
        self._thread = threading.Thread(target=self._write_loop, name="recorder-writer", daemon=True)
        self._thread.start()
        self._timer = self.create_timer(self.config.discovery_period_s, self._discover)
        self._discover()
        self.get_logger().info(f"recording to {self.output}")

    # -- discovery ------------------------------------------------------------------------------
    def _wanted(self, graph: dict[str, list[str]]) -> list[str]:
        wanted = list(self.config.topics) or default_topics()
        if self.config.all_topics:
            wanted += [t for t in graph if t not in wanted and t not in _HIDDEN]
        return wanted

    def _discover(self) -> None:
        if self._closing:
            return
        graph = dict(self.get_topic_names_and_types())
        for topic in self._wanted(graph):
            if topic in self._subs or topic in self._skipped:
                continue
            spec = TOPICS.get(topic)
            seen = graph.get(topic, [])
            if spec is not None:
                type_name = spec.type_name
                if seen and type_name not in seen:
                    self.status.warn(
                        f"{topic}: graph type {seen} differs from the contract {type_name}; using {seen[0]}"
                    )
                    type_name = seen[0]
            elif seen:
                type_name = seen[0]
            else:
                continue  # not on the graph yet: try again at the next discovery tick
            self._subscribe(topic, type_name, spec)

    def _subscribe(self, topic: str, type_name: str, spec) -> None:
        try:
            cls = import_message_type(type_name)
            schema = msg_definition(type_name, self._share_dirs)
        except (ImportError, UnknownTypeError, ValueError) as exc:
            self._skipped[topic] = str(exc)
            self.status.warn(f"not recording {topic}: {exc}")
            return
        if spec is not None:
            qos = qos_profile(spec.qos)
            if spec.qos.durability == "volatile":
                # at least 4 s of a fast stream (a --fast replay bursts 1.5 s of markers at once); small
                # messages (not images) SMALL_STREAM_S of it: --fast paces the replay by the recorder's image
                # backlog only, and while this process is busy with two full-resolution image streams its
                # executor fell behind /mocap/markers by more than 400 (4 s at 100 Hz) in 2 of 20 runs
                seconds = 4 if type_name == IMAGE_TYPE else SMALL_STREAM_S
                qos.depth = max(qos.depth, _STREAM_DEPTH, int(seconds * (spec.rate_hz or 0)))
        else:
            offered = [profile_dict(i.qos_profile) for i in self.get_publishers_info_by_topic(topic)]
            qos = adapted_profile(offered, depth=_STREAM_DEPTH)
        qos.history = HistoryPolicy.KEEP_LAST
        self._pending[topic] = (type_name, schema)
        self._types[topic] = type_name
        if type_name == IMAGE_TYPE:
            self._image_topics.add(topic)
        self._subs[topic] = self.create_subscription(
            cls, topic, partial(self._on_message, topic), qos, raw=True
        )
        self.get_logger().info(f"recording {topic} [{type_name}]")

    def _offered_qos(self, topic: str) -> str:
        infos = self.get_publishers_info_by_topic(topic)
        if infos:
            return qos_profiles_yaml([profile_dict(i.qos_profile) for i in infos])
        spec = TOPICS.get(topic)
        if spec is not None:
            return qos_profiles_yaml([spec_dict(spec.qos)])
        return ""

    # -- receiving (executor thread): convert and enqueue, nothing else -------------------------
    def _on_message(self, topic: str, data: bytes, info: dict) -> None:
        if self._closing:
            return
        # log time on the node's clock only: under use_sim_time a message that arrives before the first
        # /clock (a latched camera_info) is logged at 0, not at a wall-clock instant decades later
        now_ns = self.get_clock().now().nanoseconds
        log_ns = max(now_ns, self._last_log_ns)
        self._last_log_ns = log_ns
        pub_ns = int(info.get("source_timestamp", 0)) or log_ns
        seq = int(info.get("publication_sequence_number", 0) or 0)
        self._received[topic] = self._received.get(topic, 0) + 1
        header = None
        if topic not in self._announced:
            self._announced.add(topic)
            type_name, schema = self._pending.pop(topic)
            header = ("topic", topic, type_name, schema, self._offered_qos(topic),
                      type_hash(type_name, self._share_dirs))
        with self._lock:
            if header is not None:
                self._queue.append(header)
            if self._queued_bytes + len(data) > self._max_queue_bytes or self._error is not None:
                n = self._dropped.get(topic, 0) + 1
                self._dropped[topic] = n
                self.status.increment("dropped")
                if n == 1 or n % 100 == 0:
                    self.status.warn(f"recorder backlog over {self.config.max_queue_mb} MB: dropped {n} on {topic}")
                self._lock.notify()
                return
            image = topic in self._image_topics
            self._queue.append(("msg", topic, data, log_ns, pub_ns, seq, image))
            self._queued_bytes += len(data)
            if image:
                self._queued_images += 1
                self._max_queued_images = max(self._max_queued_images, self._queued_images)
                if self._queued_images == RECORDER_BACKLOG_IMAGES + 1:  # over the backlog: a --fast replay waits
                    self._report_backlog()
            self._lock.notify()

    def _report_backlog(self) -> None:
        """Tell a ``--fast`` MoCap replay how many image messages wait for the writer (``count:outstanding``
        of role ``recorder`` on ``/fluo/progress``, whatever the node is named); called under ``self._lock``,
        so that reports leave in order."""
        report_state(self, RECORDER, "running", {OUTSTANDING: self._queued_images})

    # -- writing (own thread) -------------------------------------------------------------------
    def _write_loop(self) -> None:
        while True:
            with self._lock:
                while not self._queue and not self._closing:
                    self._lock.wait(timeout=0.25)
                    if not self._queue:
                        break
                item = self._queue.popleft() if self._queue else None
                if item is not None and item[0] == "msg":
                    self._queued_bytes -= len(item[2])
                done = item is None and self._closing
                pending_image = item is not None and item[0] == "msg" and item[6]
            if done:
                return
            if item is None:
                self._safe(self._bag.maybe_flush)
                continue
            if item[0] == "topic":
                _, topic, type_name, schema, qos_text, thash = item
                self._safe(self._bag.add_topic, topic, type_name, schema, qos_profiles=qos_text, type_hash=thash)
            else:
                _, topic, data, log_ns, pub_ns, seq, _image = item
                if self._safe(self._bag.write, topic, data, log_ns, pub_ns, sequence=seq):
                    self._written[topic] = self._written.get(topic, 0) + 1
                else:
                    self._dropped[topic] = self._dropped.get(topic, 0) + 1
                if pending_image:  # written (or failed): no longer in hand
                    with self._lock:
                        self._queued_images -= 1
                        self._images_written += 1
                        n = self._queued_images
                        # back at the backlog (the replay goes on), empty, and now and then
                        if n == RECORDER_BACKLOG_IMAGES or n == 0 or self._images_written % REPORT_EVERY_IMAGES == 0:
                            self._report_backlog()

    def _safe(self, fn, *args, **kwargs) -> bool:
        if self._error is not None:
            return False
        try:
            fn(*args, **kwargs)
            return True
        except (OSError, ValueError, KeyError, RuntimeError) as exc:
            self._error = f"{type(exc).__name__}: {exc}"
            self.status.error(f"recorder stopped writing {self.output}: {self._error}")
            return False

    # -- results --------------------------------------------------------------------------------
    def summary(self) -> dict:
        """Counts so far (or the final ones after :meth:`close`)."""
        if self._summary is not None:
            return dict(self._summary)
        stats = self._bag.stats()
        out = {
            "output": str(self.output),
            "files": stats["files"],
            "topics": dict(self._written),
            "received": dict(self._received),
            "messages": int(sum(self._written.values())),
            "dropped": dict(self._dropped),
            "dropped_total": int(sum(self._dropped.values())),
            "max_queued_images": int(self._max_queued_images),
            "skipped_topics": dict(self._skipped),
            "subscribed": dict(self._types),
            "bytes": 0,
            "payload_bytes": int(stats["payload_bytes"]),
            "error": self._error,
            "closed": False,
        }
        self.status.set("messages", out["messages"])
        self.status.set("dropped", out["dropped_total"])
        return out

    def close(self) -> dict:
        """Stop receiving, drain the writer thread, finish the file(s); idempotent.

        Returns
        -------
        dict
            ``output``, ``files``, ``topics`` (topic -> messages written), ``received``,
            ``messages``, ``dropped`` (topic -> n), ``dropped_total``, ``skipped_topics``
            (topic -> reason), ``bytes`` (file sizes), ``payload_bytes``, ``error``, ``closed``.
        """
        if self._summary is not None:
            return dict(self._summary)
        with self._lock:
            self._closing = True
            self._lock.notify_all()
        self._thread.join()
        out = self.summary()
        try:
            final = self._bag.close()
            out["files"] = final["files"]
            out["bytes"] = final["bytes"]
        except OSError as exc:
            out["error"] = out["error"] or f"{type(exc).__name__}: {exc}"
        out["closed"] = True
        self._summary = out
        self.get_logger().info(
            f"closed {', '.join(out['files'])}: {out['messages']} messages, {out['bytes']} bytes, "
            f"{out['dropped_total']} dropped"
        )
        return dict(out)

    def destroy_node(self):
        self.close()
        return super().destroy_node()

