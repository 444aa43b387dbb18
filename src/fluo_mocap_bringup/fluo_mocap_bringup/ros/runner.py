"""``fluo run``: the whole graph over a session, without launch files.

Examples::

    fluo run bags/sessions/walk                              # real time, all nodes, one process
    fluo run bags/sessions/walk --fast --record out.mcap     # as fast as the graph keeps up, recorded
    fluo run bags/sessions/walk --nodes mocap_replay,fluoro_replay,sync --summary-json run.json
    fluo run bags/sessions/walk --processes                  # one process per node, over DDS

By default every node of the registry (:mod:`fluo_mocap_bringup.ros.graph`) that this build has runs in
this process on one MultiThreadedExecutor; ``--processes`` starts each as ``python -m <module>
--ros-args -p ...`` instead (they meet over DDS, as across machines) and collects the summary each
writes at exit. Every node runs with ``use_sim_time``; the MoCap replay publishes ``/clock``.

The run ends when the replays are done, the sync node has flushed and no topic has moved for
``--drain-s`` seconds; Ctrl-C stops it cleanly (the bag is closed). The summary (printed, and written
with ``--summary-json``) has: ``topics`` (topic -> messages seen on the graph), ``pairs`` ([image index,
pulse index, exposure ns] ...), ``n_pairs``, ``unpaired_images``, ``unpaired_pulses`` (indices),
``clock_offset_ms``, ``clock_drift_ppm``, ``real_time_factor``, ``dropped`` (messages lost anywhere),
``nodes`` (each node's own summary), ``skipped`` (roles not available), ``recording``.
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

__all__ = ["build_parser", "main", "run_graph"]

DEFAULT_DRAIN_S = 0.5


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
    if role == "mocap_replay":
        pace = [r for r in ("fluoro_replay", "sync") if r in roles]
        p.update(rate=float(args.rate), fast=bool(args.fast), wait_for=",".join(["runner", *pace]),
                 pace_by=",".join(pace))
        if args.fast:  # credit window: the paced consumers queue up to 300 markers (0.5 s is 50)
            p["window_frames"] = 50
        # subscribers of /mocap/markers we know of: the runner's counter, sync, recorder
        p["min_subscribers"] = 1 + sum(r in roles for r in ("sync", "recorder"))
        # writers match readers a little after readers match writers: settle before the first frame
        p["start_delay_s"] = 1.0 if processes else 0.3
    if role == "fluoro_replay":
        p["image_latency_ms"] = float(args.image_latency_ms)
        if args.fast:
            p["progress_every"] = 5
    if role == "sync":
        p["inputs"] = ",".join(r for r in ("mocap_replay", "fluoro_replay") if r in roles)
        if args.fast:
            p["progress_step_ms"] = 50.0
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
def _make_monitor(context, roles: list[str]):
    """A node that counts every contract topic (raw, no deserialisation) and follows /fluo/progress;
    it reports ``ready`` (role ``runner``) once it is matched to the writers of the roles' streams."""
    from rclpy.node import Node

    from fluo_common.topics import TOPICS
    from fluo_mocap_bringup.ros.progress import ProgressChannel, deep_qos
    from fluo_mocap_bringup.ros.recorder import import_message_type

    class RunMonitor(Node):
        def __init__(self):
            super().__init__("fluo_run", context=context)
            self.counts = {name: 0 for name in TOPICS}
            self.last_change = time.monotonic()
            for name, spec in TOPICS.items():
                try:
                    cls = import_message_type(spec.type_name)
                except ImportError:
                    continue
                self.create_subscription(cls, name, partial(self._count, name), deep_qos(name, 300), raw=True)
            self.progress = ProgressChannel(self, "runner")
            streams = {"mocap_replay": ["/mocap/markers", "/clock"],
                       "fluoro_replay": ["/fluoro/image", "/fluoro/exposure"],
                       "sync": ["/sync/image", "/sync/markers"]}
            self._need = [t for r in roles for t in streams.get(r, [])]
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
            self.counts[name] += 1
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
def _summarize(monitor_counts: dict, node_summaries: dict, roles, skipped, recording, wall_s) -> dict:
    sync = node_summaries.get("sync") or {}
    mocap = node_summaries.get("mocap_replay") or {}
    topics = {k: v for k, v in monitor_counts.items() if v or k != "/fluo/status"}
    dropped = 0
    lost: dict[str, int] = {}
    # what producers published and the runner's own subscription did not see
    for role in ("mocap_replay", "fluoro_replay", "sync"):
        for topic, n in ((node_summaries.get(role) or {}).get("published") or {}).items():
            if topic == "/fluoro/camera_info":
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
        "dropped": dropped,
        "dropped_detail": lost,
        "wall_s": wall_s,
        "roles": list(roles),
        "skipped": list(skipped),
        "recording": recording,
        "nodes": node_summaries,
    }


