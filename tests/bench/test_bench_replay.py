"""Benchmark: `fluo run --fast` at full resolution: real-time factor and drops (goal >= 10x, 0 drops)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from _graph_helpers import phantom, run

pytestmark = [pytest.mark.bench, pytest.mark.ros]
OUT = Path(__file__).resolve().parents[2] / "runs" / "bench"


def test_bench_replay_fast_full_resolution(tmp_path):
    session = phantom(tmp_path / "walk", seconds=4.0, scale=1.0, seed=2)
    res = {}
    for label, nodes in (("replays_only", "mocap_replay,fluoro_replay"),
                         ("replays_sync", "mocap_replay,fluoro_replay,sync")):
        out = run(session, tmp_path, "--nodes", nodes, "--fast")
        res[label] = {"real_time_factor": out["real_time_factor"], "dropped": out["dropped"],
                      "wall_s": out["wall_s"], "topics": {k: v for k, v in out["topics"].items() if v}}
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "replay_fast.json").write_text(json.dumps({"session": "walk 4 s, 1296x1328 mono16", **res}, indent=2))
    assert res["replays_sync"]["dropped"] == 0
