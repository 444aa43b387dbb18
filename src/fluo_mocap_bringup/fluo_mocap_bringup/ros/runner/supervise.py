"""Supervision of ``fluo run --processes`` (issue 15): a node process that dies is restarted, the others
keep running, and the summary says what happened and which frames were lost.

* A dead process of any role is started again after a back-off
  (:data:`fluo_mocap_bringup.ros.runner.config.RESPAWN_BACKOFF_S`, doubling with each restart of that
  role), at most ``RunConfig.max_restarts`` times. The new process builds its node, says ``ready`` on
  ``/fluo/progress`` (:mod:`fluo_common.ros.ready`), rejoins over DDS and takes the stream from there.
* A replay resumes the stream where its predecessor stopped (:func:`resume_params`): the MoCap replay at
  the first frame the runner did not see on ``/mocap/markers``, the fluoroscopy replay at the first pulse
  and image after those the runner counted (and its last progress report announced), at the runner's
  last ``/clock``. Reliable in-order delivery makes what the runner saw a prefix of what was published;
  a message that reached the sync and not the runner comes again and the sync takes it once
  (``duplicates_ignored`` in its summary). Nothing is skipped, nothing is paired twice.
* A restarted sync counts what it receives from the replays' counts at its restart (a ``--fast`` replay
  stops as soon as the runner says ``restarting`` for the sync: the sync's progress paces it), starts its
  progress at the runner's last ``/clock`` and locks the clock anew on the images it receives. The images
  its predecessor held (for its lock, or waiting for markers) and those sent while no sync was up are
  lost, and named (its frame topics are ``/fluoro/image`` -> ``/sync/markers``).
* A role out of restarts, or any death with ``--no-respawn`` ends the run early:
  the other processes are stopped, the bag is closed and the summary is still written, with
  ``ended_early`` saying why (:class:`RunEndedEarlyError`).
* Frames lost to a restart (:func:`lost_frames`): for a role that declares
  :attr:`fluo_common.plugins.RoleSpec.frame_topics` ``(input, output)``, the input frames (by acquisition
  index) that arrived before its last restarted process said ``ready`` and never got an output. Those are
  the frames in the dead process's hands, and those published while no process of the role was up. (A
  frame the role would have refused anyway, such as an initial pose without markers, is counted too.)
"""

from __future__ import annotations

import signal
import subprocess
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

from fluo_mocap_bringup.plugin import FLUORO_REPLAY, MOCAP_REPLAY, SYNC
from fluo_mocap_bringup.ros.progress import format_counts
from fluo_mocap_bringup.ros.runner.monitor import ENDING_ROLES
from fluo_mocap_bringup.ros.runner.params import ros_value

__all__ = ["READY_WAIT_S", "RunEndedEarlyError", "Supervisor", "lost_frames", "resume_params"]

#: Longest wait for a restarted process to say ``ready`` before the run may end without it.
READY_WAIT_S = 60.0


class RunEndedEarlyError(RuntimeError):
    """A node process died and is not restarted: the run ends (its summary says why)."""


def _describe(returncode: int) -> str:
    if returncode < 0:
        try:
            return f"killed by {signal.Signals(-returncode).name}"
        except ValueError:
            return f"killed by signal {-returncode}"
    return f"exit status {returncode}"


@dataclass
class _Child:
    role: str
    cmd: list[str]
    log: Path
    proc: subprocess.Popen | None = None
    restarts: int = 0
    restart_at: float | None = None
    started_ns: list[int] = field(default_factory=list)


