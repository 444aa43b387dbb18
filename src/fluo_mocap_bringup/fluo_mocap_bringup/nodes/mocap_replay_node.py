"""MoCap replay: a session's C3D markers on ``/mocap/markers`` at the recorded timing, and ``/clock``.

    python -m fluo_mocap_bringup.nodes.mocap_replay_node --ros-args -p session:=bags/sessions/walk
"""

from __future__ import annotations

import json
import sys
import threading
import time
from pathlib import Path

from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from visualization_msgs.msg import MarkerArray

from fluo_common.constants import NS_PER_S
from fluo_common.frames import MOCAP
from fluo_common.io.c3d import read_c3d
from fluo_common.ros.messages import markers_to_cdr, ns_to_time
from fluo_common.ros.node_main import run_node
from fluo_common.ros.qos import deep_qos
from fluo_common.ros.ready import PeerWait, backlog, ready_peers_of
from fluo_common.ros.status import StatusReporter
from fluo_common.session import load_session
from fluo_mocap_bringup.replay import MocapSchedule, Pacer
from fluo_mocap_bringup.ros.progress import ProgressChannel, parse_counts, parse_roles

__all__ = ["MocapReplayNode", "main"]

ROLE = "mocap_replay"


def _parse_backlogs(text: str) -> dict[str, int]:
    """``"segmentation:4, registration:2"`` -> ``{"segmentation": 4, "registration": 2}``."""
    out = parse_counts(text, what="backlog_by")
    for role, n in out.items():
        if n < 1:
            raise ValueError(f"mocap_replay: parameter 'backlog_by' item {role}:{n} must be role:N with N >= 1")
    return out


