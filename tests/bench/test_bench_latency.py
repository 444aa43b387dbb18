"""Benchmark: latency from /fluoro/image publish to /sync/image publish (median, p99), one process and
one process per node, real time (``runs/bench/latency_sync.json``).

``all`` covers every image; ``after_lock`` only images published after the sync's first output: the
pairing core holds the first images until its clock lock (lock_images images and the pulses around
them, about 1 s of acquisition), which dominates the p99 of ``all`` and is not a transport delay.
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


def _stats(lat: np.ndarray) -> dict:
    if lat.size == 0:
        return {"n": 0}
    return {"n": int(lat.size), "median_ms": float(np.median(lat)), "p99_ms": float(np.percentile(lat, 99)),
            "max_ms": float(lat.max())}


def _latencies(out: dict) -> dict:
    pub = out["nodes"]["fluoro_replay"]["image_publish_wall_ns"]
    got = out["nodes"]["sync"]["sync_publish_wall_ns"]
    keys = [k for k in got if k in pub]
    first_out = min(got.values()) if got else 0
    lat = np.array([(got[k] - pub[k]) / 1e6 for k in keys])
    steady = np.array([(got[k] - pub[k]) / 1e6 for k in keys if pub[k] > first_out])
    return {"all": _stats(lat), "after_lock": _stats(steady), "dropped": out["dropped"],
            "dropped_detail": out["dropped_detail"], "n_pairs": out["n_pairs"],
            "unpaired_images": out["unpaired_images"], "real_time_factor": out["real_time_factor"]}


def test_bench_latency_image_to_sync(tmp_path):
    session = cached_phantom("walk4s_scale05_seed4", seconds=4.0, scale=0.5, seed=4)
    res = {}
    for label, extra in (("one_process", ()), ("processes", ("--processes",))):
        res[label] = _latencies(run(session, tmp_path, "--nodes", "mocap_replay,fluoro_replay,sync", *extra))
    BENCH.mkdir(parents=True, exist_ok=True)
    (BENCH / "latency_sync.json").write_text(json.dumps(
        {"session": "walk 4 s, 648x664 mono16, real time",
         "machine": describe_machine(), **res}, indent=2))
    for r in res.values():
        assert r["all"]["n"] == r["n_pairs"] == 60 and r["dropped"] == 0
