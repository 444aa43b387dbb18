"""``fluo run``: the whole graph over a session, without launch files.

Examples::

    fluo run bags/sessions/walk                              # real time, all nodes, one process
    fluo run bags/sessions/walk --fast --record out.mcap     # as fast as the graph keeps up, recorded
    fluo run bags/sessions/walk --nodes mocap_replay,fluoro_replay,sync --summary-json run.json
    fluo run bags/sessions/walk --processes                  # one process per node, over DDS
    fluo run bags/sessions/walk --fast --param registration.metric=wems   # a node's parameter

The roles are plug-ins: every package declares its nodes in the ``fluo.roles`` entry-point group of its
own ``setup.py`` (:mod:`fluo_common.plugins`), each with its start order; by default every role this
build has runs in this process, each node on its own executor thread; ``--processes`` starts each as
``python -m <module> --ros-args -p ...`` instead (they meet over DDS, as across machines, with the Fast
DDS profile of :data:`FASTDDS_PROFILE_XML`) and collects the summary each writes at exit. The downstream
nodes run with ``use_sim_time``; the MoCap replay publishes ``/clock`` (100 Hz in real time, every
:data:`FAST_CLOCK_EVERY`-th frame with ``--fast``).

``--fast`` is credit-paced: the MoCap replay runs at most :data:`FAST_WINDOW_FRAMES` frames ahead of
what the fluoroscopy replay and the sync report on ``/fluo/progress``, so no reliable queue overflows, and
it holds back while a slow stage (``RoleSpec.fast_backlog``: segmentation, registration) reports more
frames in hand than its backlog, so every frame is processed at the slowest stage's pace. The replay
starts once every node of the run has said ``ready`` (:mod:`fluo_common.ros.ready`).

The run ends when the replays are done, the sync node has flushed and no topic has moved for
``--drain-s`` seconds; Ctrl-C stops it cleanly (the bag is closed). The summary (printed, and written
with ``--summary-json``) has: ``topics`` (topic -> messages seen on the graph), ``pairs`` ([image index,
pulse index, exposure ns] ...), ``n_pairs``, ``unpaired_images``, ``unpaired_pulses`` (indices),
``clock_offset_ms``, ``clock_drift_ppm``, ``real_time_factor``, ``startup_s`` (run start to the first MoCap
frame), ``dropped`` (messages lost anywhere),
``nodes`` (each node's own summary), ``skipped`` (roles not available), ``recording``, ``bottleneck``,
``bottleneck_busy_s`` and ``bottleneck_utilisation`` (the slowest stage and the share of the run it
worked), ``ended_early`` (why a run stopped before its end, else None), ``supervision`` (``--processes``:
exits, restarts and the frames each restarted role lost), ``unanswered_frames`` (role -> the frames its
input carried that got neither its output nor a stated reason: lost, counted in ``dropped``, unless the run
was cut short), ``cut_short`` (``"timeout"``, ``"interrupted"``, why it ended early, or None) and ``cpu_s``
(CPU time of this process during the run: every node in one process, the runner's own with ``--processes``).
``fluo run`` exits 1 when frames were lost (``dropped`` > 0) or the run ended early.

The package: :mod:`.config` (the typed run configuration and the command line), :mod:`.roles` (which
roles run), :mod:`.params` (each role's parameters), :mod:`.spin` (executor threads, malloc tuning),
:mod:`.monitor` (the runner's node, the end of a run), :mod:`.inprocess` and :mod:`.processes` (the two
run paths), :mod:`.supervise` (restarting dead node processes of ``--processes``), :mod:`.summary`.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from fluo_mocap_bringup.ros.runner.config import RunConfig
from fluo_mocap_bringup.ros.runner.config import build_parser as _build_parser
from fluo_mocap_bringup.ros.runner.params import FAST_CLOCK_EVERY, FAST_WINDOW_FRAMES
from fluo_mocap_bringup.ros.runner.processes import FASTDDS_PROFILE_XML, dds_env
from fluo_mocap_bringup.ros.runner.spin import MALLOC_TUNING, malloc_env, tune_malloc

__all__ = [
    "FASTDDS_PROFILE_XML",
    "FAST_CLOCK_EVERY",
    "FAST_WINDOW_FRAMES",
    "MALLOC_TUNING",
    "RunConfig",
    "build_parser",
    "dds_env",
    "main",
    "malloc_env",
    "run_graph",
    "tune_malloc",
]

#: Keys of the summary ``fluo run`` prints (``--summary-json`` writes all of it).
BRIEF_KEYS = ("topics", "n_pairs", "unpaired_images", "unpaired_pulses", "clock_offset_ms", "clock_drift_ppm",
              "real_time_factor", "startup_s", "dropped", "skipped", "ended_early")


def build_parser() -> argparse.ArgumentParser:
    """The ``fluo run`` command line (see :class:`RunConfig` for what each flag sets)."""
    return _build_parser(__doc__)


def run_graph(config: RunConfig | argparse.Namespace) -> dict:
    """Run the graph; returns the summary (keys in this module's docstring).

    Parameters
    ----------
    config : RunConfig or argparse.Namespace
        The run, or parsed :func:`build_parser` flags.

    Returns
    -------
    dict

    Raises
    ------
    ValueError
        A bad flag, or a bad session (the message names the file and the field).
    RuntimeError
        A role asked for is not available in this build. (A node process that dies is restarted or ends
        the run early: ``supervision`` and ``ended_early`` in the summary, :mod:`.supervise`.)
    """
    from fluo_common.ros.executors import EXECUTOR_ENV, executor_kind
    from fluo_common.session import load_session
    from fluo_mocap_bringup.ros.runner.inprocess import run_in_process
    from fluo_mocap_bringup.ros.runner.params import check_params
    from fluo_mocap_bringup.ros.runner.processes import run_processes
    from fluo_mocap_bringup.ros.runner.roles import select_roles

    if isinstance(config, argparse.Namespace):
        config = RunConfig.from_args(config)
    load_session(config.session)  # fail early, naming the file and the field
    roles, skipped = select_roles(config)
    check_params(roles, config)
    if config.record:
        config.record.resolve().parent.mkdir(parents=True, exist_ok=True)
    os.environ["ROS_DOMAIN_ID"] = str(config.domain_id)
    import fluo_common.ros  # noqa: F401 - sets AMENT_PREFIX_PATH and friends

    tune_malloc()
    if config.executor:  # for the nodes of this process and the children of --processes
        os.environ[EXECUTOR_ENV] = config.executor
    executor_kind()  # a bad FLUO_EXECUTOR fails here, naming the variable

    if config.processes:
        return run_processes(config, roles, skipped)
    return run_in_process(config, roles, skipped)


def main(argv: list[str] | None = None) -> int:
    """``fluo run``: run the graph, print (unless ``--quiet``) and write (``--summary-json``) the summary.

    Parameters
    ----------
    argv : list of str, optional
        Arguments (default ``sys.argv[1:]``).

    Returns
    -------
    int
        0; 1 when frames were lost (``dropped`` > 0: queue drops, frames lost to a node restart, failed
        callbacks) or the run ended early (a node process died and was not restarted, ``ended_early``).
        The summary is written in every case.
    """
    config = RunConfig.from_args(build_parser().parse_args(argv))
    summary = run_graph(config)
    if config.summary_json:
        config.summary_json.parent.mkdir(parents=True, exist_ok=True)
        config.summary_json.write_text(json.dumps(summary, indent=2, default=str))
    if not config.quiet:
        print(json.dumps({k: summary.get(k) for k in BRIEF_KEYS}, indent=2, default=str))
    lost = int(summary.get("dropped") or 0)
    if summary.get("ended_early") or lost:
        why = summary.get("ended_early") or f"{lost} frame(s) lost: {summary.get('dropped_detail')}"
        print(f"fluo run: {why}", file=sys.stderr)
        return 1
    return 0