class Supervisor:
    """Starts the node processes of a run and restarts those that die.

    Parameters
    ----------
    commands : Mapping[str, list of str]
        role -> command line (``python -m <module> --ros-args -p ...``), in start order.
    env : dict
        Environment of every process.
    logs : Path
        Folder of the logs (``<role>.log``; a restarted process appends to its role's log).
    respawn : bool
        Restart dead processes of restartable roles.
    max_restarts : int
        Restarts allowed per role.
    backoff_s : float
        Wait before the first restart of a role; doubles with each further one.
    t0 : float
        ``time.monotonic()`` at the start of the run (the ``at_s`` of events).
    on_death : callable(role) -> None, optional
        Called when a process of a restartable role died and a restart is scheduled (the runner says
        ``restarting`` for it on ``/fluo/progress``, so a ``--fast`` replay waits for its successor).
    ready : callable(role, since_ns) -> bool, optional
        Whether the role said ``ready`` at or after ``since_ns`` (wall ns): a restarted process is waited
        for (at most :data:`READY_WAIT_S`) before the run may end, so it writes its summary.
    resume : Mapping[str, callable() -> dict or None], optional
        Roles of :data:`ENDING_ROLES` that can resume mid-stream -> the extra parameters of their restarted
        process, asked at the restart (:func:`resume_params`); None refuses the restart.
    """

    def __init__(self, commands: Mapping[str, list[str]], env: dict, logs: Path, *, respawn: bool,
                 max_restarts: int, backoff_s: float, t0: float, ready=None, on_death=None, resume=None):
        self.children = {r: _Child(r, list(c), Path(logs) / f"{r}.log") for r, c in commands.items()}
        self.env = env
        self.respawn = bool(respawn)
        self.max_restarts = int(max_restarts)
        self.backoff_s = float(backoff_s)
        self.t0 = t0
        self.exits: list[dict] = []
        self.restarts: list[dict] = []
        self.stopping = False
        self._ready = ready
        self._on_death = on_death
        self._resume = dict(resume or {})

    @property
    def procs(self) -> dict[str, subprocess.Popen]:
        """role -> its current process."""
        return {r: c.proc for r, c in self.children.items() if c.proc is not None}

    def start_all(self) -> None:
        for child in self.children.values():
            self._start(child)

    def _start(self, child: _Child, extra: Mapping | None = None) -> None:
        cmd = list(child.cmd)
        for k, v in (extra or {}).items():  # after the originals: the last value of a parameter wins
            cmd += ["-p", f"{k}:={ros_value(v)}"]
        with open(child.log, "ab") as log:  # the child keeps its own descriptor
            child.proc = subprocess.Popen(cmd, env=self.env, stdout=log, stderr=subprocess.STDOUT)
        child.started_ns.append(time.time_ns())

    def restartable(self, role: str) -> bool:
        """Roles that can rejoin a running stream: the consumers, and the replays that can resume."""
        return role not in ENDING_ROLES or role in self._resume

    def poll(self) -> None:
        """Note dead processes, schedule or start restarts; raise :class:`RunEndedEarlyError` when a death
        ends the run. Called from the runner's wait loop."""
        if self.stopping:
            return
        now = time.monotonic()
        for child in self.children.values():
            if child.proc is not None and child.restart_at is None and child.proc.poll() is not None:
                rc = child.proc.returncode
                tail = child.log.read_text(errors="replace").strip().splitlines()[-1:] if child.log.exists() else []
                self.exits.append({"role": child.role, "returncode": rc, "how": _describe(rc),
                                   "at_s": round(now - self.t0, 3), "log_tail": tail[0] if tail else ""})
                if not self.respawn:
                    raise RunEndedEarlyError(f"node process {child.role} died ({_describe(rc)}); --no-respawn")
                if not self.restartable(child.role):
                    raise RunEndedEarlyError(f"node process {child.role} died ({_describe(rc)}); it cannot "
                                             "rejoin a running stream, so it is not restarted")
                if child.restarts >= self.max_restarts:
                    raise RunEndedEarlyError(f"node process {child.role} died ({_describe(rc)}) after "
                                        f"{child.restarts} restart(s); --max-restarts {self.max_restarts}")
                child.restart_at = now + self.backoff_s * 2 ** child.restarts
                if self._on_death is not None:
                    self._on_death(child.role)
            if child.restart_at is not None and now >= child.restart_at:
                child.restart_at = None
                extra = None
                if child.role in self._resume:
                    extra = self._resume[child.role]()
                    if extra is None:
                        raise RunEndedEarlyError(f"node process {child.role} died; the runner cannot tell where "
                                                 "its stream stopped, so it is not restarted")
                child.restarts += 1
                self._start(child, extra)
                entry = {"role": child.role, "attempt": child.restarts, "at_s": round(time.monotonic() - self.t0, 3),
                         "started_epoch_ns": child.started_ns[-1]}
                if extra:
                    entry["resumed_with"] = dict(extra)
                self.restarts.append(entry)

    def busy(self) -> bool:
        """A restart is pending, or a restarted process has not said ``ready`` yet (for at most
        :data:`READY_WAIT_S`): the run must not end before the new process is up."""
        if any(c.restart_at is not None for c in self.children.values()):
            return True
        if self._ready is None:
            return False
        now = time.time_ns()
        return any(c.restarts and not self._ready(c.role, c.started_ns[-1])
                   and now - c.started_ns[-1] < READY_WAIT_S * 1e9 for c in self.children.values())

    def stop_all(self, timeout_s: float = 15.0) -> None:
        """SIGINT every live process (each writes its summary), then kill what is left after ``timeout_s``."""
        self.stopping = True
        procs = [c.proc for c in self.children.values() if c.proc is not None]
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        deadline = time.monotonic() + timeout_s
        for p in procs:
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()

    def report(self) -> dict:
        """``respawn``, ``max_restarts``, ``exits`` (role, returncode, how, at_s, log_tail) and ``restarts``
        (role, attempt, at_s) of the run."""
        return {"respawn": self.respawn, "max_restarts": self.max_restarts, "exits": list(self.exits),
                "restarts": [{k: v for k, v in r.items() if k != "started_epoch_ns"} for r in self.restarts]}