class MocapReplayNode(Node):
    """Replays the C3D of a session: ``/mocap/markers`` (frame ``mocap#<C3D frame>``, metres, occluded
    markers absent) at the recorded instants, and ``/clock`` when it is the clock source.

    Parameters
    ----------
    session : str
        Session folder (``session.yaml``).
    rate : double, 1.0
        Replay speed (1.0 = real time); ignored with ``fast``.
    fast : bool, False
        As fast as the roles in ``wait_for`` keep up (credit window ``window_frames``), no drops.
    clock_source : bool, True
        Publish ``/clock`` (every other node runs with ``use_sim_time``).
    clock_every : int, 1
        ``fast``: publish ``/clock`` with every n-th frame (and the last); each tick wakes every
        sim-time node, and offline nobody needs the clock finer than a few frames. Real time always
        ticks with every frame.
    wait_for : string, ""
        Comma-separated roles (``runner,fluoro_replay,sync``) that must report ready on
        ``/fluo/progress`` before the replay starts.
    pace_by : string, ""
        ``fast``: comma-separated roles whose progress (``t_ns`` on ``/fluo/progress``) paces the
        replay; empty = none (then only reliable QoS and the subscribers' queues protect them).
    window_frames : int, 10
        ``fast``: frames the replay may run ahead of the slowest role in ``pace_by``.
    backlog_by : string, ""
        ``fast``: comma-separated ``role:N`` (``segmentation:4,registration:2``): before each frame the
        replay waits while the role reports more than ``N`` frames in hand (``count:outstanding`` on
        ``/fluo/progress``: :func:`fluo_common.ros.ready.report_frames`), so the slowest stage paces the
        whole replay and its bounded queue drops nothing (issue 15).
    start_timeout_s : double, 30.0
        Longest wait for ``wait_for`` roles and subscribers before starting anyway (with a warning).
    min_subscribers : int, 0
        Wait until ``/mocap/markers`` has this many matched subscriptions.
    start_delay_s : double, 0.0
        Extra settle time before the first frame (discovery across processes).
    resume_counts : string, ""
        A restarted replay (``fluo run --processes``, :mod:`fluo_mocap_bringup.ros.runner.supervise`):
        ``/mocap/markers:K,/clock:C``, what its dead predecessor had published (counted by the runner,
        delivered in order): the replay starts at frame ``K`` (0-based in the C3D) and its published counts
        from ``K`` and ``C``, so no frame goes out twice and none is skipped.
    summary_json : string, ""
        Write :meth:`summary` there at exit.
    """

    def __init__(self, **kwargs):
        super().__init__(ROLE, **kwargs)
        self.declare_parameter("session", "")
        self.declare_parameter("rate", 1.0)
        self.declare_parameter("fast", False)
        self.declare_parameter("clock_source", True)
        self.declare_parameter("clock_every", 1)
        self.declare_parameter("wait_for", "")
        self.declare_parameter("pace_by", "")
        self.declare_parameter("window_frames", 10)
        self.declare_parameter("backlog_by", "")
        self.declare_parameter("start_timeout_s", 30.0)
        self.declare_parameter("min_subscribers", 0)
        self.declare_parameter("start_delay_s", 0.0)
        self.declare_parameter("resume_counts", "")
        self.declare_parameter("summary_json", "")
        p = self.get_parameter
        self.session_path = p("session").value
        if not self.session_path:
            raise ValueError("mocap_replay: parameter 'session' (the session folder) is required")
        self.rate = float(p("rate").value)
        self.fast = bool(p("fast").value)
        self.clock_source = bool(p("clock_source").value)
        self.clock_every = max(1, int(p("clock_every").value))
        self.wait_for = parse_roles(p("wait_for").value)
        self.pace_by = parse_roles(p("pace_by").value)
        self.window_frames = max(1, int(p("window_frames").value))
        self.backlog_by = _parse_backlogs(p("backlog_by").value)
        self.backlog_wait_s = 0.0
        self.start_timeout_s = float(p("start_timeout_s").value)
        self.min_subscribers = int(p("min_subscribers").value)
        self.start_delay_s = float(p("start_delay_s").value)
        self.summary_path = p("summary_json").value
        self.resumed_from = parse_counts(p("resume_counts").value)
        if not self.rate > 0:
            raise ValueError(f"mocap_replay: parameter 'rate' must be positive, got {self.rate}")

        session = load_session(self.session_path)
        self.trial = read_c3d(session.c3d_path)  # heavy: once
        self.schedule = MocapSchedule.from_trial(self.trial)
        # writer queues as deep as the credit window: a reliable KEEP_LAST writer drops what a slow
        # reader (another process) has not acknowledged once its history is full
        depth = max(10, 2 * self.window_frames)
        self._pub = self.create_publisher(MarkerArray, "/mocap/markers", deep_qos("/mocap/markers", depth))
        self._clock_pub = (self.create_publisher(Clock, "/clock", deep_qos("/clock", depth))
                           if self.clock_source else None)
        self.status = StatusReporter(self, ROLE)
        self.progress = ProgressChannel(self, ROLE)
        self.published = {"/mocap/markers": self.resumed_from.get("/mocap/markers", 0),
                          "/clock": self.resumed_from.get("/clock", 0)}
        self.first_frame = self.published["/mocap/markers"]
        if self.first_frame > self.schedule.times_ns.size:
            raise ValueError(f"mocap_replay: parameter 'resume_counts' resumes at frame {self.first_frame}, but "
                             f"{session.c3d_path} holds {self.schedule.times_ns.size} frames")
        self.done = False
        self.started_wall: float | None = None
        self.started_epoch_ns: int | None = None
        self.finished_wall: float | None = None
        self.waited_s = 0.0
        self._stop = threading.Event()
        # fluo run --processes: the first frame once matched to every other node of the run (fluo_common.ros.ready)
        self._peer_wait = PeerWait(self, ready_peers_of(self, ROLE))
        self.progress.publish("ready")
        self._thread = threading.Thread(target=self._run, name="mocap_replay", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------ replay loop (own thread)
    def _wait_start(self) -> None:
        ok = self.progress.wait(lambda: self.progress.all_present(self.wait_for), self.start_timeout_s,
                                self._stop)
        if not ok and not self._stop.is_set():
            missing = [r for r in self.wait_for if self.progress.peer(r) is None]
            self.status.warn(f"starting without {', '.join(missing)} (not ready after "
                             f"{self.start_timeout_s:.0f} s)")
        self._peer_wait.wait(stop=self._stop)
        deadline = time.monotonic() + self.start_timeout_s
        while (self._pub.get_subscription_count() < self.min_subscribers and time.monotonic() < deadline
               and not self._stop.is_set()):
            time.sleep(0.02)
        if self.start_delay_s > 0:
            self._stop.wait(self.start_delay_s)

    def _run(self) -> None:
        try:
            self._wait_start()
            self._replay()
        except Exception as exc:  # report, never die silently in a thread
            self.status.error(f"replay failed: {exc.__class__.__name__}: {exc}")
        finally:
            self.finished_wall = time.monotonic()
            self.done = not self._stop.is_set()
            self.progress.publish("done" if self.done else "stopped", self._last_t, dict(self.published))
            self.status.set("done", True)

    _last_t: int | None = None

    def _replay(self) -> None:
        times = self.schedule.times_ns
        frames = self.schedule.frame_numbers
        k0 = self.first_frame
        pacer = Pacer(int(times[k0]) if k0 < times.size else 0, self.rate)
        pacer.start()
        self.started_wall = time.monotonic()
        self.started_epoch_ns = time.time_ns()  # comparable with other nodes' (processes') wall stamps
        for k in range(k0, times.size):
            if self._stop.is_set():
                return
            t = int(times[k])
            if self.fast:
                if self.pace_by and k >= self.window_frames:
                    need = int(times[k - self.window_frames])
                    t0 = time.monotonic()
                    self.progress.wait(lambda need=need: (self.progress.min_progress_ns(self.pace_by) or -1)
                                       >= need, 3600.0, self._stop)
                    self.waited_s += time.monotonic() - t0
                if self.backlog_by:
                    t0 = time.monotonic()
                    self.progress.wait(self._backlogs_ok, 3600.0, self._stop)
                    self.backlog_wait_s += time.monotonic() - t0
            else:
                delay = pacer.wall_at(t) - time.monotonic()
                if delay > 0 and self._stop.wait(delay):
                    return
            # serialised directly (the same MarkerArray as markers_to_msg, ~15x cheaper at 100 Hz)
            self._pub.publish(markers_to_cdr(self.trial.markers_at(k), t, frame=MOCAP, index=int(frames[k])))
            self.published["/mocap/markers"] += 1
            if self._clock_pub is not None and (not self.fast or k % self.clock_every == 0
                                                or k == times.size - 1):
                self._clock_pub.publish(Clock(clock=ns_to_time(t)))
                self.published["/clock"] += 1
            self._last_t = t  # (no per-frame progress: /clock says it, and the channel stays quiet)
        self.status.set("frames", int(times.size))

    def _backlogs_ok(self) -> bool:
        """No paced consumer has more than its backlog of /sync/image frames in hand (called under the
        progress channel's lock)."""
        for role, n in self.backlog_by.items():
            peer = self.progress.peers.get(role)
            if peer is not None and peer.state not in ("done", "stopped") and backlog(peer.counts) > n:
                return False
        return True

    # ------------------------------------------------------------ reporting
    def summary(self) -> dict:
        wall = None
        if self.started_wall is not None:
            wall = (self.finished_wall or time.monotonic()) - self.started_wall
        sim = self.schedule.duration_ns / NS_PER_S
        return {
            "role": ROLE,
            "done": self.done,
            "frames": int(self.schedule.times_ns.size),
            "published": dict(self.published),
            "sim_duration_s": sim,
            "wall_s": wall,
            "real_time_factor": (sim / wall) if wall else None,
            "fast": self.fast,
            "flow_control_wait_s": self.waited_s,
            "backpressure_wait_s": self.backlog_wait_s,
            "backlog_by": dict(self.backlog_by),
            "started_epoch_ns": self.started_epoch_ns,
            "resumed_from": dict(self.resumed_from) or None,
        }

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5.0)
        if self.summary_path:
            Path(self.summary_path).write_text(json.dumps(self.summary(), indent=2))


def main(args=None):
    return run_node(MocapReplayNode, args)


if __name__ == "__main__":
    sys.exit(main())
