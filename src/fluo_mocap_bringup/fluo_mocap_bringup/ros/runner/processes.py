"""The ``--processes`` run path: each node as ``python -m <module> --ros-args -p ...``, meeting over DDS
with the Fast DDS profile of :data:`FASTDDS_PROFILE_XML`; the monitor and the recorder stay in the runner."""

from __future__ import annotations

import json
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Mapping
from functools import partial
from pathlib import Path

from fluo_common.plugins import RoleSpec
from fluo_mocap_bringup.plugin import RECORDER, REPLAY_ROLES, RUNNER, SYNC
from fluo_mocap_bringup.ros.runner.config import RESPAWN_BACKOFF_S, RunConfig
from fluo_mocap_bringup.ros.runner.monitor import await_recorder, close_recorder, make_monitor, wait_for_end
from fluo_mocap_bringup.ros.runner.params import node_params, ros_value
from fluo_mocap_bringup.ros.runner.spin import Spinners, malloc_env
from fluo_mocap_bringup.ros.runner.summary import (
    add_callback_errors,
    add_unanswered,
    answered,
    cpu_s,
    expected_counts,
    frame_arrivals,
    summarize,
)
from fluo_mocap_bringup.ros.runner.supervise import RunEndedEarlyError, Supervisor, lost_frames, resume_params

__all__ = ["FASTDDS_PROFILE_XML", "dds_env", "run_processes"]

#: Fast DDS profile for ``--processes`` (written to the run's temporary folder and named by
#: FASTRTPS_DEFAULT_PROFILES_FILE, unless the environment names a profile already):
#: * a 64 MB shared-memory segment (the default 512 kB cannot hold a 3.4 MB frame, which then goes
#:   fragmented over UDP; ENVIRONMENT.md: 12.7 ms instead of 33-36 ms between processes);
#: * a 0.1 s writer heartbeat instead of 3 s: a sample lost while two processes are still
#:   discovering each other (the first pulse, typically) is repaired at the next heartbeat, and
#:   reliable in-order delivery holds everything after it until then; with 3 s the sync sat on 46
#:   images without a pulse and had to give the first 14 up unpaired;
#: * participant announcements every 0.25 s (20 at 0.1 s first) instead of every 3 s: the node processes of a run
#:   start at once, and a busy one that missed the first announcements of another was found only at the next
#:   one; every node waits until it is matched to all the others (``fluo_common.ros.ready.PeerWait``), and
#:   start-up took 7.4-8.1 s instead of 4.9-5.4 s in 5 of 13 runs of a 10 s walk (6 processes); with these
#:   settings 4.9-5.8 s in 8 of 8.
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
      <builtin>
        <discovery_config>
          <leaseDuration><sec>20</sec></leaseDuration>
          <leaseAnnouncement><sec>0</sec><nanosec>250000000</nanosec></leaseAnnouncement>
          <initialAnnouncements>
            <count>20</count>
            <period><sec>0</sec><nanosec>100000000</nanosec></period>
          </initialAnnouncements>
        </discovery_config>
      </builtin>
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
    """Environment for processes of a ``--processes`` run.

    Parameters
    ----------
    folder : Path
        Where :data:`FASTDDS_PROFILE_XML` is written (``fastdds_profile.xml``).

    Returns
    -------
    dict
        ``FASTRTPS_DEFAULT_PROFILES_FILE`` -> the profile; empty (nothing written) when the environment
        already names a Fast DDS profile.
    """
    if any(os.environ.get(v) for v in _PROFILE_VARS):
        return {}
    path = Path(folder) / "fastdds_profile.xml"
    path.write_text(FASTDDS_PROFILE_XML)
    return {"FASTRTPS_DEFAULT_PROFILES_FILE": str(path)}


