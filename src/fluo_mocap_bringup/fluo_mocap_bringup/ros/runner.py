"""``fluo run``: the whole graph over a session, without launch files.

Examples::

    fluo run bags/sessions/walk                              # real time, all nodes, one process
    fluo run bags/sessions/walk --fast --record out.mcap     # as fast as the graph keeps up, recorded
    fluo run bags/sessions/walk --nodes mocap_replay,fluoro_replay,sync --summary-json run.json
    fluo run bags/sessions/walk --processes                  # one process per node, over DDS

By default every node of the registry (:mod:`fluo_mocap_bringup.ros.graph`) that this build has runs in
this process, each node on its own executor thread; ``--processes`` starts each as ``python -m <module>
--ros-args -p ...`` instead (they meet over DDS, as across machines, with the Fast DDS profile of
:data:`FASTDDS_PROFILE_XML`) and collects the summary each writes at exit. The downstream nodes run
with ``use_sim_time``; the MoCap replay publishes ``/clock`` (100 Hz in real time, every
:data:`FAST_CLOCK_EVERY`-th frame with ``--fast``).

``--fast`` is credit-paced: the MoCap replay runs at most :data:`FAST_WINDOW_FRAMES` frames ahead of
what the fluoroscopy replay and the sync report on ``/fluo/progress``, so no reliable queue overflows.

The run ends when the replays are done, the sync node has flushed and no topic has moved for
``--drain-s`` seconds; Ctrl-C stops it cleanly (the bag is closed). The summary (printed, and written
with ``--summary-json``) has: ``topics`` (topic -> messages seen on the graph), ``pairs`` ([image index,
pulse index, exposure ns] ...), ``n_pairs``, ``unpaired_images``, ``unpaired_pulses`` (indices),
``clock_offset_ms``, ``clock_drift_ppm``, ``real_time_factor``, ``dropped`` (messages lost anywhere),
``nodes`` (each node's own summary), ``skipped`` (roles not available), ``recording``, and ``cpu_s``
(CPU time of this process during the run: every node in one process, the runner's own with
``--processes``).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from functools import partial
from pathlib import Path

__all__ = ["FASTDDS_PROFILE_XML", "MALLOC_TUNING", "build_parser", "dds_env", "main", "malloc_env", "run_graph",
           "tune_malloc"]

DEFAULT_DRAIN_S = 0.5
#: Segmentation queue (frames) the runner asks for: the burst after the sync's lock, with room.
SEGMENT_QUEUE = 32
#: ``--fast``: frames the MoCap replay may run ahead of the slowest paced consumer (1.5 s of 100 Hz).
FAST_WINDOW_FRAMES = 150
#: ``--fast``: topics the runner does not subscribe to (full-resolution images); counted by their publishers.
FAST_NOT_MONITORED = frozenset({"/fluoro/image", "/sync/image"})
#: ``--fast``: /clock with every n-th MoCap frame (20 Hz of simulated time); real time ticks at 100 Hz.
FAST_CLOCK_EVERY = 5


def build_parser() -> argparse.ArgumentParser:
    from fluo_mocap_bringup.ros.graph import NODES

    ap = argparse.ArgumentParser(
        prog="fluo run",
        description=__doc__.split("\n\n")[0],
        epilog=__doc__.split("\n\n", 1)[1],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("session", help="session folder (with session.yaml)")
    ap.add_argument("--record", metavar="OUT.mcap", help="record every contract topic (except /clock) to MCAP")
    speed = ap.add_mutually_exclusive_group()
    speed.add_argument("--rate", type=float, default=1.0, help="replay speed, 1.0 = real time (default)")
    speed.add_argument("--fast", action="store_true",
                       help="as fast as the consumers keep up (reliable, credit-paced, no drops)")
    ap.add_argument("--nodes", metavar="LIST",
                    help=f"comma-separated roles to run (default: all available). Roles: {', '.join(NODES)}")
    ap.add_argument("--processes", action="store_true", help="one process per node (they meet over DDS)")
    ap.add_argument("--summary-json", metavar="FILE", help="write the run summary there")
    ap.add_argument("--domain-id", type=int, default=None,
                    help="ROS_DOMAIN_ID for this run (default: the environment's, else 0)")
    ap.add_argument("--timeout", type=float, default=0.0, metavar="S",
                    help="stop after S seconds of wall time (0 = no limit)")
    ap.add_argument("--drain-s", type=float, default=DEFAULT_DRAIN_S, metavar="S",
                    help=f"quiet time that ends the run once the replay is done (default {DEFAULT_DRAIN_S})")
    ap.add_argument("--image-latency-ms", type=float, default=0.0,
                    help="fluoroscopy read-out delay: images are sent this long after their exposure")
    ap.add_argument("--executor", choices=("events", "single"), default=None,
                    help="rclpy executor of every node: events (rclpy's events executor, the default) or "
                         "single (SingleThreadedExecutor); also FLUO_EXECUTOR")
    ap.add_argument("--quiet", action="store_true", help="do not print the summary")
    return ap


def _select_roles(nodes_arg: str | None, record: bool) -> tuple[list[str], list[str]]:
    from fluo_mocap_bringup.ros.graph import NODES, OPTIONAL_ROLES, load_node_class

    if nodes_arg:
        wanted = [r.strip() for r in nodes_arg.split(",") if r.strip()]
        unknown = [r for r in wanted if r not in NODES]
        if unknown:
            raise ValueError(f"--nodes: unknown role(s) {', '.join(unknown)}; roles: {', '.join(NODES)}")
        if record and "recorder" not in wanted:
            wanted.append("recorder")
        explicit = True
    else:
        wanted = [r for r in NODES if r not in OPTIONAL_ROLES or (r == "recorder" and record)]
        explicit = False
    roles, skipped = [], []
    for role in NODES:  # registry order
        if role not in wanted:
            continue
        try:
            load_node_class(role)
        except ModuleNotFoundError as exc:
            if role == "recorder":
                raise RuntimeError(
                    f"--record: the MCAP recorder is not available in this build ({exc.name})") from None
            if explicit:
                raise RuntimeError(f"--nodes: role {role!r} is not available in this build ({exc.name})") from None
            skipped.append(f"{role} ({exc.name} not available)")
            continue
        roles.append(role)
    return roles, skipped


def _node_params(role: str, roles: list[str], args, *, processes: bool, tmp: Path | None) -> dict:
    """Parameters of ``role`` for this run (ROS parameter name -> Python value)."""
    p: dict = {"use_sim_time": True}
    if role != "recorder":
        p["session"] = str(Path(args.session).resolve())
    else:
        p["output"] = str(Path(args.record).resolve())
    if role in ("mocap_replay", "fluoro_replay"):
        # the clock source, and the fluoroscopy replay that follows /clock with its own subscription:
        # a sim-time node clock would only add a /clock callback per tick
        p["use_sim_time"] = False
    if role == "mocap_replay":
        pace = [r for r in ("fluoro_replay", "sync") if r in roles]
        p.update(rate=float(args.rate), fast=bool(args.fast), wait_for=",".join(["runner", *pace]),
                 pace_by=",".join(pace))
        if args.fast:
            # credit window: 1.5 s of frames; the paced consumers queue up to 300 markers, and the
            # progress they report (every ~0.1 s) returns credit long before the window runs out
            p["window_frames"] = FAST_WINDOW_FRAMES
            p["clock_every"] = FAST_CLOCK_EVERY
        # subscribers of /mocap/markers we know of: the runner's counter, sync, recorder, calibration
        p["min_subscribers"] = 1 + sum(r in roles for r in ("sync", "recorder", "calibration"))
        # writers match readers a little after readers match writers: settle before the first frame
        p["start_delay_s"] = 1.0 if processes else 0.3
    if role == "fluoro_replay":
        p["image_latency_ms"] = float(args.image_latency_ms)
        if args.fast:
            p["prefetch"] = 8  # images decoded ahead: a --fast tick releases many at once
    if role == "sync":
        p["inputs"] = ",".join(r for r in ("mocap_replay", "fluoro_replay") if r in roles)
        # only --fast pacing and the end of the run read the sync's progress
        p["progress_step_ms"] = 100.0 if args.fast else 50.0
    if role == "segmentation":
        # the sync releases the images that waited for its clock lock (up to ~1.6 s of frames) in
        # one burst; a 4-deep queue would drop half of them in every real-time run
        p["queue_size"] = SEGMENT_QUEUE
    if processes and role != "recorder" and tmp is not None:
        p["summary_json"] = str(tmp / f"{role}.json")
    return p


def _ros_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, str):
        return v if v else "''"
    return str(v)


# ---------------------------------------------------------------- the runner's own node
def _await_recorder(recorder, expected, timeout_s: float = 5.0) -> None:
    """Before the executors stop: let the recorder take what is still in its readers, until it has
    received at least ``expected()`` (topic -> count: what the runner's own counter saw, and the
    publishers' counts of topics it does not follow) on every recorded topic (or ``timeout_s``)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        received = recorder.summary().get("received", {})
        want = expected()
        behind = [t for t, n in received.items() if want.get(t, 0) > n]
        if not behind:
            return
        time.sleep(0.05)


def _close_recorder(recorder) -> dict:
    """Close the bag; a failure becomes the recording's ``error`` rather than an exception at exit."""
    try:
        return recorder.close()
    except Exception as exc:
        return {"error": f"{exc.__class__.__name__}: {exc}"}


def _publisher_counts(published: list, topics) -> dict[str, int]:
    """topic -> messages the nodes say they published (``published`` dicts of their summaries)."""
    return {t: sum(int(p.get(t, 0)) for p in published if isinstance(p, dict)) for t in topics}


def _expected_counts(monitor, published: list, not_monitored: frozenset[str]) -> dict[str, int]:
    """Messages a complete recording holds: the runner's counts, the publishers' for ``not_monitored``."""
    return {**monitor.counts, **_publisher_counts(published, not_monitored)}


def _make_monitor(context, roles: list[str], *, skip: frozenset[str] = frozenset()):
    """A node that counts every contract topic but ``skip`` (raw, no deserialisation) and follows
    /fluo/progress; it reports ``ready`` (role ``runner``) once it is matched to the writers of the
    roles' streams."""
    from rclpy.node import Node

    from fluo_common.ros.qos import deep_qos
    from fluo_common.topics import TOPICS
    from fluo_mocap_bringup.ros.progress import ProgressChannel, drain
    from fluo_mocap_bringup.ros.recorder import import_message_type

    class RunMonitor(Node):
        def __init__(self):
            super().__init__("fluo_run", context=context, start_parameter_services=False)
            self.counts = {name: 0 for name in TOPICS}
            self.last_change = time.monotonic()
            self._by_topic: dict = {}
            for name, spec in TOPICS.items():
                if name in skip:
                    continue
                try:
                    cls = import_message_type(spec.type_name)
                except ImportError:
                    continue
                self._by_topic[name] = self.create_subscription(cls, name, partial(self._count, name),
                                                                deep_qos(name, 300), raw=True)
            self.progress = ProgressChannel(self, "runner")
            streams = {"mocap_replay": ["/mocap/markers", "/clock"],
                       "fluoro_replay": ["/fluoro/image", "/fluoro/exposure"],
                       "sync": ["/sync/image", "/sync/markers"]}
            self._need = [t for r in roles for t in streams.get(r, []) if t not in skip]
            self._subs = {s.topic_name: s for s in self.subscriptions}
            self._ready = False
            self._timer = self.create_timer(0.05, self._check_ready)

        def _check_ready(self):
            if self._ready:
                return
            if all(self._subs[t].get_publisher_count() > 0 for t in self._need if t in self._subs):
                self._ready = True
                self.progress.publish("ready")
                self._timer.cancel()

        def _count(self, name, _msg):
            # and whatever else is queued: one executor wake-up per burst, not per message
            self.counts[name] += 1 + sum(1 for _ in drain(self._by_topic[name]))
            self.last_change = time.monotonic()

    return RunMonitor()


def _finished(monitor, roles: list[str], drain_s: float) -> bool:
    waits = [r for r in roles if r in ("mocap_replay", "fluoro_replay", "sync")]
    if not waits:
        return False  # nothing ends by itself: run until Ctrl-C / --timeout
    for r in waits:
        peer = monitor.progress.peer(r)
        if peer is None or peer.state not in ("done", "stopped"):
            return False
    return time.monotonic() - monitor.last_change >= drain_s


# ---------------------------------------------------------------- summary
def _summarize(monitor_counts: dict, node_summaries: dict, roles, skipped, recording, wall_s,
               *, not_monitored: frozenset[str] = frozenset()) -> dict:
    sync = node_summaries.get("sync") or {}
    mocap = node_summaries.get("mocap_replay") or {}
    # --fast: images counted by their publishers (their readers check what they miss)
    monitor_counts = {**monitor_counts, **_publisher_counts(
        [v.get("published") for v in node_summaries.values() if isinstance(v, dict)], not_monitored)}
    topics = {k: v for k, v in monitor_counts.items() if v or k != "/fluo/status"}
    dropped = 0
    lost: dict[str, int] = {}
    # what producers published and the runner's own subscription did not see
    for role in ("mocap_replay", "fluoro_replay", "sync"):
        for topic, n in ((node_summaries.get(role) or {}).get("published") or {}).items():
            if topic == "/fluoro/camera_info":
                continue
            if topic in not_monitored:
                continue
            miss = max(0, int(n) - int(monitor_counts.get(topic, 0)))
            if miss:
                lost[f"{topic} (runner)"] = miss
    if sync:
        if sync.get("dropped"):
            lost["sync inputs"] = int(sync["dropped"])
    for role, summ in node_summaries.items():  # other nodes' own overflow counts (their queue policy)
        if role in ("mocap_replay", "fluoro_replay", "sync") or not isinstance(summ, dict):
            continue
        for key in ("dropped", "dropped_total"):
            v = summ.get(key)
            if isinstance(v, int) and not isinstance(v, bool) and v > 0:
                lost[role] = v
                break
    if recording:
        rec_drop = recording.get("dropped_total") or 0
        if rec_drop:
            lost["recorder"] = int(rec_drop)
        for topic, n in (recording.get("topics") or {}).items():
            seen = monitor_counts.get(topic, 0)
            if topic not in ("/fluo/status", "/fluoro/camera_info") and seen > n:
                lost[f"{topic} (recorder)"] = seen - n
    dropped = int(sum(lost.values()))
    pairs = sync.get("pairs") or []
    return {
        "topics": topics,
        "pairs": pairs,
        "n_pairs": len(pairs),
        "unpaired_images": sync.get("unpaired_images", []),
        "unpaired_pulses": sync.get("unpaired_pulses", []),
        "clock_offset_ms": sync.get("clock_offset_ms"),
        "clock_drift_ppm": sync.get("clock_drift_ppm"),
        "real_time_factor": mocap.get("real_time_factor"),
        "pipeline_real_time_factor": _pipeline_rtf(mocap, sync),
        "dropped": dropped,
        "dropped_detail": lost,
        "wall_s": wall_s,
        "roles": list(roles),
        "skipped": list(skipped),
        "recording": recording,
        "nodes": node_summaries,
        "counted_by_publishers": sorted(not_monitored),
    }


def _pipeline_rtf(mocap: dict, sync: dict) -> float | None:
    """MoCap span / wall time from the first MoCap frame to the sync's last ``/sync/image``: the whole
    graph's pace, tail included (``real_time_factor`` is the MoCap replay's own)."""
    start = mocap.get("started_epoch_ns")
    out = [int(v) for v in (sync.get("sync_publish_wall_ns") or {}).values()]
    sim = mocap.get("sim_duration_s")
    if not (start and out and sim) or max(out) <= start:
        return None
    return float(sim) / ((max(out) - int(start)) / 1e9)


# ---------------------------------------------------------------- executors
class _Spinners:
    """One executor per node (:func:`fluo_common.ros.executors.make_executor`), each on its own thread.

    One executor for the whole graph rebuilds a wait set of every node's entities for each callback
    and lets one slow callback (a 3 MB image, a marker decode) hold up everyone's queue; separate
    executors keep each node's wait set small and each node's callbacks flowing on their own (the GIL
    still serialises Python, but waiting happens outside it). Within a node callbacks stay serial.
    """

    def __init__(self, context):
        import threading

        self._context = context
        self._stop = threading.Event()
        self._items: list[tuple] = []  # (node, executor, thread)
        self.errors: list[str] = []

    def add(self, node) -> None:
        import threading

        from fluo_common.ros.executors import make_executor

        ex = make_executor(self._context, node=node)
        ex.add_node(node)
        th = threading.Thread(target=self._spin, args=(ex, node.get_name()), name=f"spin-{node.get_name()}",
                              daemon=True)
        self._items.append((node, ex, th))
        th.start()

    def _spin(self, ex, name: str) -> None:
        while not self._stop.is_set() and self._context.ok():
            try:
                ex.spin_once(timeout_sec=0.1)
            except Exception as exc:  # a callback raised: report it (summary, stderr), keep serving
                if self._stop.is_set():
                    return
                self.errors.append(f"{name}: {exc.__class__.__name__}: {exc}")
                if len(self.errors) <= 20:
                    print(f"fluo run: node {name}: callback failed: {exc.__class__.__name__}: {exc}",
                          file=sys.stderr)

    def stop(self) -> None:
        self._stop.set()
        for _, _, th in self._items:
            th.join(timeout=5.0)
        for node, ex, _ in self._items:
            ex.remove_node(node)
            ex.shutdown(timeout_sec=2.0)


#: glibc malloc settings for processes that move 3.4 MB images (also passed to --processes children as
#: MALLOC_*_ environment variables). By default every buffer over 128 kB is a fresh mmap, so each copy
#: of a frame (DDS history, reader, the Python bytes) page-faults and zeroes 3.4 MB; keeping such
#: buffers on the heap made an in-process image hand-over 3.5x cheaper (6.1 -> 1.75 ms per frame).
MALLOC_TUNING = {"MMAP_THRESHOLD": 32 << 20, "TRIM_THRESHOLD": 256 << 20, "TOP_PAD": 64 << 20}
_MALLOPT = {"TRIM_THRESHOLD": -1, "TOP_PAD": -2, "MMAP_THRESHOLD": -3}


def tune_malloc() -> bool:
    """Apply :data:`MALLOC_TUNING` to this process (glibc only; elsewhere a no-op). True if applied."""
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("c")
    if not name or not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(name)
        return all(libc.mallopt(_MALLOPT[k], int(v)) == 1 for k, v in MALLOC_TUNING.items())
    except (OSError, AttributeError):
        return False


def malloc_env() -> dict[str, str]:
    """The same settings as environment variables, read by glibc when a child process starts."""
    return {f"MALLOC_{k}_": str(v) for k, v in MALLOC_TUNING.items()}


#: Fast DDS profile for ``--processes`` (written to the run's temporary folder and named by
#: FASTRTPS_DEFAULT_PROFILES_FILE, unless the environment names a profile already):
#: * a 64 MB shared-memory segment (the default 512 kB cannot hold a 3.4 MB frame, which then goes
#:   fragmented over UDP; ENVIRONMENT.md: 12.7 ms instead of 33-36 ms between processes);
#: * a 0.1 s writer heartbeat instead of 3 s: a sample lost while two processes are still
#:   discovering each other (the first pulse, typically) is repaired at the next heartbeat, and
#:   reliable in-order delivery holds everything after it until then; with 3 s the sync sat on 46
#:   images without a pulse and had to give the first 14 up unpaired.
FASTDDS_PROFILE_XML = """<?xml version="1.0" encoding="UTF-8" ?>
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>fluo_shm</transport_id>
      <type>SHM</type>
      <segment_size>67108864</segment_size>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>fluo_udp</transport_id>
      <type>UDPv4</type>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="fluo_participant" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>fluo_shm</transport_id>
        <transport_id>fluo_udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
  <data_writer profile_name="fluo_writer" is_default_profile="true">
    <times>
      <heartbeatPeriod><sec>0</sec><nanosec>100000000</nanosec></heartbeatPeriod>
    </times>
  </data_writer>
</profiles>
"""
_PROFILE_VARS = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")


def dds_env(folder: Path) -> dict[str, str]:
    """Environment for processes of a ``--processes`` run: :data:`FASTDDS_PROFILE_XML` written to
    ``folder`` (nothing when the environment already names a Fast DDS profile)."""
    if any(os.environ.get(v) for v in _PROFILE_VARS):
        return {}
    path = Path(folder) / "fastdds_profile.xml"
    path.write_text(FASTDDS_PROFILE_XML)
    return {"FASTRTPS_DEFAULT_PROFILES_FILE": str(path)}


def _cpu_s() -> float:
    import resource

    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


def _wait_for_end(monitor, roles: list[str], args, t0: float, check=None) -> None:
    """Poll until the run is over (:func:`_finished`) or ``--timeout``; ``check()`` may raise."""
    while True:
        time.sleep(0.05)
        if _finished(monitor, roles, args.drain_s):
            return
        if check is not None:
            check()
        if args.timeout and time.monotonic() - t0 > args.timeout:
            print(f"fluo run: --timeout {args.timeout:g} s reached, stopping", file=sys.stderr)
            return


def _check_children(procs: dict, tmp: Path) -> None:
    """Raise, with the last line of each log, if a node process has exited before the end."""
    dead = [r for r, p in procs.items() if p.poll() is not None]
    if dead:
        logs = {r: (tmp / f"{r}.log").read_text(errors="replace")[-2000:] for r in dead}
        raise RuntimeError(f"node process(es) {', '.join(dead)} exited early: "
                           + " | ".join(f"{r}: {t.strip().splitlines()[-1] if t.strip() else '?'}"
                                        for r, t in logs.items()))


def _add_callback_errors(out: dict, spinners) -> None:
    """A message whose callback failed was not processed: lost, and said so in the summary."""
    out["executor_errors"] = list(spinners.errors)
    if spinners.errors:
        out["dropped_detail"]["callback errors"] = len(spinners.errors)
        out["dropped"] += len(spinners.errors)


# ---------------------------------------------------------------- one process
def _run_in_process(args, roles, skipped, domain_id) -> dict:
    import gc

    import rclpy
    from rclpy.parameter import Parameter
    from rclpy.signals import SignalHandlerOptions

    from fluo_common.ros.node_main import freeze_heap
    from fluo_mocap_bringup.ros.graph import load_node_class

    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain_id, signal_handler_options=SignalHandlerOptions.NO)
    nodes: dict = {}
    recording = None
    spinners = _Spinners(context)
    t0 = time.monotonic()
    cpu0 = _cpu_s()
    try:
        monitor = _make_monitor(context, roles, skip=_not_monitored(args))
        spinners.add(monitor)
        for role in roles:
            params = _node_params(role, roles, args, processes=False, tmp=None)
            overrides = [Parameter(k, value=v) for k, v in params.items()]
            node = load_node_class(role)(context=context, parameter_overrides=overrides)
            nodes[role] = node
            spinners.add(node)
        freeze_heap()
        _wait_for_end(monitor, roles, args, t0)
    except KeyboardInterrupt:
        print("fluo run: interrupted, stopping", file=sys.stderr)
    finally:
        wall = time.monotonic() - t0
        cpu = _cpu_s() - cpu0
        if "recorder" in nodes and "monitor" in locals():
            _await_recorder(nodes["recorder"], partial(_expected_counts, monitor, [
                getattr(n, "published", None) for n in nodes.values()], _not_monitored(args)))
        counts = dict(monitor.counts) if "monitor" in locals() else {}
        spinners.stop()
        summaries = {}
        for role, node in nodes.items():
            if role == "recorder":
                recording = _close_recorder(node)
                continue
            close = getattr(node, "close", None)
            if callable(close):
                try:
                    close()
                except Exception:
                    pass
            try:
                summaries[role] = node.summary() if hasattr(node, "summary") else {}
            except Exception as exc:
                summaries[role] = {"error": f"{exc.__class__.__name__}: {exc}"}
        for node in nodes.values():
            node.destroy_node()
        if "monitor" in locals():
            monitor.destroy_node()
        context.try_shutdown()
        gc.unfreeze()  # freeze_heap(): the graph's objects can be collected again
    out = _summarize(counts, summaries, roles, skipped, recording, wall, not_monitored=_not_monitored(args))
    out["cpu_s"] = cpu
    _add_callback_errors(out, spinners)
    return out


