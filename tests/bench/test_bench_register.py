"""Benchmark of one frame's registration (issue 14), ``runs/bench/register.json``.

A realistic phantom frame (324x332, the femur nearest the image centre) is cropped to 256x256 around the
bone (the principal point moves with the crop), and registered with the default configuration
(:class:`fluo_register.optimise.RegisterConfig`, metric ``gc``, rendering the session's CT as the node
does) from five Reference starts (each DoF
uniform in +-6.2 mm / +-4.2 deg about the true pose, thesis 2.2.5). Recorded: seconds and cost
evaluations per frame, and DiffDRR 0.6.1's time for the same search (its Siddon render of the same
volume on the same detector, timed in this run, times the evaluations of our search), the search as the
thesis ran it.

Goals (issue 14): one frame in <= 2 s on the 2-core development machine at 256x256 (a budget, judged
against the measured mean; the verdict says plainly when it is not met), and our search at least 100x
faster than the same search with DiffDRR renders (a ratio of two timings of this run, asserted).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "register"))
from _goal import say, verdict
from _graph_helpers import BENCH
from _machine import describe_machine
from _segment_helpers import make_phantoms
from test_render_diffdrr import PHANTOM_CONFIG, diffdrr_render, diffdrr_setup, phantom_femur

from fluo_common.camera import Intrinsics
from fluo_common.io.dicom import read_fluoro
from fluo_common.session import load_session
from fluo_common.truth import load_truth
from fluo_register.model import session_model
from fluo_register.optimise import RegisterConfig, Registrar, perturb, perturbation_of
from fluo_register.render import project_bounds

pytestmark = [pytest.mark.bench]

BUDGET_S = 2.0
MIN_SPEEDUP = 100.0
STARTS = 5
SIZE = 256


@pytest.mark.timeout(1800)
def test_bench_one_frame_registration(tmp_path, capfd):
    (session,) = make_phantoms([(tmp_path / "walk", PHANTOM_CONFIG | {"difficulty": "realistic"})])
    volume, model, K_full, T = phantom_femur(session)
    truth = load_truth(session)
    i = next(k for k in range(truth.T_cam_from_bone.shape[0]) if np.allclose(truth.T_cam_from_bone[k], T.as_matrix()))
    frame = read_fluoro(session / "fluoro").frame(i)
    # 256 x 256 around the bone's projection
    r0, r1, c0, c1 = project_bounds(model, T, K_full)
    rc, cc = (r0 + r1) // 2, (c0 + c1) // 2
    top = int(np.clip(rc - SIZE // 2, 0, K_full.height_px - SIZE))
    left = int(np.clip(cc - SIZE // 2, 0, K_full.width_px - SIZE))
    image = frame[top:top + SIZE, left:left + SIZE]
    K = Intrinsics(K_full.fx_px, K_full.fy_px, K_full.cx_px - left, K_full.cy_px - top, SIZE, SIZE)
    # what the node renders for the default metric: the session's CT (fluo_register.model)
    smodel = session_model(load_session(session), RegisterConfig().metric)
    reg = Registrar(smodel.model, K, RegisterConfig())
    rng = np.random.default_rng(0)
    rows = []
    reg.register(image, smodel.to_model(T))  # compile / load numba's cache
    for _ in range(STARTS):
        x0 = np.concatenate([rng.uniform(-6.2, 6.2, 3), rng.uniform(-4.2, 4.2, 3)])
        res = reg.register(image, smodel.to_model(perturb(T, x0, model.centre_mm)))
        e = perturbation_of(smodel.to_bone(res.T_cam_from_bone), T, model.centre_mm)
        rows.append({"seconds": res.time_s, "n_evals": res.n_evals, "error_knee": e.round(3).tolist(),
                     "start_knee": x0.round(3).tolist(), "quality": res.quality})
    s_frame = float(np.mean([r["seconds"] for r in rows]))
    evals = float(np.mean([r["n_evals"] for r in rows]))
    drr = diffdrr_setup(volume, K)  # DiffDRR's time per render does not depend on the volume's values
    diffdrr_render(drr, T)
    t0 = time.perf_counter()
    for _ in range(2):
        diffdrr_render(drr, T)
    t_diffdrr = (time.perf_counter() - t0) / 2
    diffdrr_search_s = t_diffdrr * evals
    budget = verdict("register", f"one frame registered in <= {BUDGET_S:g} s at {SIZE}x{SIZE} on the 2-core "
                     "development machine (issue 14)", s_frame, BUDGET_S, below=True,
                     what="mean seconds per frame")
    speed = verdict("register vs DiffDRR", f"our search at least {MIN_SPEEDUP:g}x faster than the same search with "
                    "DiffDRR 0.6.1 Siddon renders (issue 14)", diffdrr_search_s / s_frame, MIN_SPEEDUP,
                    below=False, what="DiffDRR search time / ours")
    BENCH.mkdir(parents=True, exist_ok=True)
    out = BENCH / "register.json"
    out.write_text(json.dumps({**budget, "speed_vs_diffdrr": speed, "seconds_per_frame": s_frame,
                               "evals_per_frame": evals, "diffdrr_seconds_per_render": t_diffdrr,
                               "diffdrr_seconds_same_search": diffdrr_search_s, "detector": f"{SIZE}x{SIZE}",
                               "config": f"RegisterConfig() defaults (metric {RegisterConfig().metric}, Normal bounds)",
                               "starts": rows, "machine": describe_machine()}, indent=2))
    say(capfd, budget["verdict"], speed["verdict"],
        f"  {s_frame:.2f} s and {evals:.0f} evaluations per frame; DiffDRR {t_diffdrr:.2f} s per render, "
        f"{diffdrr_search_s / 60:.1f} min for the same search", f"results: {out}")
    assert speed["goal_met"], speed["verdict"]
    if not budget["goal_met"]:
        pytest.xfail(budget["verdict"])