# ---------------------------------------------------------------- one process
def _run_in_process(args, roles, skipped, domain_id) -> dict:
    import rclpy
    from rclpy.executors import MultiThreadedExecutor
    from rclpy.parameter import Parameter
    from rclpy.signals import SignalHandlerOptions

    from fluo_mocap_bringup.ros.graph import load_node_class

    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain_id, signal_handler_options=SignalHandlerOptions.NO)
    nodes: dict = {}
    recording = None
    executor = MultiThreadedExecutor(num_threads=4, context=context)
    t0 = time.monotonic()
    try:
        monitor = _make_monitor(context, roles)
        executor.add_node(monitor)
        for role in roles:
            params = _node_params(role, roles, args, processes=False, tmp=None)
            overrides = [Parameter(k, value=v) for k, v in params.items()]
            node = load_node_class(role)(context=context, parameter_overrides=overrides)
            nodes[role] = node
            executor.add_node(node)
        while True:
            executor.spin_once(timeout_sec=0.05)
            if _finished(monitor, roles, args.drain_s):
                break
            if args.timeout and time.monotonic() - t0 > args.timeout:
                print(f"fluo run: --timeout {args.timeout:g} s reached, stopping", file=sys.stderr)
                break
    except KeyboardInterrupt:
        print("fluo run: interrupted, stopping", file=sys.stderr)
    finally:
        wall = time.monotonic() - t0
        counts = dict(monitor.counts) if "monitor" in locals() else {}
        for node in [*nodes.values(), *([monitor] if "monitor" in locals() else [])]:
            executor.remove_node(node)
        executor.shutdown(timeout_sec=2.0)
        summaries = {}
        for role, node in nodes.items():
            if role == "recorder":
                try:
                    recording = node.close()
                except Exception as exc:
                    recording = {"error": f"{exc.__class__.__name__}: {exc}"}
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
    return _summarize(counts, summaries, roles, skipped, recording, wall)


# ---------------------------------------------------------------- one process per node
def _run_processes(args, roles, skipped, domain_id) -> dict:
    import rclpy
    from rclpy.executors import MultiThreadedExecutor
    from rclpy.parameter import Parameter
    from rclpy.signals import SignalHandlerOptions

    from fluo_mocap_bringup.ros.graph import load_node_class, process_module

    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain_id, signal_handler_options=SignalHandlerOptions.NO)
    executor = MultiThreadedExecutor(num_threads=3, context=context)
    tmp = Path(tempfile.mkdtemp(prefix="fluo_run_"))
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id))
    procs: dict[str, subprocess.Popen] = {}
    recorder = None
    recording = None
    t0 = time.monotonic()
    try:
        monitor = _make_monitor(context, roles)
        executor.add_node(monitor)
        if "recorder" in roles:  # the recorder lives in the runner, so its close() result is at hand
            params = _node_params("recorder", roles, args, processes=True, tmp=tmp)
            recorder = load_node_class("recorder")(
                context=context, parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])
            executor.add_node(recorder)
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
        while True:
            executor.spin_once(timeout_sec=0.05)
            if _finished(monitor, roles, args.drain_s):
                break
            dead = [r for r, p in procs.items() if p.poll() is not None]
            if dead:
                logs = {r: (tmp / f"{r}.log").read_text(errors="replace")[-2000:] for r in dead}
                raise RuntimeError(f"node process(es) {', '.join(dead)} exited early: "
                                   + " | ".join(f"{r}: {t.strip().splitlines()[-1] if t.strip() else '?'}"
                                                for r, t in logs.items()))
            if args.timeout and time.monotonic() - t0 > args.timeout:
                print(f"fluo run: --timeout {args.timeout:g} s reached, stopping", file=sys.stderr)
                break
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
        if recorder is not None:
            try:
                recording = recorder.close()
            except Exception as exc:
                recording = {"error": f"{exc.__class__.__name__}: {exc}"}
        counts = dict(monitor.counts) if "monitor" in locals() else {}
        executor.shutdown(timeout_sec=2.0)
        context.try_shutdown()
    summaries = {}
    for role in procs:
        f = tmp / f"{role}.json"
        try:
            summaries[role] = json.loads(f.read_text())
        except (OSError, ValueError):
            summaries[role] = {"error": "no summary written", "log": str(tmp / f"{role}.log")}
    out = _summarize(counts, summaries, roles, skipped, recording, wall)
    if all("error" not in v for v in summaries.values()):
        shutil.rmtree(tmp, ignore_errors=True)
    else:
        out["process_logs"] = str(tmp)
    return out


def run_graph(args) -> dict:
    """Run the graph for parsed ``args`` (see :func:`build_parser`); returns the summary."""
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
