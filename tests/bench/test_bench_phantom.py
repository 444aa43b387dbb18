"""Benchmarks of the phantom (issue 12), JSON under ``runs/bench/``:

* ``phantom_generation.json``: a 4 s walk at ``--scale 0.25`` per difficulty preset, wall time of the
  generation against the goal of one minute on 2 cores (asserted for the default preset as the ratio
  ``seconds / 60 < 1``);
* ``phantom_presets.json``: the MoCap-based initial-pose error of ``fluo eval init`` (mean absolute
  per DoF, AD_AP shaft, the camera calibrated with ``fluo calibrate`` on each walk's box trial, markers
  at the paired pulses) for each preset over three seeds, with the midpoint cube
  construction and the thesis' own (``--construction thesis --bone-axis ras_superior``), beside the
  thesis' table 3.2. The table in ``bags/README.md`` comes from this file.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from _graph_helpers import BENCH
from _machine import describe_machine

pytestmark = [pytest.mark.bench]

PRESETS = ("easy", "realistic", "thesis")
#: Thesis table 3.2: the real initial poses' errors (x, y, z mm; x, y, z deg).
THESIS_TABLE_3_2 = {"translation_mm": [-1.9, -36.4, 7.5], "rotation_deg": [12.1, -3.8, -5.9]}


def test_bench_phantom_generation_time(tmp_path):
    from fluo_mocap_bringup.phantom.config import PhantomConfig
    from fluo_mocap_bringup.phantom.generator import generate

    res = {}
    for d in PRESETS:
        t0 = time.perf_counter()
        r = generate(PhantomConfig(kind="walk", difficulty=d, seconds=4.0, scale=0.25, seed=3, progress=False),
                     tmp_path / d)
        wall = time.perf_counter() - t0
        res[d] = {"seconds": wall, "frames": r.n_frames, "ratio_to_one_minute": wall / 60.0}
    BENCH.mkdir(parents=True, exist_ok=True)
    (BENCH / "phantom_generation.json").write_text(json.dumps(
        {"session": "walk 4 s, --scale 0.25 (324x332), seed 3", "goal": "under 60 s on 2 cores",
         "machine": describe_machine(), "presets": res}, indent=2))
    assert res["realistic"]["ratio_to_one_minute"] < 1.0


def _eval(session: Path, *extra: str) -> dict:
    import contextlib
    import io

    from fluo_init.evaluate import main

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert main([str(session), "--json", *extra]) == 0
    return json.loads(buf.getvalue())["methods"]["AD_AP"]


@pytest.mark.timeout(3600)  # nine walks with their box and pendulum trials: ~10 min on 2 free cores
def test_bench_phantom_presets_initial_pose_error(tmp_path):
    import contextlib
    import io

    from fluo_calib.cli import main as calibrate_main
    from fluo_mocap_bringup.cli.phantom import main as phantom_main

    seeds = (3, 4, 5)
    out: dict = {}
    for d in PRESETS:
        rows = {"midpoint": [], "thesis": []}
        for seed in seeds:
            s = tmp_path / f"{d}{seed}"
            assert phantom_main([str(s), "--kind", "walk", "--difficulty", d, "--seconds", "4", "--scale", "0.25",
                                 "--seed", str(seed), "--with-calibration", "--quiet"]) == 0
            with contextlib.redirect_stdout(io.StringIO()):
                assert calibrate_main([str(tmp_path / f"{d}{seed}_box"), "--json"]) == 0
            for name, extra in (("midpoint", ()), ("thesis", ("--construction", "thesis", "--bone-axis",
                                                               "ras_superior"))):
                m = _eval(s, *extra)
                rows[name].append([m["translation_error_mm"][k] for k in "xyz"]
                                  + [m["rotation_error_deg"][k] for k in ("alpha", "beta", "gamma")])
        out[d] = {name: {"per_seed": v, "mean_abs": np.mean(v, axis=0).round(2).tolist()}
                  for name, v in rows.items()}
    BENCH.mkdir(parents=True, exist_ok=True)
    (BENCH / "phantom_presets.json").write_text(json.dumps(
        {"what": "fluo eval init, AD_AP, calibrated camera, markers at the paired pulses, mean absolute error "
                 "per DoF (x, y, z mm; x, y, z deg), 4 s walks at --scale 0.25 with their box and pendulum "
                 "trials", "seeds": list(seeds), "thesis_table_3_2": THESIS_TABLE_3_2,
         "machine": describe_machine(), "presets": out}, indent=2))
    # the presets are ordered: the thesis preset's rotations are the worst, easy's the best
    rot = {d: float(np.mean(out[d]["midpoint"]["mean_abs"][3:])) for d in PRESETS}
    assert rot["easy"] < rot["thesis"]
