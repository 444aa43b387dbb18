"""Benchmark: `fluo run --fast` at full resolution: real-time factor and drops (goal below: a ratio, 0 drops).

The 4 s walk at 1296x1328 is rendered once into ``runs/bench/sessions/`` and reused. Measured, each
on the same session: the two replays alone; replays + sync in one process (the default); the same
with ``--processes``. A 16 s walk (240 frames; rendered once too, 3-20 min on 2 cores) gives the
one-process rate of a trial of a more usual length, where the replay's start and the graph's tail
weigh less, and the replays' own rate on it. The
real-time factor is the MoCap replay's (simulated span / wall time from its first to its last
frame); the pipeline real-time factor runs to the sync's last ``/sync/image`` (the graph's tail
included); ``cpu_s`` is the runner process's CPU over the run (one process:
every node; ``--processes``: the runner only). Writes ``runs/bench/replay_fast.json``.

Goal (issue 13), as a ratio measured in the same run: on the 16 s walk (the usual length, where the
replay's start and the graph's tail weigh less), the ``--fast`` pipeline (replays + sync, one process,
to the sync's last output) runs at least at RATIO_MIN of the real-time factor of the replays working
alone on the same session (``replays_only_16s``, no consumer). The fluoroscopy replay, which reads every
full-resolution frame from its DICOM file, is the slowest node that can work alone (it needs the MoCap
replay's clock; the sync needs both). RATIO_MIN = 0.5 is what a sync costing as much per frame as the
replay it consumes gives when the two do not overlap at all (one free core); two free cores allow up
to 1. The README's absolute figures (11-14x real time on one 2-core machine, 4-5x on a slower one)
move with the processor; this ratio does not. The 4 s walk's ratio and the ``--processes`` one are
reported beside it, and 0 drops and every pair are asserted as before. Replays + sync + the MCAP recorder
on the 16 s walk (issue 15: >= RECORDED_RTF_MIN = 10x real time at full resolution, an absolute figure of
the machine) are reported in ``with_recorder``, judged in words, not asserted, beside the time bare
``os.write`` takes for the bag's bytes after the runs (``write_floor_s``, a ceiling no recording of them
passes) and the recorded pipeline's share of that ceiling. Measured 2026-12-24 on a 2-core EPYC: 2.24x
recorded, the floor 3.45, 0.52 and 0.52 s for 1.67 GB (the first while the page cache still wrote back the
runs' bags). The same recorded graph with ``--processes`` is reported too, and beside both the floor of the
images' bytes' moves (``tests/bench/_byte_floor.py``: the three image hops between processes with the
project's raw publishers and takes, paced as ``--fast``, CRC and write, nothing else) as the real-time
factor it allows (``byte_floor_real_time_factor``). Measured by hand later that day, three runs: 3.2, 2.2
and 2.4 s, 6.3, 3.9 and 4.3 CPU-s for the 240 frames: 5.0-7.2x, below the 10x goal on 2 cores (10x leaves
1.6 s and 3.2 CPU-s); the benchmark's own three runs then 2.50, 2.12 and 2.17 s (median 7.4x), the recorded
graph 4.1x in one process and 3.9x with ``--processes``. The configurations alternate
within each repetition, so that a change of the machine's load falls on all of them, after one
untimed run per session that fills the page cache.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from _byte_floor import byte_floor
from _goal import say, verdict
from _graph_helpers import BENCH, cached_phantom, domain_id, run
from _machine import describe_machine

# the first run renders both sessions (the 16 s one takes many minutes on 2 busy cores): past the
# suite's 900 s default
pytestmark = [pytest.mark.bench, pytest.mark.ros, pytest.mark.timeout(3600)]
REPEATS = 3
REPLAYS, GRAPH = "mocap_replay,fluoro_replay", "mocap_replay,fluoro_replay,sync"
RATIO_MIN = 0.5  # goal: pipeline real-time factor / the slowest node's working alone
RECORDED_RTF_MIN = 10.0  # issues 4 and 15: replays + sync + recorder, full resolution (reported)
FRAME_BYTES = 1296 * 1328 * 2  # one full-resolution mono16 frame
SESSION_16S_S = 16.0


def _figures(out: dict) -> dict:
    mocap = out["nodes"]["mocap_replay"]
    return {"real_time_factor": out["real_time_factor"],
            "pipeline_real_time_factor": out.get("pipeline_real_time_factor"), "dropped": out["dropped"],
            "dropped_detail": out["dropped_detail"], "n_pairs": out["n_pairs"],
            "replay_wall_s": mocap.get("wall_s"), "flow_control_wait_s": mocap.get("flow_control_wait_s"),
            "run_wall_s": out["wall_s"], "cpu_s": out.get("cpu_s"),
            "recorded_bytes": (out.get("recording") or {}).get("bytes"),
            "topics": {k: v for k, v in out["topics"].items() if v}}


def _summary(runs: list[dict]) -> dict:
    rtf = [r["real_time_factor"] for r in runs]
    pipe = [r["pipeline_real_time_factor"] for r in runs if r["pipeline_real_time_factor"]]
    return {"real_time_factor_median": float(np.median(rtf)), "real_time_factor_runs": rtf,
            "pipeline_real_time_factor_median": float(np.median(pipe)) if pipe else None,
            "dropped_max": max(r["dropped"] for r in runs), "runs": runs}


def _trials(session: Path, tmp: Path, configs) -> dict:
    """REPEATS runs of each ``(label, nodes, extra args)``, alternating within each repetition, after one
    untimed run of the replays (it fills the page cache with the session's frames)."""
    run(session, tmp, "--nodes", REPLAYS, "--fast")
    runs: dict[str, list[dict]] = {label: [] for label, _, _ in configs}
    for _ in range(REPEATS):
        for label, nodes, extra in configs:
            runs[label].append(_figures(run(session, tmp, "--nodes", nodes, "--fast", *extra)))
    return {label: _summary(r) for label, r in runs.items()}


def _write_floor(tmp: Path, nbytes: int, block: int = FRAME_BYTES) -> float:
    """Seconds this machine takes to write ``nbytes`` into a new file with bare ``os.write`` calls of ``block``
    bytes (into the page cache, as the recorder writes; no fsync): a floor under any recording of them."""
    import os
    import time

    buf = os.urandom(block)
    path = tmp / "write_floor.bin"
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
    t0 = time.perf_counter()
    try:
        for _ in range(max(1, nbytes // block)):
            os.write(fd, buf)
    finally:
        os.close(fd)
    seconds = time.perf_counter() - t0
    path.unlink()
    return seconds


def _ratio(pipeline: dict, alone: dict) -> float | None:
    """The pipeline's real-time factor (to the sync's last output) / the replays' own working alone."""
    p, a = pipeline["pipeline_real_time_factor_median"], alone["real_time_factor_median"]
    return p / a if p and a else None


def test_bench_replay_fast_full_resolution(tmp_path, capfd):
    session = cached_phantom("walk4s_scale1_seed2", seconds=4.0, scale=1.0, seed=2)
    res = _trials(session, tmp_path, (("replays_only", REPLAYS, ()), ("replays_sync", GRAPH, ()),
                                      ("replays_sync_processes", GRAPH, ("--processes",))))
    long_session = cached_phantom("walk16s_scale1_seed2", seconds=16.0, scale=1.0, seed=2)
    res |= _trials(long_session, tmp_path, (("replays_only_16s", REPLAYS, ()), ("replays_sync_16s", GRAPH, ()),
                                            ("replays_sync_recorder_16s", GRAPH,
                                             ("--record", str(tmp_path / "bench.mcap"))),
                                            ("replays_sync_recorder_processes_16s", GRAPH,
                                             ("--record", str(tmp_path / "bench_p.mcap"), "--processes"))))
    ratios = {"replays_sync_16s": _ratio(res["replays_sync_16s"], res["replays_only_16s"]),
              "replays_sync": _ratio(res["replays_sync"], res["replays_only"]),
              "replays_sync_processes": _ratio(res["replays_sync_processes"], res["replays_only"])}
    judged = verdict("replay --fast", f"16 s walk at full resolution: the --fast pipeline (replays + sync, one "
                     f"process, to the sync's last output) >= {RATIO_MIN:g} x the real-time factor of the replays "
                     "working alone (no consumer; the slowest node that can), same session, same run; 0 drops",
                     ratios["replays_sync_16s"], RATIO_MIN, below=False,
                     what="16 s walk: pipeline / replays-alone real-time factor (medians)")
    # issue 15 (after issue 4): replay + sync + recorder at >= 10x real time at full resolution; an absolute
    # figure of this machine, reported beside the asserted ratio, not asserted
    rec = res["replays_sync_recorder_16s"]
    recorded = verdict("replay --fast with the recorder", "16 s walk at full resolution, replays + sync + MCAP "
                       f"recorder, --fast: pipeline real-time factor >= {RECORDED_RTF_MIN:g} (issues 4 and 15; "
                       "machine-dependent, reported)", rec["pipeline_real_time_factor_median"], RECORDED_RTF_MIN,
                       below=False, what="the pipeline real-time factor with the recorder (median)")
    # the floor under that figure on this machine: the bag's bytes (both image topics, /fluoro/image and
    # /sync/image, carry every frame) written with nothing else running, after the runs, three times
    bag_bytes = int(np.median([r["recorded_bytes"] for r in rec["runs"]]))
    floors = [_write_floor(tmp_path, bag_bytes) for _ in range(REPEATS)]
    recorded["bag_bytes"] = bag_bytes
    recorded["write_floor_s"] = floors
    floor_rtf = SESSION_16S_S / float(np.median(floors))
    recorded["write_floor_real_time_factor"] = floor_rtf
    recorded["ratio_to_write_floor"] = rec["pipeline_real_time_factor_median"] / floor_rtf
    # the floor of the image bytes' moves alone (three DDS hops between processes, CRC and write; no decoding,
    # no pairing, no MCAP records), as a ceiling on the real-time factor of any graph that moves them so
    from fluo_mocap_bringup.ros.runner.processes import dds_env

    n_frames = rec["runs"][0]["n_pairs"]
    moves = [byte_floor(n_frames, tmp_path, {"ROS_DOMAIN_ID": str(domain_id()), **dds_env(tmp_path)})
             for _ in range(REPEATS)]
    cores = os.cpu_count() or 1
    ceilings = [SESSION_16S_S / max(m["wall_s"], m["cpu_total_s"] / cores) for m in moves]
    recorded["byte_floor"] = moves
    recorded["byte_floor_real_time_factor"] = float(np.median(ceilings))
    recorded["processes"] = res["replays_sync_recorder_processes_16s"]["pipeline_real_time_factor_median"]
    walls = ", ".join(f"{m['wall_s']:.2f}" for m in moves)
    cpus = ", ".join(f"{m['cpu_total_s']:.2f}" for m in moves)
    recorded["verdict"] += (f" Moving the images' bytes alone ({n_frames} frames over the three image hops "
                            "between processes, CRC and write, nothing else) took "
                            f"{walls} s and {cpus} CPU-s on {cores} cores: these moves alone allow "
                            f"{recorded['byte_floor_real_time_factor']:.1f}x real time (median); with --processes "
                            "the recorded pipeline reached "
                            f"{recorded['processes']:.2f}x.")
    recorded["verdict"] += (f" The bag holds {bag_bytes / 1e9:.2f} GB; bare os.write of as many bytes took "
                            f"{', '.join(f'{f:.2f}' for f in floors)} s here (the first while the page cache "
                            "still writes back the runs' bags), a ceiling of "
                            f"{floor_rtf:.1f}x real time at the median; the recorded pipeline reaches "
                            f"{recorded['ratio_to_write_floor']:.2f} of it.")
    BENCH.mkdir(parents=True, exist_ok=True)
    out = BENCH / "replay_fast.json"
    out.write_text(json.dumps(
        {**judged, "with_recorder": recorded, "ratios": ratios,
         "session": "walk 4 s, 1296x1328 mono16, 60 frames, 480 MoCap frames; *_16s: walk 16 s, "
                    "240 frames, 1680 MoCap frames",
         "machine": describe_machine(), **res}, indent=2))
    lines = [judged["verdict"], recorded["verdict"]]
    for label, r in res.items():
        pipe = r["pipeline_real_time_factor_median"]
        lines.append(f"  {label}: real-time factor {r['real_time_factor_median']:.2f}x"
                     + (f", pipeline {pipe:.2f}x" if pipe else "")
                     + (f", ratio to the replays alone {ratios[label]:.3g}" if ratios.get(label) else "")
                     + f", dropped {r['dropped_max']}")
    say(capfd, *lines, f"results: {out}")
    assert res["replays_sync"]["dropped_max"] == 0
    assert res["replays_sync_processes"]["dropped_max"] == 0
    assert all(r["n_pairs"] == 60 for r in res["replays_sync"]["runs"])
    assert res["replays_sync_16s"]["dropped_max"] == 0
    assert res["replays_sync_recorder_16s"]["dropped_max"] == 0
    assert res["replays_sync_recorder_processes_16s"]["dropped_max"] == 0
    assert all(m["messages_received"] == 2 * m["frames"] for m in moves)
    assert all(r["n_pairs"] == 240 for r in res["replays_sync_recorder_16s"]["runs"])
    assert all(r["n_pairs"] == 240 for r in res["replays_sync_16s"]["runs"])
    assert judged["goal_met"], judged["verdict"]
