"""The run summary: what the graph carried, what it paired, what it lost (keys in the runner's docstring)."""

from __future__ import annotations

from collections.abc import Iterable

from fluo_common.constants import NS_PER_S
from fluo_mocap_bringup.plugin import MOCAP_REPLAY, REPLAY_ROLES, SYNC

__all__ = ["add_callback_errors", "bottleneck", "cpu_s", "expected_counts", "publisher_counts", "startup_s",
           "summarize"]

#: Roles whose published counts the runner's own counter checks (their losses are "(runner)" losses).
PRODUCER_ROLES = (*REPLAY_ROLES, SYNC)


def publisher_counts(published: Iterable, topics: Iterable[str]) -> dict[str, int]:
    """topic -> messages the nodes say they published (``published`` dicts of their summaries)."""
    published = list(published)
    return {t: sum(int(p.get(t, 0)) for p in published if isinstance(p, dict)) for t in topics}


def expected_counts(monitor, published: list, not_monitored: frozenset[str]) -> dict[str, int]:
    """Messages a complete recording holds: the runner's counts, the publishers' for ``not_monitored``."""
    return {**monitor.counts, **publisher_counts(published, not_monitored)}


def summarize(monitor_counts: dict, node_summaries: dict, roles, skipped, recording, wall_s,
              *, not_monitored: frozenset[str] = frozenset(), started_epoch_ns: int | None = None) -> dict:
    """The summary of a run (without ``cpu_s`` and ``executor_errors``, which the run paths add).

    Parameters
    ----------
    monitor_counts : dict
        topic -> messages the runner's monitor saw.
    node_summaries : dict
        role -> the node's own summary.
    roles, skipped : list of str
        The roles run and those skipped.
    recording : dict or None
        The recorder's close() result.
    wall_s : float
        Wall time of the run.
    not_monitored : frozenset of str
        Topics counted by their publishers instead of the monitor.
    started_epoch_ns : int, optional
        Wall clock (``time.time_ns``) when the run began, for ``startup_s``.

    Returns
    -------
    dict
        ``topics``, ``pairs``, ``n_pairs``, ``unpaired_images``, ``unpaired_pulses``, ``clock_offset_ms``,
        ``clock_drift_ppm``, ``real_time_factor``, ``pipeline_real_time_factor``, ``dropped``,
        ``dropped_detail``, ``wall_s``, ``roles``, ``skipped``, ``recording``, ``nodes``,
        ``counted_by_publishers``, ``startup_s`` (from the run's start to the MoCap replay's first frame:
        every node constructed, matched and ready; None without a MoCap replay).
    """
    sync = node_summaries.get(SYNC) or {}
    mocap = node_summaries.get(MOCAP_REPLAY) or {}
    # --fast: images counted by their publishers (their readers check what they miss)
    monitor_counts = {**monitor_counts, **publisher_counts(
        [v.get("published") for v in node_summaries.values() if isinstance(v, dict)], not_monitored)}
    topics = {k: v for k, v in monitor_counts.items() if v or k != "/fluo/status"}
    dropped = 0
    lost: dict[str, int] = {}
    # what producers published and the runner's own subscription did not see
    for role in PRODUCER_ROLES:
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
        if role in PRODUCER_ROLES or not isinstance(summ, dict):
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
    startup = startup_s(mocap, started_epoch_ns)
    return {
        "topics": topics,
        "pairs": pairs,
        "n_pairs": len(pairs),
        "unpaired_images": sync.get("unpaired_images", []),
        "unpaired_pulses": sync.get("unpaired_pulses", []),
        "clock_offset_ms": sync.get("clock_offset_ms"),
        "clock_drift_ppm": sync.get("clock_drift_ppm"),
        "real_time_factor": mocap.get("real_time_factor"),
        "pipeline_real_time_factor": pipeline_rtf(mocap, sync),
        "dropped": dropped,
        "dropped_detail": lost,
        "wall_s": wall_s,
        "startup_s": startup,
        **bottleneck(node_summaries, wall_s, startup),
        "roles": list(roles),
        "skipped": list(skipped),
        "recording": recording,
        "nodes": node_summaries,
        "counted_by_publishers": sorted(not_monitored),
    }


def pipeline_rtf(mocap: dict, sync: dict) -> float | None:
    """MoCap span / wall time from the first MoCap frame to the sync's last ``/sync/image``: the whole
    graph's pace, tail included (``real_time_factor`` is the MoCap replay's own)."""
    start = mocap.get("started_epoch_ns")
    out = [int(v) for v in (sync.get("sync_publish_wall_ns") or {}).values()]
    sim = mocap.get("sim_duration_s")
    if not (start and out and sim) or max(out) <= start:
        return None
    return float(sim) / ((max(out) - int(start)) / NS_PER_S)


def startup_s(mocap: dict, started_epoch_ns: int | None) -> float | None:
    """Seconds from the run's start to the MoCap replay's first frame (issue 15: no start-up step waits
    for a timeout because a node has nothing to say)."""
    first = mocap.get("started_epoch_ns")
    if not (first and started_epoch_ns):
        return None
    return round((int(first) - int(started_epoch_ns)) / NS_PER_S, 3)


def bottleneck(node_summaries: dict, wall_s: float, startup: float | None) -> dict:
    """The slowest stage and how busy it was (issue 15's pipeline efficiency, as far as one run tells).

    ``bottleneck``: the role whose worker spent the most seconds working (``busy_s`` of its summary);
    ``bottleneck_utilisation``: those seconds over the run's replay span (wall time after start-up). In a
    ``--fast`` run paced by that stage, 1.0 means the graph went as fast as the stage can; what is below
    is time the stage waited for frames. (The stage's throughput *alone* on the same frames is for a
    benchmark to measure: here it shares the machine with the rest of the graph.)
    """
    busy = {r: float(v["busy_s"]) for r, v in node_summaries.items()
            if isinstance(v, dict) and isinstance(v.get("busy_s"), int | float)}
    if not busy:
        return {"bottleneck": None, "bottleneck_utilisation": None}
    role = max(busy, key=busy.get)
    span = wall_s - (startup or 0.0)
    return {"bottleneck": role, "bottleneck_busy_s": round(busy[role], 3),
            "bottleneck_utilisation": round(busy[role] / span, 3) if span > 0 else None}


def add_callback_errors(out: dict, errors: list[str]) -> None:
    """A message whose callback failed was not processed: lost, and said so in the summary
    (``executor_errors``, ``dropped_detail["callback errors"]``)."""
    out["executor_errors"] = list(errors)
    if errors:
        out["dropped_detail"]["callback errors"] = len(errors)
        out["dropped"] += len(errors)


def cpu_s() -> float:
    """CPU time (user + system, s) of this process so far."""
    import resource

    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime
