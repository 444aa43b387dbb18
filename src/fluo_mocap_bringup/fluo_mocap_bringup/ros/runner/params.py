"""The ROS parameters of each role in a run (ROS parameter name -> Python value).

Common to every role: ``use_sim_time`` and the ``session`` (the recorder: its ``output``); then what the
role's own spec asks for (:attr:`fluo_common.plugins.RoleSpec.params`) and what the runner knows of its
own roles (replay pacing, the sync's inputs). ``--processes`` passes the same values as ``-p name:=value``
(:func:`ros_value`).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

from fluo_common.plugins import RoleSpec
from fluo_common.ros.ready import READY_INPUTS_PARAM, READY_PEERS_PARAM
from fluo_mocap_bringup.plugin import FLUORO_REPLAY, MOCAP_REPLAY, RECORDER, REPLAY_ROLES, RUNNER, SYNC
from fluo_mocap_bringup.ros.runner.config import RunConfig

__all__ = ["FAST_CLOCK_EVERY", "FAST_WINDOW_FRAMES", "check_params", "node_params", "ros_value", "user_param_names"]

#: ``--fast``: frames the MoCap replay may run ahead of the slowest paced consumer (1.5 s of 100 Hz).
FAST_WINDOW_FRAMES = 150
#: ``--fast``: /clock with every n-th MoCap frame (20 Hz of simulated time); real time ticks at 100 Hz.
FAST_CLOCK_EVERY = 5
#: Roles whose progress paces the MoCap replay, in this order.
PACED_ROLES = (FLUORO_REPLAY, SYNC)


def node_params(role: str, roles: Mapping[str, RoleSpec], config: RunConfig, *, processes: bool,
                tmp: Path | None) -> dict:
    """Parameters of ``role`` for this run.

    Parameters
    ----------
    role : str
        The role.
    roles : Mapping[str, RoleSpec]
        Every role of the run (:func:`fluo_mocap_bringup.ros.runner.roles.select_roles`).
    config : RunConfig
        The run.
    processes : bool
        One process per node (each then writes its summary to ``tmp/<role>.json``).
    tmp : Path, optional
        The run's temporary folder (``--processes``).

    Returns
    -------
    dict
        ROS parameter name -> bool, int, float or str.
    """
    p: dict = {"use_sim_time": True}
    if role != RECORDER:
        p["session"] = str(Path(config.session).resolve())
    else:
        p["output"] = str(Path(config.record).resolve())
    if role in REPLAY_ROLES:
        # the clock source, and the fluoroscopy replay that follows /clock with its own subscription:
        # a sim-time node clock would only add a /clock callback per tick
        p["use_sim_time"] = False
    if role == MOCAP_REPLAY:
        pace = [r for r in PACED_ROLES if r in roles]
        # every other node of the run says "ready" once built (fluo_common.ros.ready): none misses the start
        others = [r for r in roles if r != MOCAP_REPLAY]
        p.update(rate=float(config.rate), fast=bool(config.fast), wait_for=",".join([RUNNER, *others]),
                 pace_by=",".join(pace))
        if config.fast:
            # credit window: 1.5 s of frames; the paced consumers queue up to 300 markers, and the
            # progress they report (every ~0.1 s) returns credit long before the window runs out
            p["window_frames"] = FAST_WINDOW_FRAMES
            p["clock_every"] = FAST_CLOCK_EVERY
            # backpressure: the slow stages that declare a backlog hold the replay back (issue 15)
            if SYNC in roles:
                p["backlog_by"] = ",".join(f"{r}:{spec.fast_backlog}" for r, spec in roles.items()
                                           if spec.fast_backlog is not None)
        # subscribers of /mocap/markers: the runner's counter and every role that declares it reads them
        p["min_subscribers"] = 1 + sum(bool(spec.reads_mocap) for spec in roles.values())
        # writers match readers a little after readers match writers: settle before the first frame
        p["start_delay_s"] = 1.0 if processes else 0.3
    if role == FLUORO_REPLAY:
        p["image_latency_ms"] = float(config.image_latency_ms)
        if config.fast:
            p["prefetch"] = 8  # images decoded ahead: a --fast tick releases many at once
    if role == SYNC:
        p["inputs"] = ",".join(r for r in REPLAY_ROLES if r in roles)
        # only --fast pacing and the end of the run read the sync's progress
        p["progress_step_ms"] = 100.0 if config.fast else 50.0
    spec = roles.get(role)
    if processes and spec is not None and spec.frame_topics and role not in (SYNC, *REPLAY_ROLES):
        # a process (a restarted one above all) says ready only once it has matched the writer of its frames,
        # when the run has one (no waiting on silence)
        made = {s.frame_topics[1] for r, s in roles.items() if s.frame_topics and r != role}
        if SYNC in roles:
            made |= {"/sync/image", "/sync/markers"}
        if spec.frame_topics[0] in made:
            p[READY_INPUTS_PARAM] = spec.frame_topics[0]
    if processes and role != RECORDER:
        # every node process starts at once: each is matched to all the others before "ready" (and the MoCap
        # replay before its first frame), the runner's monitor and recorder included (fluo_common.ros.ready)
        p[READY_PEERS_PARAM] = ",".join([RUNNER, *(r for r in roles if r != role)])
    if processes and role != RECORDER:
        p["summary_json"] = str((tmp or Path(".")) / f"{role}.json")
    runner_set = set(p)
    if role in roles:
        p.update(roles[role].params)  # what the role's package asks of the graph (e.g. a deeper queue)
    for r, name, value in config.params:  # --param ROLE.NAME=VALUE, last word
        if r != role:
            continue
        if name in runner_set:
            raise ValueError(f"--param {r}.{name}: fluo run sets {name!r} of the {r} node itself "
                             f"(it sets {', '.join(sorted(runner_set))})")
        p[name] = value
    return p


def check_params(roles: Mapping[str, RoleSpec], config: RunConfig) -> None:
    """Refuse ``--param`` of a role that is not in this run, or of a parameter the runner sets itself.

    (A name the node does not declare is refused once the node is built:
    :func:`fluo_common.ros.params.check_declared`.)

    Raises
    ------
    ValueError
        The message names the ``--param`` and the run's roles.
    """
    for r, name, _ in config.params:
        if r not in roles:
            raise ValueError(f"--param {r}.{name}: role {r!r} is not in this run; its roles: {', '.join(roles)}")
    for role in roles:
        node_params(role, roles, config, processes=config.processes, tmp=None)


def user_param_names(role: str, config: RunConfig) -> list[str]:
    """The parameter names ``--param`` gives ``role``."""
    return [name for r, name, _ in config.params if r == role]


def ros_value(v) -> str:
    """``v`` as the value of a ``--ros-args -p name:=value`` (YAML: ``true``, ``1.0``, ``''``, ``'off'``)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, str):
        import yaml

        try:
            plain = yaml.safe_load(v) == v
        except yaml.YAMLError:
            plain = False
        # quoted where ROS would read something else: off / on / yes / no (booleans to rcl), 1.0, ''
        return v if v and plain else "'" + v.replace("'", "''") + "'"
    if isinstance(v, (tuple, list)):
        return "[" + ", ".join(ros_value(x) for x in v) + "]"
    return str(v)
