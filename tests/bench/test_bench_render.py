"""Benchmark of the registration renderer (issue 14), ``runs/bench/render.json``: time per render of ours
(:func:`fluo_register.render.render`, on two threads from ``PARALLEL_MIN_CELLS`` cells, as the registration
renders) against DiffDRR 0.6.1's Siddon renderer (the thesis's)
and nanodrr 0.1.7's ray marcher (torch backend, 500 samples per ray), torch on the machine's threads, all
on the same volume (a phantom femur's bone fraction, 127x99x248 at 0.8 mm), detector and pose, at
128x128, 256x256 and 324x332 (the phantom's detector), in one run.

Goal (issue 14), a ratio measured in the same run: ours is at least 100 times faster per render than
DiffDRR at every detector size, ours rendering at the level the registration uses for that detector
(``RenderModel.level_for_scale``: level 0 at 256x256 and 324x332, level 1 at 128x128, where a voxel is
0.3 px). The same ratio for level 0 everywhere (the very voxels DiffDRR traces) is reported beside it,
not asserted: our cost goes with the voxels (672k), DiffDRR's with the rays, so at 128x128 level 0 spends
most of its time on sub-pixel voxels. Also recorded: ours at levels 1 and 2 at each size and at half scale
(the phantom's detector scaled by 0.5, levels 0-2 and the one ``level_for_scale`` picks), and the NCC of
every render against DiffDRR's (ours conforms, see ``tests/register/test_render_diffdrr.py``).

Timings are the best of 20 renders for ours (after one warm-up that compiles) and of 3 for the references
(the machine is shared: the best is the render's own cost; medians are recorded too). Ours on
``RENDER_THREADS`` threads for renders of at least ``PARALLEL_MIN_CELLS`` cells (one below), torch's default
threads (the cores) for the references; both are recorded.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "register"))
from _goal import say, verdict
from _graph_helpers import BENCH
from _machine import describe_machine
from _segment_helpers import make_phantoms
from test_render_diffdrr import (
    DETECTORS,
    DIFFDRR_SDD_MM,
    PHANTOM_CONFIG,
    diffdrr_render,
    diffdrr_setup,
    phantom_detector,
    phantom_femur,
)

from fluo_common.camera import Intrinsics, T_cam_from_cam_cv
from fluo_common.io.volume import Volume
from fluo_common.transforms import RigidTransform
from fluo_register.render import PARALLEL_MIN_CELLS, RENDER_THREADS, render

pytestmark = [pytest.mark.bench]

MIN_SPEEDUP = 100.0  # goal: DiffDRR time / our time per render, at every detector size (level used)
OURS_REPEATS = 20
REFERENCE_REPEATS = 3


def nanodrr_setup(volume: Volume, intrinsics: Intrinsics) -> tuple:
    """nanodrr 0.1.7 set up to render ``volume`` (values as they are) in the camera ``intrinsics``.

    nanodrr's camera is OpenCV's (x along columns, y down the image, z along the beam) with pixel
    centres at half-integers: our principal point ``(cx, cy)`` is ``(cx + 1/2, cy + 1/2)`` in its ``K``.
    Its world is the volume's affine, here our bone frame (the centre voxel at the origin). Imported here,
    not at collection: torchio imports SimpleITK, after which ezc3d cannot write a C3D in this process."""
    import nanodrr.data
    import nanodrr.drr
    from torchio import ScalarImage

    data = np.asarray(volume.data, np.float32)
    spacing = np.asarray(volume.spacing_mm, float)
    affine = np.diag([*spacing, 1.0])
    affine[:3, 3] = -volume.centre_ijk * spacing
    subject = nanodrr.data.Subject.from_images(ScalarImage(tensor=torch.from_numpy(data)[None], affine=affine),
                                               convert_to_mu=False)
    K = intrinsics
    k = np.array([[K.fx_px, 0.0, K.cx_px + 0.5], [0.0, K.fy_px, K.cy_px + 0.5], [0.0, 0.0, 1.0]])
    k_inv = torch.tensor(np.linalg.inv(k), dtype=torch.float32)[None]
    return nanodrr.drr.DRR(k_inv, torch.tensor([DIFFDRR_SDD_MM]), K.height_px, K.width_px), subject


def nanodrr_render(drr, subject, T_cam_from_bone: RigidTransform) -> np.ndarray:
    """nanodrr's image (H, W): its ``rt_inv`` is the camera-to-world matrix, ``T_bone_from_cam_cv``."""
    rt_inv = torch.tensor((T_cam_from_bone.inverse() @ T_cam_from_cam_cv()).as_matrix(), dtype=torch.float32)[None]
    with torch.no_grad():
        return drr(subject, rt_inv, backend="torch")[0, 0].double().numpy()


def _time_s(fn, repeats: int) -> tuple[dict, object]:
    """``{"seconds": best, "median_seconds": median}`` of ``repeats`` calls, and the last result."""
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return {"seconds": float(np.min(times)), "median_seconds": float(np.median(times))}, out


def _ncc(a: np.ndarray, b: np.ndarray) -> float:
    a, b = a - a.mean(), b - b.mean()
    return float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum()))


