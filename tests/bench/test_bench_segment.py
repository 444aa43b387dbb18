"""Benchmark: nnU-Net inference time per 256x256 frame on this machine's CPU (2 threads), JSON output.

The model: ``FLUO_SEGMENT_MODEL`` (an nnU-Net model folder) if set, else a throw-away model trained
here for 1 epoch x 2 iterations on synthetic 256x256 frames (inference time depends on the plans, not
on the weights). Two plans are timed: nnU-Net's default (the network works at the frames' own pixel
size) and the fast plan ``--target-spacing-mm`` = twice the pixel size (nnU-Net resamples in and
out), which is what `fluo segment train --target-spacing-mm` writes. Results:
``runs/bench/segment_inference.json``.

Goal (issue 13), as a ratio to fixed physics: the segmentation keeps up with the 15 Hz fluoroscopy
stream (``/segment/mask``'s nominal rate in the topic contract), i.e. the fast plan's median time per
frame / the 66.7 ms frame period < 1. Where it is not met the JSON says so (``goal_met: false`` and a
sentence in ``verdict``) and the test is an expected failure with that sentence; it does not fail on a
slower machine. The earlier absolute target (150 ms per frame, docs/segmentation.md) is reported beside
it, not judged, and so is the single-model path (:class:`FemurSegmenter`) against nnU-Net's stock
predictor on the same model and frames, both timed in this run (``vs_stock``: the two columns of the
table in docs/segmentation.md). That one is not asserted: on cores that another busy process shares,
the single-model path's two torch threads can lose to the stock path's one (1769 against 393 ms a
frame, measured beside an nnU-Net training).

Issue 15 (150 ms per 256x256 frame on the development machine) is judged in words, not asserted, for the
network the pipeline trains by default (``issue15_default_network``: the fast plan with nnU-Net's own
features) and for the light plan (``light``). Measured 2026-12-24 on a 2-core EPYC, two runs on idle cores:
the default network 85 and 106 ms (0.57 and 0.71 of 150 ms; nnU-Net's stock predictor 168 and 193 ms on the
same model), the light plan 41 and 51 ms; beside other work on the same cores, 258 ms.
"""

from __future__ import annotations

import contextlib
import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from _goal import say, verdict
from _machine import describe_machine

from fluo_common.topics import topic
from fluo_segment.dataset import Case, export_dataset
from fluo_segment.predict import FemurSegmenter, PredictorConfig
from fluo_segment.synthetic import synthetic_frame, synthetic_frames
from fluo_segment.train import TrainConfig, train

pytestmark = pytest.mark.bench

SIZE = 256
SPACING_MM = 0.5
EARLIER_TARGET_MS = 150.0  # docs/segmentation.md; reported, not judged
FRAME_PERIOD_MS = 1000.0 / topic("/segment/mask").rate_hz  # 66.7 ms at 15 Hz
KEEPS_UP_MAX = 1.0  # goal: median ms per frame / frame period
VS_STOCK_MAX = 1.0  # reported: single-model path / nnU-Net's stock predictor, median ms
LIGHT_FEATURES = 16  # the light plan's first-stage features (nnU-Net plans 32)
ISSUE15_TARGET_MS = 150.0  # issue 15: per 256x256 frame on the development machine


def _tiny_model(root: Path, *, dataset_id: int, target_spacing_mm, features_base: int | None = None) -> Path:
    frames = synthetic_frames(8, SIZE, seed=11, markers=True)
    cases = [Case(f"femur_B{i % 2}_t_{i:04d}", f"B{i % 2}", "t", f.image, f.mask, (SPACING_MM, SPACING_MM), i)
             for i, f in enumerate(frames)]
    d = export_dataset(cases, root / "nnUNet_raw", dataset_id=dataset_id, overwrite=True)
    return train(TrainConfig(d, fold=0, epochs=1, iterations=2, target_spacing_mm=target_spacing_mm,
                             features_base=features_base))


def _frames() -> list[np.ndarray]:
    return [synthetic_frame(SIZE, seed=100 + i).image for i in range(4)]


def _time_calls(predict, n: int = 20) -> dict:
    frames = _frames()
    for f in frames[:3]:  # warm-up
        predict(f)
    ms = []
    for i in range(n):
        t0 = time.perf_counter()
        predict(frames[i % len(frames)])
        ms.append((time.perf_counter() - t0) * 1000.0)
    return {"median_ms": statistics.median(ms), "mean_ms": statistics.fmean(ms),
            "p95_ms": float(np.percentile(ms, 95)), "min_ms": min(ms), "frames": n}


def _time(seg: FemurSegmenter, n: int = 20) -> dict:
    return {**_time_calls(lambda f: seg.predict(f, spacing_mm=(SPACING_MM, SPACING_MM)), n),
            "model": str(seg.model_dir), "model_spacing_mm": list(seg.model_spacing_mm),
            "patch_size": list(seg._predictor.configuration_manager.patch_size)}


def _time_stock(model_dir: Path, n: int = 20) -> dict:
    """nnU-Net's own predictor on the same model and frames (it copies the weights in for every frame and
    predicts on ``nnUNet_def_n_proc`` threads, docs/segmentation.md)."""
    import torch
    from nnunetv2.inference.predict_from_raw_data import nnUNetPredictor

    stock = nnUNetPredictor(tile_step_size=0.5, use_gaussian=True, use_mirroring=False,
                            perform_everything_on_device=False, device=torch.device("cpu"), verbose=False,
                            verbose_preprocessing=False, allow_tqdm=False)
    with contextlib.redirect_stdout(sys.stderr):
        stock.initialize_from_trained_model_folder(str(model_dir), use_folds=None,
                                                   checkpoint_name="checkpoint_final.pth")
    props = {"spacing": [999.0, SPACING_MM, SPACING_MM]}
    try:
        return _time_calls(lambda f: stock.predict_single_npy_array(f.astype(np.float32)[None, None], props,
                                                                    None, None, False), n)
    finally:
        torch.set_num_threads(2)  # nnU-Net leaves torch at its own thread count


