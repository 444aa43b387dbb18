"""The run summary: what the graph carried, what it paired, what it lost (keys in the runner's docstring)."""

from __future__ import annotations

from collections.abc import Iterable, Mapping

from fluo_common.constants import NS_PER_S
from fluo_mocap_bringup.plugin import FLUORO_REPLAY, MOCAP_REPLAY, REPLAY_ROLES, SYNC

__all__ = ["add_callback_errors", "add_unanswered", "answered", "bottleneck", "cpu_s", "expected_counts",
           "frame_arrivals", "publisher_counts", "startup_s", "summarize"]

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


def frame_arrivals(monitor_arrivals: Mapping[str, dict], summaries: Mapping[str, dict]) -> dict[str, dict[int, int]]:
    """topic -> {acquisition index: wall ns} of the frame topics, the image topics included.

    The runner's monitor keeps the indices of the topics it follows (``make_monitor(indexed=...)``); with
    ``--fast`` it does not follow the image topics (``RunConfig.not_monitored``): ``/sync/markers`` goes out
    with each ``/sync/image`` and stands in for it, else the sync's ``sync_publish_wall_ns``; the fluoroscopy
    replay says when it sent each image (``image_publish_wall_ns``).
    """
    out = {t: dict(v) for t, v in monitor_arrivals.items()}
    for topic, stand_in, key, role in (("/sync/image", "/sync/markers", "sync_publish_wall_ns", SYNC),
                                       ("/fluoro/image", None, "image_publish_wall_ns", FLUORO_REPLAY)):
        if topic not in out:
            out[topic] = dict(out.get(stand_in) or {}) or {
                int(k): int(v) for k, v in ((summaries.get(role) or {}).get(key) or {}).items()}
    return out


def answered(summary: Mapping) -> set[int]:
    """The frames a node received and answered without an output, for a stated reason in its summary: its
    ``answered_frames`` (the initializer's refusals, the registration's failures), the sync's
    ``unpaired_images`` and the frames a node lists in ``never_ready`` with what they waited for (the
    registration's frames whose mask or image never came: lost upstream, and counted there)."""
    return ({int(k) for k in (summary.get("answered_frames") or {})}
            | {int(k) for k in summary.get("unpaired_images") or ()}
            | {int(r["index"]) for r in summary.get("never_ready") or () if isinstance(r, Mapping)
               and r.get("index") is not None})


def add_unanswered(out: dict, frame_topics: Mapping[str, tuple[str, str]], arrivals: Mapping[str, dict],
                   already: Mapping[str, Iterable[int]] | None = None, cut_short: str | None = None) -> None:
    """Every frame a consumer's input carried gets its output or a stated reason; the others are lost
    (issue 15: a ``--processes`` benchmark run had 5 frames with neither an ``/init/pose`` nor a refusal and
    said ``dropped: 0``).

    For each role that declares ``(input, output)`` frame topics, the acquisition indices of ``input``
    (:func:`frame_arrivals`) minus those of ``output``, of :func:`answered` and of the frames already counted
    lost (the role's ``dropped_indices``, ``already``: the frames a restarted role lost) are added to
    ``out["unanswered_frames"]`` (role -> sorted indices) and to ``dropped`` / ``dropped_detail["<role>
    (unanswered)"]``, less what was counted lost without naming the frames (the sync's ``dropped``, the
    role's callbacks that raised: ``executor_errors``, :func:`add_callback_errors`). A role whose summary is
    missing (``error``) or whose topics carry no indices is not judged. A run cut short (``cut_short``:
    ``--timeout``, Ctrl-C, a run ended early) stops with frames in flight: they are named in
    ``unanswered_frames`` but not counted in ``dropped``; ``out["cut_short"]`` says why.

    Parameters
    ----------
    out : dict
        The run summary (:func:`summarize`), changed in place.
    frame_topics : Mapping[str, (str, str)]
        role -> ``(input, output)`` (:attr:`fluo_common.plugins.RoleSpec.frame_topics`).
    arrivals : Mapping[str, dict]
        topic -> {acquisition index: wall ns} (:func:`frame_arrivals`).
    already : Mapping[str, iterable of int], optional
        role -> frames counted lost elsewhere.
    cut_short : str, optional
        Why the run stopped before its end, if it did.
    """
    out["cut_short"] = cut_short
    nodes = out.get("nodes") or {}
    result: dict[str, list[int]] = {}
    for role, (inp, outp) in frame_topics.items():
        s = nodes.get(role)
        if not isinstance(s, Mapping) or "error" in s or inp not in arrivals or outp not in arrivals:
            continue
        counted = {int(i) for i in s.get("dropped_indices") or ()} | {int(i) for i in (already or {}).get(role, ())}
        missing = sorted(set(arrivals[inp]) - set(arrivals[outp]) - answered(s) - counted)
        if not missing:
            continue
        result[role] = missing
        unnamed = 0 if s.get("dropped_indices") is not None else int(out["dropped_detail"].get(
            "sync inputs" if role == SYNC else role, 0))
        unnamed += sum(1 for e in out.get("executor_errors") or () if str(e).startswith(f"{role}: "))
        extra = max(0, len(missing) - unnamed)
        if extra and not cut_short:
            out["dropped_detail"][f"{role} (unanswered)"] = extra
            out["dropped"] += extra
    out["unanswered_frames"] = result
