"""Benchmark: nnU-Net inference time per 256x256 frame on this machine's CPU (2 threads), JSON output.

The model: ``FLUO_SEGMENT_MODEL`` (an nnU-Net model folder) if set, else a throw-away model trained
here for 1 epoch x 2 iterations on synthetic 256x256 frames (inference time depends on the plans, not
on the weights). Two plans are timed: nnU-Net's default (the network works at the frames' own pixel
size) and the fast plan ``--target-spacing-mm`` = twice the pixel size (nnU-Net resamples in and
out), which is what `fluo segment train --target-spacing-mm` writes. Acceptance: the fast plan takes at
most 150 ms per 256x256 frame (median). Results: ``runs/bench/segment_inference.json``.
"""

from __future__ import annotations

import json
import os
import statistics
import time
from pathlib import Path

import numpy as np
import pytest
from _machine import describe_machine

from fluo_segment.dataset import Case, export_dataset
from fluo_segment.predict import FemurSegmenter, PredictorConfig
from fluo_segment.synthetic import synthetic_frame, synthetic_frames
from fluo_segment.train import TrainConfig, train

pytestmark = pytest.mark.bench

SIZE = 256
SPACING_MM = 0.5
TARGET_MS = 150.0


def _tiny_model(root: Path, *, dataset_id: int, target_spacing_mm) -> Path:
    frames = synthetic_frames(8, SIZE, seed=11, markers=True)
    cases = [Case(f"femur_B{i % 2}_t_{i:04d}", f"B{i % 2}", "t", f.image, f.mask, (SPACING_MM, SPACING_MM), i)
             for i, f in enumerate(frames)]
    d = export_dataset(cases, root / "nnUNet_raw", dataset_id=dataset_id, overwrite=True)
    return train(TrainConfig(d, fold=0, epochs=1, iterations=2, target_spacing_mm=target_spacing_mm))


def _time(seg: FemurSegmenter, n: int = 20) -> dict:
    frames = [synthetic_frame(SIZE, seed=100 + i).image for i in range(4)]
    for f in frames[:3]:  # warm-up
        seg.predict(f, spacing_mm=(SPACING_MM, SPACING_MM))
    ms = []
    for i in range(n):
        t0 = time.perf_counter()
        seg.predict(frames[i % len(frames)], spacing_mm=(SPACING_MM, SPACING_MM))
        ms.append((time.perf_counter() - t0) * 1000.0)
    return {"median_ms": statistics.median(ms), "mean_ms": statistics.fmean(ms),
            "p95_ms": float(np.percentile(ms, 95)), "min_ms": min(ms), "frames": n,
            "model": str(seg.model_dir), "model_spacing_mm": list(seg.model_spacing_mm),
            "patch_size": list(seg._predictor.configuration_manager.patch_size)}


def test_bench_inference_ms_per_256_frame(tmp_path, repo_root):
    env_model = os.environ.get("FLUO_SEGMENT_MODEL")
    results: dict = {"frame_px": [SIZE, SIZE], "threads": 2, "device": "cpu", "target_ms": TARGET_MS,
                     "machine": describe_machine()}
    cfg = PredictorConfig(threads=2, use_mirroring=False)
    if env_model:
        results["given_model"] = _time(FemurSegmenter(env_model, cfg))
        fast = results["given_model"]
    else:
        native = _tiny_model(tmp_path, dataset_id=971, target_spacing_mm=None)
        results["native_plan"] = _time(FemurSegmenter(native, cfg))
        fastm = _tiny_model(tmp_path, dataset_id=972, target_spacing_mm=(2 * SPACING_MM, 2 * SPACING_MM))
        results["fast_plan"] = _time(FemurSegmenter(fastm, cfg))
        fast = results["fast_plan"]
    results["ms_per_frame"] = fast["median_ms"]
    results["passed"] = fast["median_ms"] <= TARGET_MS
    out = repo_root / "runs" / "bench"
    out.mkdir(parents=True, exist_ok=True)
    (out / "segment_inference.json").write_text(json.dumps(results, indent=2))
    print(json.dumps(results, indent=2))
    assert fast["median_ms"] <= TARGET_MS, f"{fast['median_ms']:.0f} ms per 256x256 frame > {TARGET_MS} ms"
