"""Benchmark: `fluo run --fast` at full resolution: real-time factor and drops (goal >= 10x, 0 drops).

The 4 s walk at 1296x1328 is rendered once into ``runs/bench/sessions/`` and reused. Measured, each
on the same session: the two replays alone; replays + sync in one process (the default); the same
with ``--processes``. A 16 s walk (240 frames; rendered once too, ~3 min) gives the one-process rate
of a trial of a more usual length, where the replay's start and the graph's tail weigh less. The
real-time factor is the MoCap replay's (simulated span / wall time from its first to its last
frame); the pipeline real-time factor runs to the sync's last ``/sync/image`` (the graph's tail
included); ``cpu_s`` is the runner process's CPU over the run (one process:
every node; ``--processes``: the runner only). Writes ``runs/bench/replay_fast.json``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from _graph_helpers import BENCH, cached_phantom, run
from _machine import describe_machine

pytestmark = [pytest.mark.bench, pytest.mark.ros]
REPEATS = 3


def _figures(out: dict) -> dict:
    mocap = out["nodes"]["mocap_replay"]
    return {"real_time_factor": out["real_time_factor"],
            "pipeline_real_time_factor": out.get("pipeline_real_time_factor"), "dropped": out["dropped"],
            "dropped_detail": out["dropped_detail"], "n_pairs": out["n_pairs"],
            "replay_wall_s": mocap.get("wall_s"), "flow_control_wait_s": mocap.get("flow_control_wait_s"),
            "run_wall_s": out["wall_s"], "cpu_s": out.get("cpu_s"),
            "topics": {k: v for k, v in out["topics"].items() if v}}


def _summary(runs: list[dict]) -> dict:
    rtf = [r["real_time_factor"] for r in runs]
    pipe = [r["pipeline_real_time_factor"] for r in runs if r["pipeline_real_time_factor"]]
    return {"real_time_factor_median": float(np.median(rtf)), "real_time_factor_runs": rtf,
            "pipeline_real_time_factor_median": float(np.median(pipe)) if pipe else None,
            "dropped_max": max(r["dropped"] for r in runs), "runs": runs}


def test_bench_replay_fast_full_resolution(tmp_path):
    session = cached_phantom("walk4s_scale1_seed2", seconds=4.0, scale=1.0, seed=2)
    res = {}
    for label, nodes, extra in (("replays_only", "mocap_replay,fluoro_replay", ()),
                                ("replays_sync", "mocap_replay,fluoro_replay,sync", ()),
                                ("replays_sync_processes", "mocap_replay,fluoro_replay,sync", ("--processes",))):
        runs = [_figures(run(session, tmp_path, "--nodes", nodes, "--fast", *extra)) for _ in range(REPEATS)]
        res[label] = _summary(runs)
    long_session = cached_phantom("walk16s_scale1_seed2", seconds=16.0, scale=1.0, seed=2)
    res["replays_sync_16s"] = _summary([
        _figures(run(long_session, tmp_path, "--nodes", "mocap_replay,fluoro_replay,sync", "--fast"))
        for _ in range(REPEATS)])
    BENCH.mkdir(parents=True, exist_ok=True)
    (BENCH / "replay_fast.json").write_text(json.dumps(
        {"session": "walk 4 s, 1296x1328 mono16, 60 frames, 480 MoCap frames; replays_sync_16s: walk 16 s, "
                    "240 frames, 1680 MoCap frames", "goal": ">= 10x, 0 drops",
         "machine": describe_machine(), **res}, indent=2))
    assert res["replays_sync"]["dropped_max"] == 0
    assert res["replays_sync_processes"]["dropped_max"] == 0
    assert all(r["n_pairs"] == 60 for r in res["replays_sync"]["runs"])
    assert res["replays_sync_16s"]["dropped_max"] == 0
    assert all(r["n_pairs"] == 240 for r in res["replays_sync_16s"]["runs"])