def run_processes(config: RunConfig, roles: Mapping[str, RoleSpec], skipped: list[str]) -> dict:
    """Run each node of the graph in its own process until the run is over; returns the summary.

    Parameters
    ----------
    config : RunConfig
        The run.
    roles : Mapping[str, RoleSpec]
        The roles to start, in start order (the recorder, if any, runs in this process).
    skipped : list of str
        Roles left out (for the summary).

    Returns
    -------
    dict
        :func:`fluo_mocap_bringup.ros.runner.summary.summarize`, with ``cpu_s`` (the runner's own CPU),
        ``executor_errors`` and, when a node wrote no summary, ``process_logs`` (the kept folder).
    """
    import rclpy
    from rclpy.parameter import Parameter
    from rclpy.signals import SignalHandlerOptions

    from fluo_common.ros.ready import OUTSTANDING, announce_endpoints, announce_ready, report_state

    not_monitored = config.not_monitored
    domain_id = config.domain_id
    tmp = Path(tempfile.mkdtemp(prefix="fluo_run_"))
    dds = dds_env(tmp)
    os.environ.update(dds)  # the runner's own participant (monitor, recorder) too, before init
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain_id, signal_handler_options=SignalHandlerOptions.NO)
    spinners = Spinners(context)
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id))
    for k, v in malloc_env().items():
        env.setdefault(k, v)
    supervisor = None
    ended_early = None
    cut_short = None
    recorder = None
    recording = None
    monitor = None
    t0 = time.monotonic()
    t0_epoch_ns = time.time_ns()
    cpu0 = cpu_s()
    frame_topics = {r: spec.frame_topics for r, spec in roles.items() if spec.frame_topics}
    indexed = {t for pair in frame_topics.values() for t in pair}
    try:
        paced = [r for r, spec in roles.items() if spec.fast_backlog is not None]
        monitor = make_monitor(context, roles, skip=not_monitored, indexed=indexed, paced=paced)
        announce_endpoints(monitor, RUNNER)  # the node processes wait until they are matched to it
        spinners.add(monitor)
        if RECORDER in roles:  # the recorder lives in the runner, so its close() result is at hand
            params = node_params(RECORDER, roles, config, processes=True, tmp=tmp)
            recorder = roles[RECORDER].load_class()(
                context=context, parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])
            announce_ready(recorder)
            spinners.add(recorder)
        commands = {}
        for role, spec in roles.items():
            if role == RECORDER:
                continue
            params = node_params(role, roles, config, processes=True, tmp=tmp)
            cmd = [sys.executable, "-m", spec.runnable_module, "--ros-args"]
            for k, v in params.items():
                cmd += ["-p", f"{k}:={ros_value(v)}"]
            commands[role] = cmd
        last_reports: dict[str, dict] = {}  # role -> counts of its last report before it died

        def on_death(role: str) -> None:
            peer = monitor.progress.peer(role)
            last_reports[role] = dict(peer.counts) if peer is not None and peer.state != "restarting" else {}
            # every frame outstanding: a --fast replay waits for the successor (a dead replay stalls the
            # other replay and the sync by itself)
            report_state(monitor, role, "restarting", {OUTSTANDING: 1 << 30})

        def resume(role: str) -> dict | None:
            peers = dict(monitor.progress.peers)  # (a copy: the executor thread updates it)
            reports = {r: dict(p.counts) for r, p in peers.items() if p.state != "restarting"}
            reports[role] = last_reports.get(role, {})  # the dead one's last word, not the runner's
            return resume_params(role, monitor.counts, reports, monitor.clock_ns, not_monitored)

        resumable = {role: partial(resume, role) for role in roles if role in (*REPLAY_ROLES, SYNC)}
        supervisor = Supervisor(commands, env, tmp, respawn=config.respawn, max_restarts=config.max_restarts,
                                backoff_s=RESPAWN_BACKOFF_S, t0=t0,
                                ready=lambda role, since: any(t >= since for t in monitor.ready_ns.get(role, ())),
                                on_death=on_death, resume=resumable)
        supervisor.start_all()
        # the children's queues are out of sight: their progress reports stand in (monitor.consumers_busy)
        cut_short = wait_for_end(monitor, roles, config, t0, check=supervisor.poll,
                     busy=lambda: supervisor.busy() or monitor.consumers_busy())
    except RunEndedEarlyError as exc:
        ended_early = str(exc)
        print(f"fluo run: {exc}: stopping the run", file=sys.stderr)
    except KeyboardInterrupt:
        cut_short = "interrupted"
        print("fluo run: interrupted, stopping", file=sys.stderr)
    finally:
        wall = time.monotonic() - t0
        if supervisor is not None:
            supervisor.stop_all()
        summaries = {}
        for role in (supervisor.children if supervisor is not None else ()):  # written by each child at exit
            f = tmp / f"{role}.json"
            try:
                summaries[role] = json.loads(f.read_text())
            except (OSError, ValueError):
                summaries[role] = {"error": "no summary written", "log": str(tmp / f"{role}.log")}
        if recorder is not None:
            if monitor is not None:
                await_recorder(recorder, partial(expected_counts, monitor, [
                    v.get("published") for v in summaries.values()], not_monitored))
            recording = close_recorder(recorder)
        counts = dict(monitor.counts) if monitor is not None else {}
        spinners.stop()
        context.try_shutdown()
    for k in dds:
        os.environ.pop(k, None)
    out = summarize(counts, summaries, list(roles), skipped, recording, wall, not_monitored=not_monitored,
                    started_epoch_ns=t0_epoch_ns)
    out["cpu_s"] = cpu_s() - cpu0
    add_callback_errors(out, spinners.errors)
    if supervisor is not None:
        sup = supervisor.report()
        arrivals = frame_arrivals(monitor.arrivals if monitor is not None else {}, summaries)
        # answered without an output, for a stated reason, by the role's last process: the initializer's
        # refusals, the sync's unpaired images (a restarted sync may take images its predecessor never saw)
        answered_by = {r: answered(v) for r, v in summaries.items()}
        sup["lost_frames"] = lost_frames(supervisor.restarts, frame_topics, arrivals,
                                         monitor.ready_ns if monitor is not None else {}, answered_by)
        for role, idx in sup["lost_frames"].items():
            if idx:
                out["dropped_detail"][f"{role} (restart)"] = len(idx)
                out["dropped"] += len(idx)
        out["supervision"] = sup
        add_unanswered(out, frame_topics, arrivals, already=sup["lost_frames"], cut_short=cut_short or ended_early)
    out.setdefault("unanswered_frames", {})
    out.setdefault("cut_short", cut_short)
    out["ended_early"] = ended_early
    if all("error" not in v for v in summaries.values()):
        shutil.rmtree(tmp, ignore_errors=True)
    else:
        out["process_logs"] = str(tmp)
    return out