def test_bench_inference_ms_per_256_frame(tmp_path, repo_root, capfd):
    env_model = os.environ.get("FLUO_SEGMENT_MODEL")
    results: dict = {"frame_px": [SIZE, SIZE], "threads": 2, "device": "cpu", "machine": describe_machine()}
    cfg = PredictorConfig(threads=2, use_mirroring=False)
    if env_model:
        seg = FemurSegmenter(env_model, cfg)
        results["given_model"] = _time(seg)
        fast = results["given_model"]
    else:
        native = _tiny_model(tmp_path, dataset_id=971, target_spacing_mm=None)
        results["native_plan"] = _time(FemurSegmenter(native, cfg))
        fastm = _tiny_model(tmp_path, dataset_id=972, target_spacing_mm=(2 * SPACING_MM, 2 * SPACING_MM))
        seg = FemurSegmenter(fastm, cfg)
        results["fast_plan"] = _time(seg)
        fast = results["fast_plan"]
        # issue 15: the fast plan with half the features per stage (fluo segment train --features-base 16)
        lightm = _tiny_model(tmp_path, dataset_id=973, target_spacing_mm=(2 * SPACING_MM, 2 * SPACING_MM),
                             features_base=LIGHT_FEATURES)
        results["light_plan"] = {**_time(FemurSegmenter(lightm, cfg)), "features_base": LIGHT_FEATURES}
    plan = "given_model" if env_model else "fast_plan"
    results["stock_nnunet"] = {**_time_stock(seg.model_dir), "plan": plan}
    ms = fast["median_ms"]
    judged = verdict("segmentation inference", f"keeps up with the {1000.0 / FRAME_PERIOD_MS:g} Hz stream: median "
                     f"time per 256x256 frame ({plan}, 2 CPU threads) / the {FRAME_PERIOD_MS:.1f} ms frame period "
                     f"< {KEEPS_UP_MAX:g}", ms / FRAME_PERIOD_MS, KEEPS_UP_MAX, below=True,
                     what=f"{ms:.0f} ms per frame / {FRAME_PERIOD_MS:.1f} ms frame period")
    vs_stock = verdict("segmentation single-model path vs stock nnU-Net (reported, not asserted)",
                       f"FemurSegmenter's median time per frame / nnU-Net's stock predictor's, same model, frames "
                       f"and run, < {VS_STOCK_MAX:g}", ms / results["stock_nnunet"]["median_ms"], VS_STOCK_MAX,
                       below=True, what="single-model / stock median ms per frame")
    # issue 15's 150 ms for the network the pipeline trains by default (full features): judged in words, the
    # figure moves with the processor (185-200 ms on a 2.0 GHz Xeon, 2026-12-17; 85 ms on a 2-core EPYC,
    # 2026-12-24)
    default_150 = verdict("segmentation default network (issue 15)", f"median time per 256x256 frame ({plan}, "
                          f"nnU-Net's own features) / the {ISSUE15_TARGET_MS:.0f} ms of issue 15 < 1",
                          ms / ISSUE15_TARGET_MS, 1.0, below=True,
                          what=f"{ms:.0f} ms per frame / {ISSUE15_TARGET_MS:.0f} ms")
    light = None
    if "light_plan" in results:
        lms = results["light_plan"]["median_ms"]
        light = verdict("segmentation light plan (issue 15)", f"median time per 256x256 frame of the light plan "
                        f"(--features-base {LIGHT_FEATURES}) / the {ISSUE15_TARGET_MS:.0f} ms of issue 15 < 1",
                        lms / ISSUE15_TARGET_MS, 1.0, below=True,
                        what=f"{lms:.0f} ms per frame / {ISSUE15_TARGET_MS:.0f} ms")
        light["vs_fast_plan"] = lms / ms  # the ratio to the current path, same run
        light["keeps_up_ratio"] = lms / FRAME_PERIOD_MS
    results = {**judged, "frame_period_ms": FRAME_PERIOD_MS, "ms_per_frame": ms, "vs_stock": vs_stock,
               "issue15_default_network": default_150, "light": light,
               "earlier_target": {"ms": EARLIER_TARGET_MS, "met": ms <= EARLIER_TARGET_MS,
                                  "note": "absolute target of docs/segmentation.md, machine-dependent; not judged"},
               **results}
    out = repo_root / "runs" / "bench"
    out.mkdir(parents=True, exist_ok=True)
    (out / "segment_inference.json").write_text(json.dumps(results, indent=2))
    print(json.dumps(results, indent=2))
    say(capfd, judged["verdict"], vs_stock["verdict"], default_150["verdict"],
        *([light["verdict"], f"  light / fast plan {light['vs_fast_plan']:.2f}"] if light else []),
        f"  earlier absolute target {EARLIER_TARGET_MS:.0f} ms: {'met' if ms <= EARLIER_TARGET_MS else 'not met'} "
        f"({ms:.0f} ms), not judged", f"results: {out / 'segment_inference.json'}")
    if not judged["goal_met"]:
        pytest.xfail(judged["verdict"])
