"""Benchmark: latency from /fluoro/image publish to /sync/image publish (median, p99), one process and
one process per node, real time."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from _graph_helpers import phantom, run

pytestmark = [pytest.mark.bench, pytest.mark.ros]
OUT = Path(__file__).resolve().parents[2] / "runs" / "bench"


def _latencies_ms(out: dict) -> np.ndarray:
    pub = out["nodes"]["fluoro_replay"]["image_publish_wall_ns"]
    got = out["nodes"]["sync"]["sync_publish_wall_ns"]
    return np.array([(got[k] - pub[k]) / 1e6 for k in got if k in pub])


def test_bench_latency_image_to_sync(tmp_path):
    session = phantom(tmp_path / "walk", seconds=4.0, scale=0.5, seed=4)
    res = {}
    for label, extra in (("one_process", ()), ("processes", ("--processes",))):
        out = run(session, tmp_path, "--nodes", "mocap_replay,fluoro_replay,sync", *extra)
        lat = _latencies_ms(out)
        res[label] = {"n": int(lat.size), "median_ms": float(np.median(lat)),
                      "p99_ms": float(np.percentile(lat, 99)), "max_ms": float(lat.max()),
                      "dropped": out["dropped"]}
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "latency_sync.json").write_text(json.dumps({"session": "walk 4 s, 648x664 mono16, real time",
                                                       **res}, indent=2))
    assert all(r["n"] > 0 for r in res.values())
