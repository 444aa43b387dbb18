"""The default run path: every node of the run in this process, each on its own executor thread."""

from __future__ import annotations

import sys
import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from functools import partial

from fluo_common.plugins import RoleSpec
from fluo_mocap_bringup.plugin import RECORDER
from fluo_mocap_bringup.ros.runner.config import RunConfig
from fluo_mocap_bringup.ros.runner.monitor import await_recorder, close_recorder, make_monitor, wait_for_end
from fluo_mocap_bringup.ros.runner.params import node_params, user_param_names
from fluo_mocap_bringup.ros.runner.spin import Spinners
from fluo_mocap_bringup.ros.runner.summary import (
    add_callback_errors,
    add_unanswered,
    cpu_s,
    expected_counts,
    frame_arrivals,
    summarize,
)

__all__ = ["SWITCH_INTERVAL_S", "run_in_process", "switch_interval"]

#: The interpreter's thread switch interval while a graph runs in this process (CPython's default: 5 ms).
#: Every node shares one GIL here. A thread coming back from work done without it (the registration's
#: renders, a DDS wait) waits up to this long for a thread that holds it and runs Python. The pipeline
#: benchmark's graph (10 s walk, every default node, ``--fast``), each run against the registration alone
#: just before and after it: efficiency 0.821 at 5 ms; 0.915 and 0.874 at 1 ms (2026-12-24, 2 cores).
SWITCH_INTERVAL_S = 0.001


@contextmanager
def switch_interval(seconds: float) -> Iterator[None]:
    """``sys.setswitchinterval(seconds)`` for the block; the previous interval afterwards."""
    before = sys.getswitchinterval()
    sys.setswitchinterval(seconds)
    try:
        yield
    finally:
        sys.setswitchinterval(before)


def run_in_process(config: RunConfig, roles: Mapping[str, RoleSpec], skipped: list[str]) -> dict:
    """Run the graph in this process until it is over, at :data:`SWITCH_INTERVAL_S`; returns the summary.

    Parameters
    ----------
    config : RunConfig
        The run.
    roles : Mapping[str, RoleSpec]
        The roles to start, in start order.
    skipped : list of str
        Roles left out (for the summary).

    Returns
    -------
    dict
        :func:`fluo_mocap_bringup.ros.runner.summary.summarize`, with ``cpu_s`` (every node's CPU) and
        ``executor_errors``.
    """
    with switch_interval(SWITCH_INTERVAL_S):
        return _run(config, roles, skipped)


def _run(config: RunConfig, roles: Mapping[str, RoleSpec], skipped: list[str]) -> dict:
    """:func:`run_in_process` itself, at whatever switch interval the caller set."""
    import gc

    import rclpy
    from rclpy.parameter import Parameter
    from rclpy.signals import SignalHandlerOptions

    from fluo_common.ros.node_main import freeze_heap
    from fluo_common.ros.params import check_declared
    from fluo_common.ros.ready import announce_ready

    not_monitored = config.not_monitored
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=config.domain_id, signal_handler_options=SignalHandlerOptions.NO)
    nodes: dict = {}
    recording = None
    spinners = Spinners(context)
    monitor = None
    t0 = time.monotonic()
    t0_epoch_ns = time.time_ns()
    cpu0 = cpu_s()
    cut_short = None
    frame_topics = {r: spec.frame_topics for r, spec in roles.items() if spec.frame_topics}
    try:
        monitor = make_monitor(context, roles, skip=not_monitored,
                               indexed={t for pair in frame_topics.values() for t in pair})
        spinners.add(monitor)
        for role, spec in roles.items():
            params = node_params(role, roles, config, processes=False, tmp=None)
            overrides = [Parameter(k, value=v) for k, v in params.items()]
            node = spec.load_class()(context=context, parameter_overrides=overrides)
            nodes[role] = node
            announce_ready(node)  # the MoCap replay waits for every role's "ready" (fluo_common.ros.ready)
            check_declared(node, user_param_names(role, config), how=f"--param {role}.NAME=...")
            spinners.add(node)
        freeze_heap()
        # a node with work in hand (``idle()`` false: segmentation, registration) keeps the run going
        cut_short = wait_for_end(monitor, roles, config, t0, busy=lambda: any(
            not n.idle() for n in list(nodes.values()) if callable(getattr(n, "idle", None))))
    except KeyboardInterrupt:
        cut_short = "interrupted"
        print("fluo run: interrupted, stopping", file=sys.stderr)
    finally:
        wall = time.monotonic() - t0
        cpu = cpu_s() - cpu0
        if RECORDER in nodes and monitor is not None:
            await_recorder(nodes[RECORDER], partial(expected_counts, monitor, [
                getattr(n, "published", None) for n in nodes.values()], not_monitored))
        counts = dict(monitor.counts) if monitor is not None else {}
        spinners.stop()
        summaries = {}
        for role, node in nodes.items():
            if role == RECORDER:
                recording = close_recorder(node)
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
        if monitor is not None:
            monitor.destroy_node()
        context.try_shutdown()
        gc.unfreeze()  # freeze_heap(): the graph's objects can be collected again
    out = summarize(counts, summaries, list(roles), skipped, recording, wall, not_monitored=not_monitored,
                    started_epoch_ns=t0_epoch_ns)
    out["cpu_s"] = cpu
    out["ended_early"] = None
    add_callback_errors(out, spinners.errors)
    add_unanswered(out, frame_topics, frame_arrivals(monitor.arrivals if monitor is not None else {}, summaries),
                   cut_short=cut_short)
    return out