# ---------------------------------------------------------------- one process per node
def _run_processes(args, roles, skipped, domain_id) -> dict:
    import rclpy
    from rclpy.parameter import Parameter
    from rclpy.signals import SignalHandlerOptions

    from fluo_mocap_bringup.ros.graph import load_node_class, process_module

    tmp = Path(tempfile.mkdtemp(prefix="fluo_run_"))
    dds = dds_env(tmp)
    os.environ.update(dds)  # the runner's own participant (monitor, recorder) too, before init
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain_id, signal_handler_options=SignalHandlerOptions.NO)
    spinners = _Spinners(context)
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id))
    for k, v in malloc_env().items():
        env.setdefault(k, v)
    procs: dict[str, subprocess.Popen] = {}
    recorder = None
    recording = None
    t0 = time.monotonic()
    cpu0 = _cpu_s()
    try:
        monitor = _make_monitor(context, roles, skip=_not_monitored(args))
        spinners.add(monitor)
        if "recorder" in roles:  # the recorder lives in the runner, so its close() result is at hand
            params = _node_params("recorder", roles, args, processes=True, tmp=tmp)
            recorder = load_node_class("recorder")(
                context=context, parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])
            spinners.add(recorder)
        for role in roles:
            if role == "recorder":
                continue
            params = _node_params(role, roles, args, processes=True, tmp=tmp)
            cmd = [sys.executable, "-m", process_module(role), "--ros-args"]
            for k, v in params.items():
                cmd += ["-p", f"{k}:={_ros_value(v)}"]
            log = open(tmp / f"{role}.log", "wb")  # the child keeps its own descriptor
            procs[role] = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT)
            log.close()
        _wait_for_end(monitor, roles, args, t0, check=partial(_check_children, procs, tmp))
    except KeyboardInterrupt:
        print("fluo run: interrupted, stopping", file=sys.stderr)
    finally:
        wall = time.monotonic() - t0
        for p in procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        deadline = time.monotonic() + 15.0
        for p in procs.values():
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        summaries = {}
        for role in procs:  # written by each child at exit
            f = tmp / f"{role}.json"
            try:
                summaries[role] = json.loads(f.read_text())
            except (OSError, ValueError):
                summaries[role] = {"error": "no summary written", "log": str(tmp / f"{role}.log")}
        if recorder is not None:
            if "monitor" in locals():
                _await_recorder(recorder, partial(_expected_counts, monitor, [
                    v.get("published") for v in summaries.values()], _not_monitored(args)))
            recording = _close_recorder(recorder)
        counts = dict(monitor.counts) if "monitor" in locals() else {}
        spinners.stop()
        context.try_shutdown()
    for k in dds:
        os.environ.pop(k, None)
    out = _summarize(counts, summaries, roles, skipped, recording, wall, not_monitored=_not_monitored(args))
    out["cpu_s"] = _cpu_s() - cpu0
    _add_callback_errors(out, spinners)
    if all("error" not in v for v in summaries.values()):
        shutil.rmtree(tmp, ignore_errors=True)
    else:
        out["process_logs"] = str(tmp)
    return out


