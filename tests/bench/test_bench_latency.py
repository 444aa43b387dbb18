"""Benchmark: latency from /fluoro/image publish to /sync/image publish (median, p99), one process and
one process per node, real time (``runs/bench/latency_sync.json``).

``all`` covers every image; ``after_lock`` only images published after the sync's first output: the
pairing core holds the first images until its clock lock (lock_images images and the pulses around
them, about 1 s of acquisition), which dominates the p99 of ``all`` and is not a transport delay.

Goal (issue 13), as a ratio to the frame period measured in the same run (the median spacing of the
fluoroscopy replay's own publish times, 66.7 ms at 15 Hz): the median ``after_lock`` latency is under
half a frame period, in one process and with ``--processes``. The README states no latency figure (nor
docs/); it describes 15 Hz image streams carried with 0 drops, and half a period at the sync leaves the
other half of each frame to the stages after it. The p99 against one frame period (every image out
before the next one comes) is reported beside it, not asserted: on 2 shared cores a few late images are
the machine's load, not the graph.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from _goal import say, verdict
from _graph_helpers import BENCH, cached_phantom, run
from _machine import describe_machine

pytestmark = [pytest.mark.bench, pytest.mark.ros]
MEDIAN_MAX_PERIODS = 0.5  # goal: median after-lock latency / frame period
P99_MAX_PERIODS = 1.0  # reported: p99 after-lock latency / frame period


def _stats(lat: np.ndarray) -> dict:
    if lat.size == 0:
        return {"n": 0}
    return {"n": int(lat.size), "median_ms": float(np.median(lat)), "p99_ms": float(np.percentile(lat, 99)),
            "max_ms": float(lat.max())}


def _frame_period_ms(pub: dict[str, int]) -> float:
    """Median spacing of the replay's image publish times in this run, per acquisition index."""
    idx = sorted(int(k) for k in pub)
    t = np.array([pub[str(i)] for i in idx], dtype=np.float64)
    d = np.diff(t) / np.diff(np.array(idx, dtype=np.float64))
    return float(np.median(d)) / 1e6 if d.size else float("nan")


def _latencies(out: dict) -> dict:
    pub = out["nodes"]["fluoro_replay"]["image_publish_wall_ns"]
    got = out["nodes"]["sync"]["sync_publish_wall_ns"]
    keys = [k for k in got if k in pub]
    first_out = min(got.values()) if got else 0
    lat = np.array([(got[k] - pub[k]) / 1e6 for k in keys])
    steady = np.array([(got[k] - pub[k]) / 1e6 for k in keys if pub[k] > first_out])
    period = _frame_period_ms(pub)
    r = {"all": _stats(lat), "after_lock": _stats(steady), "frame_period_ms": period, "dropped": out["dropped"],
         "dropped_detail": out["dropped_detail"], "n_pairs": out["n_pairs"],
         "unpaired_images": out["unpaired_images"], "real_time_factor": out["real_time_factor"]}
    a = r["after_lock"]
    r["median_after_lock_periods"] = a["median_ms"] / period if a["n"] else None
    r["p99_after_lock_periods"] = a["p99_ms"] / period if a["n"] else None
    return r


def test_bench_latency_image_to_sync(tmp_path, capfd):
    session = cached_phantom("walk4s_scale05_seed4", seconds=4.0, scale=0.5, seed=4)
    res = {}
    for label, extra in (("one_process", ()), ("processes", ("--processes",))):
        res[label] = _latencies(run(session, tmp_path, "--nodes", "mocap_replay,fluoro_replay,sync", *extra))
    # the goal holds for both ways of running the graph: the worse of the two is judged
    worst = max(res, key=lambda k: res[k]["median_after_lock_periods"] or float("inf"))
    judged = verdict("latency image -> sync", f"median latency /fluoro/image -> /sync/image after the clock lock "
                     f"< {MEDIAN_MAX_PERIODS:g} frame period (measured in the run), one process and --processes",
                     res[worst]["median_after_lock_periods"], MEDIAN_MAX_PERIODS, below=True,
                     what=f"median after-lock latency / frame period ({worst}, the worse)")
    worst99 = max(res, key=lambda k: res[k]["p99_after_lock_periods"] or float("inf"))
    p99 = verdict("latency image -> sync, p99", f"p99 latency after the clock lock < {P99_MAX_PERIODS:g} frame "
                  "period (every image out before the next one; reported, not asserted)",
                  res[worst99]["p99_after_lock_periods"], P99_MAX_PERIODS, below=True,
                  what=f"p99 after-lock latency / frame period ({worst99}, the worse)")
    BENCH.mkdir(parents=True, exist_ok=True)
    out = BENCH / "latency_sync.json"
    out.write_text(json.dumps(
        {**judged, "p99": p99, "session": "walk 4 s, 648x664 mono16, real time",
         "machine": describe_machine(), **res}, indent=2))
    lines = [judged["verdict"], p99["verdict"]]
    for label, r in res.items():
        a = r["after_lock"]
        if a["n"]:
            lines.append(f"  {label}: frame period {r['frame_period_ms']:.1f} ms, after lock median "
                         f"{a['median_ms']:.1f} ms ({r['median_after_lock_periods']:.2f} periods), "
                         f"p99 {a['p99_ms']:.1f} ms ({r['p99_after_lock_periods']:.2f} periods), n {a['n']}")
    say(capfd, *lines, f"results: {out}")
    for r in res.values():
        assert r["all"]["n"] == r["n_pairs"] == 60 and r["dropped"] == 0
        assert r["after_lock"]["n"] > 0
    assert judged["goal_met"], judged["verdict"]