def lost_frames(restarts: list[dict], frame_topics: Mapping[str, tuple[str, str]], arrivals: Mapping[str, dict],
                ready_ns: Mapping[str, list[int]], accounted: Mapping[str, Iterable[int]] | None = None
                ) -> dict[str, list[int]]:
    """The frames each restarted role lost (module docstring).

    Parameters
    ----------
    restarts : list of dict
        :attr:`Supervisor.restarts` (with ``started_epoch_ns``).
    frame_topics : Mapping[str, (str, str)]
        role -> ``(input, output)`` topics (:attr:`fluo_common.plugins.RoleSpec.frame_topics`).
    arrivals : Mapping[str, dict]
        topic -> {acquisition index: wall ns it arrived (or was published)}.
    ready_ns : Mapping[str, list of int]
        role -> wall ns of each ``ready`` it announced on ``/fluo/progress``.
    accounted : Mapping[str, iterable of int], optional
        role -> frames its last process received and answered without an output, with a reason in its
        summary (the initializer's ``answered_frames``): not lost, even when they came before its ``ready``.

    Returns
    -------
    dict
        role -> sorted acquisition indices lost; only roles that were restarted and declare frame topics.
    """
    out: dict[str, list[int]] = {}
    for role in sorted({r["role"] for r in restarts}):
        if role not in frame_topics:
            continue
        inp, outp = frame_topics[role]
        last_start = max(r["started_epoch_ns"] for r in restarts if r["role"] == role)
        ready_after = [t for t in ready_ns.get(role, []) if t >= last_start]
        up = min(ready_after) if ready_after else 2**63
        produced = set(arrivals.get(outp, {})) | {int(k) for k in (accounted or {}).get(role, ())}
        out[role] = sorted(k for k, t in arrivals.get(inp, {}).items() if k not in produced and t <= up)
    return out


def resume_params(role: str, counts: Mapping[str, int], reports: Mapping[str, Mapping[str, int]],
                  clock_ns: int | None, not_monitored=frozenset()) -> dict | None:
    """The parameters that make a restarted replay or sync resume where its predecessor stopped (module
    docstring).

    Parameters
    ----------
    role : str
        :data:`~fluo_mocap_bringup.plugin.MOCAP_REPLAY`, :data:`~fluo_mocap_bringup.plugin.FLUORO_REPLAY` or
        :data:`~fluo_mocap_bringup.plugin.SYNC`.
    counts : Mapping[str, int]
        topic -> messages the runner's monitor received (in order from each writer: a prefix of what was
        published).
    reports : Mapping[str, Mapping[str, int]]
        role -> the counts of its last progress report (the dead role's: its last before it died). The
        runner does not count ``/fluoro/image`` in ``--fast``; the fluoroscopy replay reports after each
        batch it sends.
    clock_ns : int, optional
        The latest ``/clock`` the runner saw.
    not_monitored : frozenset of str
        Topics the monitor does not count (``RunConfig.not_monitored``).

    Returns
    -------
    dict or None
        ``resume_counts`` (and ``resume_clock_ns``) for the role's node; None when the runner cannot know
        where the stream stopped (then the role is not restarted).
    """
    fluoro = dict(reports.get(FLUORO_REPLAY) or {})

    def seen(topic: str, report: Mapping[str, int]) -> int | None:
        mine = None if topic in not_monitored else int(counts.get(topic, 0))
        if mine is None and topic not in report:
            return None
        return max(mine or 0, int(report.get(topic, 0)))

    clock = {"resume_clock_ns": int(clock_ns) if clock_ns is not None else -1}
    if role == MOCAP_REPLAY:
        got = {t: seen(t, {}) for t in ("/mocap/markers", "/clock")}
        if got["/mocap/markers"] is None:
            return None
        return {"resume_counts": format_counts({t: n or 0 for t, n in got.items()})}
    if role in (FLUORO_REPLAY, SYNC):
        got = {t: seen(t, fluoro) for t in ("/fluoro/exposure", "/fluoro/image")}
        if role == SYNC:
            got["/mocap/markers"] = seen("/mocap/markers", {})
        if any(n is None for n in got.values()):
            return None
        return {"resume_counts": format_counts(got), **clock}
    return None