@pytest.mark.timeout(1800)
def test_bench_render_speed_against_diffdrr_and_nanodrr(tmp_path, capfd):
    (session,) = make_phantoms([(tmp_path / "walk", PHANTOM_CONFIG)])
    volume, model, K_phantom, T = phantom_femur(session)
    render(model, T, K_phantom)  # compile (or load numba's cache)
    depth_mm = float((T.R @ model.centre_mm + T.t_mm)[1])  # as the registration picks its level
    sizes: dict[str, dict] = {}
    for width, height in DETECTORS:
        K = phantom_detector(K_phantom, width, height)
        drr = diffdrr_setup(volume, K)
        t_diffdrr, ref = _time_s(lambda drr=drr, K=K: diffdrr_render(drr, T), REFERENCE_REPEATS)
        nano, subject = nanodrr_setup(volume, K)
        t_nano, img_nano = _time_s(lambda nano=nano, subject=subject: nanodrr_render(nano, subject, T),
                                   REFERENCE_REPEATS)
        used = model.level_for_scale(1.0, pixel_mm_at_bone=depth_mm / K.fx_px)
        ours = {}
        for level in range(3):
            t_ours, r = _time_s(lambda K=K, level=level: render(model, T, K, level=level), OURS_REPEATS)
            ours[f"level_{level}"] = {**t_ours, "ncc_vs_diffdrr": _ncc(r.full(), ref),
                                      "speedup_vs_diffdrr": t_diffdrr["seconds"] / t_ours["seconds"],
                                      "speedup_vs_nanodrr": t_nano["seconds"] / t_ours["seconds"]}
        sizes[f"{width}x{height}"] = {
            "diffdrr_siddon": t_diffdrr, "nanodrr": {**t_nano, "ncc_vs_diffdrr": _ncc(img_nano, ref)},
            "ours": ours, "level_used": used, "speedup_vs_diffdrr": ours[f"level_{used}"]["speedup_vs_diffdrr"],
            "speedup_vs_nanodrr": ours[f"level_{used}"]["speedup_vs_nanodrr"],
            "speedup_vs_diffdrr_level_0": ours["level_0"]["speedup_vs_diffdrr"]}
    # half scale: the phantom's detector at 0.5 (what a coarse search stage renders)
    K_half = K_phantom.scaled(0.5)
    chosen = model.level_for_scale(0.5, pixel_mm_at_bone=depth_mm / K_phantom.fx_px)
    ref_half = diffdrr_render(diffdrr_setup(volume, K_half), T)
    half = {"detector": f"{K_half.width_px}x{K_half.height_px}", "level_for_scale": chosen}
    for level in range(3):
        t_ours, r = _time_s(lambda level=level: render(model, T, K_half, level=level), OURS_REPEATS)
        half[f"level_{level}"] = {**t_ours, "ncc_vs_diffdrr": _ncc(r.full(), ref_half)}

    worst = min(sizes, key=lambda k: sizes[k]["speedup_vs_diffdrr"])
    judged = verdict("render", f"our render at least {MIN_SPEEDUP:g}x faster than DiffDRR 0.6.1 Siddon per render, "
                     "same volume, detector and pose, at every detector size, ours at the level the registration "
                     "uses there (level_for_scale) (issue 14)",
                     sizes[worst]["speedup_vs_diffdrr"], MIN_SPEEDUP, below=False,
                     what=f"DiffDRR time / our time ({worst}, level {sizes[worst]['level_used']}, the least)")
    worst0 = min(sizes, key=lambda k: sizes[k]["speedup_vs_diffdrr_level_0"])
    level0 = verdict("render, level 0", "the same with ours at level 0 at every size (reported, not asserted)",
                     sizes[worst0]["speedup_vs_diffdrr_level_0"], MIN_SPEEDUP, below=False,
                     what=f"DiffDRR time / our level-0 time ({worst0}, the least)")
    BENCH.mkdir(parents=True, exist_ok=True)
    out = BENCH / "render.json"
    out.write_text(json.dumps(
        {**judged, "level_0": level0,
         "volume": f"phantom femur bone fraction {volume.shape} at {volume.spacing_mm[0]:.1f} mm, "
                   f"{model.n_voxels} voxels", "session": PHANTOM_CONFIG,
         "pose_t_mm": T.t_mm.round(1).tolist(), "torch_threads": torch.get_num_threads(),
         "render_threads": RENDER_THREADS, "parallel_min_cells": PARALLEL_MIN_CELLS,
         "timing": f"best of {OURS_REPEATS} (ours) and {REFERENCE_REPEATS} (references) renders",
         "machine": describe_machine(), "sizes": sizes, "half_scale": half}, indent=2))
    lines = [judged["verdict"], level0["verdict"]]
    for name, r in sizes.items():
        o = r["ours"]
        ms = "/".join(f"{o[f'level_{k}']['seconds'] * 1e3:.1f}" for k in range(3))
        lines.append(
            f"  {name}: DiffDRR {r['diffdrr_siddon']['seconds']:.2f} s, nanodrr {r['nanodrr']['seconds']:.2f} s, "
            f"ours level 0/1/2 {ms} ms (level {r['level_used']} used: x{r['speedup_vs_diffdrr']:.0f} DiffDRR, "
            f"x{r['speedup_vs_nanodrr']:.0f} nanodrr; level 0: x{r['speedup_vs_diffdrr_level_0']:.0f} DiffDRR); "
            f"NCC vs DiffDRR ours {o['level_0']['ncc_vs_diffdrr']:.4f}, nanodrr {r['nanodrr']['ncc_vs_diffdrr']:.4f}")
    lines.append(f"  half scale {half['detector']}: ours level 0/1/2 "
                 + "/".join(f"{half[f'level_{k}']['seconds'] * 1e3:.1f}" for k in range(3)) + " ms, NCC "
                 + "/".join(f"{half[f'level_{k}']['ncc_vs_diffdrr']:.4f}" for k in range(3))
                 + f"; level_for_scale picks {chosen}")
    say(capfd, *lines, f"results: {out}")
    for r in sizes.values():
        assert r["ours"]["level_0"]["ncc_vs_diffdrr"] >= 0.99 and r["nanodrr"]["ncc_vs_diffdrr"] >= 0.99
    assert judged["goal_met"], judged["verdict"]
