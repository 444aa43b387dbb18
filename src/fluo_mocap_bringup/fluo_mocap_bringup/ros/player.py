"""Bag player node: publishes a bag's messages (raw CDR, no deserialisation) with their recorded timing.

rosbag2's everyday options as parameters (``fluo bag play`` maps its flags onto them) and its
pause / resume / step services as ``std_srvs/srv/Trigger`` (``rosbag2_interfaces`` is not available
as a wheel): ``~/pause``, ``~/resume``, ``~/toggle_paused``, ``~/play_next``. A topic whose type is
not installed (or whose encoding is not CDR) is skipped with a warning; the others keep flowing.

Playback runs on its own thread (publishing from it is safe with the single- and multi-threaded
executors, ENVIRONMENT.md); timing comes from :class:`fluo_mocap_bringup.bag.playback.PlaybackClock`.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

from builtin_interfaces.msg import Time
from rclpy.duration import Duration
from rclpy.exceptions import ParameterUninitializedException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from std_srvs.srv import Trigger

from fluo_common.constants import NS_PER_S
from fluo_common.ros.qos import qos_profile
from fluo_common.ros.raw_publish import RawPublisher
from fluo_common.ros.status import StatusReporter
from fluo_common.topics import TOPICS
from fluo_mocap_bringup.bag.playback import PlaybackClock
from fluo_mocap_bringup.bag.reader import BagReader, TopicFilter
from fluo_mocap_bringup.ros.qos_yaml import profile_from_yaml
from fluo_mocap_bringup.ros.recorder import import_message_type

#: Writer history of replayed streams (see PlayerNode._qos).
PUBLISHER_DEPTH = 1000

#: Longest wait at the end for subscribers to acknowledge what was published (s).
ACK_TIMEOUT_S = 10.0

#: Pause after every topic has a subscriber, before the first message (discovery both ways).
SUBSCRIBER_SETTLE_S = 0.5

__all__ = ["PlayerConfig", "PlayerNode"]


@dataclass(frozen=True)
class PlayerConfig:
    """Player options, validated once (ROS parameters and ``fluo bag play`` flags fill it).

    Attributes
    ----------
    bag : str
        ``.mcap`` file, or a folder of split files.
    rate : float
        Playback speed factor (> 0).
    loop : bool
        Start again at the end.
    start_offset_s : float
        Skip this many seconds from the bag's first message.
    duration_s : float
        Play only this many seconds of bag time after the offset (0 = to the end).
    topics, regex, exclude :
        Selection as in rosbag2: exact names or a full-match regex select, ``exclude`` removes.
    clock : bool
        Publish ``/clock`` (bag time) at ``clock_hz``; a recorded /clock is then not replayed.
    clock_hz : float
    start_paused : bool
        Wait for ``~/resume`` (or step with ``~/play_next``).
    delay_s : float
        Wait this long after start-up before the first message.
    wait_for_subscribers_s : float
        Before the first message, wait up to this long until every publisher has a subscriber.
    """

    bag: str
    rate: float = 1.0
    loop: bool = False
    start_offset_s: float = 0.0
    duration_s: float = 0.0
    topics: tuple[str, ...] = ()
    regex: str = ""
    exclude: str = ""
    clock: bool = False
    clock_hz: float = 40.0
    start_paused: bool = False
    delay_s: float = 0.0
    wait_for_subscribers_s: float = 0.0

    def __post_init__(self) -> None:
        if not self.bag:
            raise ValueError("parameter 'bag' (the .mcap file to play) is empty")
        if not self.rate > 0:
            raise ValueError(f"rate must be > 0, got {self.rate}")
        for name in ("start_offset_s", "duration_s", "delay_s", "wait_for_subscribers_s"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.clock and not self.clock_hz > 0:
            raise ValueError(f"clock_hz must be > 0, got {self.clock_hz}")
        TopicFilter(self.topics, self.regex, self.exclude)  # validates the patterns


class PlayerNode(Node):
    """Replay an MCAP bag (ours, or any ros2-profile MCAP whose types are installed) as topics.

    Parameters (ROS)
    ----------------
    bag : string               the .mcap file (or a folder of split files)
    rate : double (1.0)        speed factor
    loop : bool (false)
    start_offset_s : double (0.0), duration_s : double (0.0 = to the end)
    topics : string array, regex : string, exclude : string   (regex = full match, as rosbag2)
    clock : bool (false), clock_hz : double (40.0)             publish /clock with bag time
    start_paused : bool (false)
    delay_s : double (0.0), wait_for_subscribers_s : double (0.0)

    Services (std_srvs/srv/Trigger): ``~/pause``, ``~/resume``, ``~/toggle_paused``, ``~/play_next``.
    ``done`` (threading.Event) is set when playback ends (never with ``loop``).
    """

    def __init__(self, **kwargs):
        super().__init__(kwargs.pop("node_name", "player"), **kwargs)
        self.declare_parameter("bag", "")
        self.declare_parameter("rate", 1.0)
        self.declare_parameter("loop", False)
        self.declare_parameter("start_offset_s", 0.0)
        self.declare_parameter("duration_s", 0.0)
        self.declare_parameter("topics", Parameter.Type.STRING_ARRAY)
        self.declare_parameter("regex", "")
        self.declare_parameter("exclude", "")
        self.declare_parameter("clock", False)
        self.declare_parameter("clock_hz", 40.0)
        self.declare_parameter("start_paused", False)
        self.declare_parameter("delay_s", 0.0)
        self.declare_parameter("wait_for_subscribers_s", 0.0)
        self.declare_parameter("session", "")
        p = self.get_parameter
        try:
            topics = tuple(t for t in (p("topics").value or ()) if t)
        except ParameterUninitializedException:
            topics = ()
        self.config = PlayerConfig(
            bag=str(p("bag").value), rate=float(p("rate").value), loop=bool(p("loop").value),
            start_offset_s=float(p("start_offset_s").value), duration_s=float(p("duration_s").value),
            topics=topics, regex=str(p("regex").value), exclude=str(p("exclude").value),
            clock=bool(p("clock").value), clock_hz=float(p("clock_hz").value),
            start_paused=bool(p("start_paused").value), delay_s=float(p("delay_s").value),
            wait_for_subscribers_s=float(p("wait_for_subscribers_s").value),
        )
        self.status = StatusReporter(self, "player")
        self._reader = BagReader(self.config.bag, tolerant=True)
        if not all(self._reader.complete.values()):
            self.status.warn(f"{self.config.bag} is incomplete (killed recorder?): playing its intact chunks")
        flt = TopicFilter(self.config.topics, self.config.regex, self.config.exclude)
        self._skipped: dict[str, str] = {}
        self._pubs: dict[str, object] = {}
        self._raw: dict[str, RawPublisher] = {}
        for name, info in sorted(self._reader.topics.items()):
            if not flt.accepts(name):
                continue
            if self.config.clock and name == "/clock":
                self._skipped[name] = "replaced by the player's own /clock (clock=true)"
                continue
            if info.message_encoding != "cdr":
                self._skip(name, f"message encoding {info.message_encoding!r} is not cdr")
                continue
            try:
                cls = import_message_type(info.type_name)
            except ImportError as exc:
                self._skip(name, str(exc))
                continue
            self._pubs[name] = self.create_publisher(cls, name, self._qos(name, info.metadata))
            self._raw[name] = RawPublisher(self._pubs[name])  # recorded bytes: one copy, no GIL
        self._published: dict[str, int] = {}
        self._loops = 0
        self._stop = threading.Event()
        self.done = threading.Event()
        self._step_requests = 0
        self._step_done = threading.Event()
        self._step_result = ""
        self._started = False
        self._pclock = PlaybackClock(self.config.rate)
        if self.config.start_paused:
            self._pclock.pause()
        self._clock_pub = None
        if self.config.clock:
            self._clock_pub = self.create_publisher(Clock, "/clock", qos_profile(TOPICS["/clock"].qos))
            self._clock_timer = self.create_timer(1.0 / self.config.clock_hz, self._publish_clock)
        self.create_service(Trigger, "~/pause", self._srv_pause)
        self.create_service(Trigger, "~/resume", self._srv_resume)
        self.create_service(Trigger, "~/toggle_paused", self._srv_toggle)
        self.create_service(Trigger, "~/play_next", self._srv_play_next)
        self._thread = threading.Thread(target=self._play, name="player", daemon=True)
        self._thread.start()
        self.get_logger().info(f"playing {self.config.bag}: {', '.join(self._pubs) or 'no topics'}")

    def _skip(self, topic: str, reason: str) -> None:
        self._skipped[topic] = reason
        self.status.warn(f"not playing {topic}: {reason}; the other topics play")

    @staticmethod
    def _qos(topic: str, metadata: dict[str, str]) -> QoSProfile:
        spec = TOPICS.get(topic)
        if spec is not None:
            prof = qos_profile(spec.qos)
        else:
            prof = profile_from_yaml(metadata.get("offered_qos_profiles", ""), depth=10) or QoSProfile(
                depth=10, reliability=ReliabilityPolicy.RELIABLE)
        # A bag replays bursts (the sync releases the frames it held until its clock lock in one go):
        # a writer history of 10 would overwrite reliable samples not yet acknowledged. Depth is not
        # part of QoS matching, so a deeper history changes nothing else.
        if prof.durability != DurabilityPolicy.TRANSIENT_LOCAL:
            prof.depth = max(prof.depth, PUBLISHER_DEPTH)
        return prof

    # -- services (executor thread; short) ------------------------------------------------------
    def _srv_pause(self, _req, resp):
        resp.success = self._pclock.pause()
        resp.message = "paused" if resp.success else "already paused"
        return resp

    def _srv_resume(self, _req, resp):
        resp.success = self._pclock.resume()
        resp.message = "resumed" if resp.success else "not paused"
        return resp

    def _srv_toggle(self, _req, resp):
        if self._pclock.paused:
            self._pclock.resume()
            resp.message = "resumed"
        else:
            self._pclock.pause()
            resp.message = "paused"
        resp.success = True
        return resp

    def _srv_play_next(self, _req, resp):
        if not self._pclock.paused:
            resp.success, resp.message = False, "play_next works while paused"
            return resp
        if self.done.is_set():
            resp.success, resp.message = False, "no more messages"
            return resp
        self._step_done.clear()
        self._step_requests += 1
        self._pclock.notify()
        # waits on our own playback thread only (it needs nothing from the executor)
        ok = self._step_done.wait(timeout=2.0)
        resp.success = ok and bool(self._step_result)
        resp.message = self._step_result if ok else "timed out"
        return resp

    def _publish_clock(self) -> None:
        if not self._started or self._clock_pub is None or self.done.is_set():
            return  # bag time is defined only while playing
        ns = self._pclock.bag_now_ns()
        msg = Clock()
        msg.clock = Time(sec=ns // NS_PER_S, nanosec=ns % NS_PER_S)
        self._clock_pub.publish(msg)

    # -- playback thread ------------------------------------------------------------------------
    def _wait_for_subscribers(self) -> None:
        deadline = time.monotonic() + self.config.wait_for_subscribers_s
        while not self._stop.is_set() and time.monotonic() < deadline:
            if all(p.get_subscription_count() > 0 for p in self._pubs.values()):
                # matching is seen on the publisher side first; give the readers' side a moment too,
                # else the first reliable samples go to a reader that is not listening yet
                self._stop.wait(SUBSCRIBER_SETTLE_S)
                return
            time.sleep(0.02)

    def _play(self) -> None:
        try:
            if self.config.delay_s:
                self._stop.wait(self.config.delay_s)
            if self.config.wait_for_subscribers_s:
                self._wait_for_subscribers()
            t0 = self._reader.start_ns
            if t0 is None or not self._pubs:
                return
            start = t0 + int(self.config.start_offset_s * NS_PER_S)
            end = start + int(self.config.duration_s * NS_PER_S) if self.config.duration_s else None
            while not self._stop.is_set():
                self._pclock.anchor(start)
                self._started = True
                for m in self._reader.messages(topics=list(self._pubs), start_ns=start, end_ns=end):
                    if not self._wait_due(m.log_time_ns):
                        return
                    self._raw[m.topic].publish(m.data)
                    self._published[m.topic] = self._published.get(m.topic, 0) + 1
                    if self._stepping:
                        self._stepping = False
                        self._step_result = m.topic
                        self._step_done.set()
                self._loops += 1
                if not self.config.loop:
                    break
            # reliable delivery: samples still unacknowledged when the process exits would be lost
            for pub in self._pubs.values():
                pub.wait_for_all_acked(Duration(seconds=ACK_TIMEOUT_S))
        except Exception as exc:  # report and end rather than die silently on a thread
            self.status.error(f"playback of {self.config.bag} failed: {type(exc).__name__}: {exc}")
        finally:
            self._step_result = ""
            self._step_done.set()
            self.done.set()

    _stepping = False

    def _wait_due(self, bag_ns: int) -> bool:
        """Block until ``bag_ns`` is due or a step is requested; False when stopping."""
        while not self._stop.is_set():
            if self._pclock.paused and self._step_requests > 0:
                self._step_requests -= 1
                self._stepping = True
                self._pclock.step_to(bag_ns)
                return True
            due = self._pclock.due_in_ns(bag_ns)
            if due <= 0:
                return True
            self._pclock.wait(min(due / NS_PER_S, 0.1))
        return False

    # -- results --------------------------------------------------------------------------------
    def summary(self) -> dict:
        return {
            "bag": self.config.bag,
            "topics": dict(self._published),
            "messages": int(sum(self._published.values())),
            "skipped_topics": dict(self._skipped),
            "loops": self._loops,
            "paused": self._pclock.paused,
            "done": self.done.is_set(),
        }

    def close(self) -> dict:
        """Stop playback (idempotent) and return :meth:`summary`."""
        self._stop.set()
        self._pclock.notify()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout=5.0)
        return self.summary()

    def destroy_node(self):
        self.close()
        return super().destroy_node()