def _not_monitored(args) -> frozenset[str]:
    """Topics the runner's own counter leaves alone: with ``--fast`` the image topics (a third 3.4 MB
    copy of every frame in the runner would cost ~10 % of the pace); their publishers' counts stand in
    and their readers (sync, recorder, segmentation) count what they miss."""
    return FAST_NOT_MONITORED if args.fast else frozenset()


def run_graph(args) -> dict:
    """Run the graph for parsed ``args`` (see :func:`build_parser`); returns the summary."""
    from fluo_common.ros.executors import EXECUTOR_ENV, executor_kind
    from fluo_common.session import load_session

    load_session(args.session)  # fail early, naming the file and the field
    if not args.rate > 0:
        raise ValueError(f"--rate must be positive, got {args.rate}")
    roles, skipped = _select_roles(args.nodes, bool(args.record))
    if args.record:
        Path(args.record).resolve().parent.mkdir(parents=True, exist_ok=True)
    domain_id = args.domain_id
    if domain_id is None:
        domain_id = int(os.environ.get("ROS_DOMAIN_ID", "0") or 0)
    os.environ["ROS_DOMAIN_ID"] = str(domain_id)
    import fluo_common.ros  # noqa: F401 - sets AMENT_PREFIX_PATH and friends

    tune_malloc()
    if args.executor:  # for the nodes of this process and the children of --processes
        os.environ[EXECUTOR_ENV] = args.executor
    executor_kind()  # a bad FLUO_EXECUTOR fails here, naming the variable

    if args.processes:
        return _run_processes(args, roles, skipped, domain_id)
    return _run_in_process(args, roles, skipped, domain_id)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    summary = run_graph(args)
    if args.summary_json:
        Path(args.summary_json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.summary_json).write_text(json.dumps(summary, indent=2, default=str))
    if not args.quiet:
        brief = {k: summary[k] for k in ("topics", "n_pairs", "unpaired_images", "unpaired_pulses",
                                         "clock_offset_ms", "clock_drift_ppm", "real_time_factor",
                                         "dropped", "skipped")}
        print(json.dumps(brief, indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
