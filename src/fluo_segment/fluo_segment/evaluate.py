"""``fluo eval segment SESSION --model MODEL_DIR``: femur segmentation against phantom truth (thesis 3.3).

For every evaluated frame: nnU-Net's mask (:class:`fluo_segment.predict.FemurSegmenter`), the target
leg kept by the projected knee (:mod:`fluo_segment.isolate`), and the CLASSICAL BASELINE
(:mod:`fluo_segment.baseline`) for comparison, each scored against ``truth.mask(i)``.

Knee position: the session's C3D markers (with their soft-tissue artefact, as the node sees them)
taken to the true exposure instant by the sync node's rule (:func:`fluo_common.markers.markers_at`),
projected with the true camera
(``truth.intrinsics``, ``truth.T_cam_from_mocap``): the segmentation stage is measured on its own,
not through the calibration error.

JSON (``--json``): ``dice_mean``, ``dice_min``, ``hd95_px_mean``, ``frames``, ``ms_per_frame`` (nnU-Net
prediction + isolation, wall clock), ``raw_dice_mean`` (before isolation), ``baseline_dice_mean``,
``baseline_dice_min``, ``baseline_hd95_px_mean``, ``isolation_failures`` and ``per_frame``.
``--plots DIR`` writes ``segment_overlays.png`` (six frames, predicted mask in green, truth outline in
magenta, projected knee as a cross: thesis figure 3.8) and ``segment_dice.png``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from scipy import ndimage

from fluo_common.markers import marker_dicts, markers_at

__all__ = ["dice", "evaluate_session", "hd95_px", "main"]


def dice(pred: np.ndarray, truth: np.ndarray) -> float:
    """Dice coefficient ``2 |A & B| / (|A| + |B|)``; 1.0 when both are empty."""
    a, b = np.asarray(pred, bool), np.asarray(truth, bool)
    s = a.sum() + b.sum()
    return 1.0 if s == 0 else float(2.0 * np.logical_and(a, b).sum() / s)


def _boundary(m: np.ndarray) -> np.ndarray:
    return m & ~ndimage.binary_erosion(m, structure=np.ones((3, 3), bool), border_value=0)


def hd95_px(pred: np.ndarray, truth: np.ndarray) -> float:
    """Symmetric 95th-percentile Hausdorff distance between the mask boundaries, in pixels.

    Notes
    -----
    The distances from every boundary pixel of one mask to the nearest boundary pixel of the other,
    both ways, pooled; their 95th percentile (as medpy's ``hd95``). ``inf`` when one mask is empty and
    the other is not, 0 when both are empty.
    """
    a, b = np.asarray(pred, bool), np.asarray(truth, bool)
    if not a.any() and not b.any():
        return 0.0
    if not a.any() or not b.any():
        return float("inf")
    ea, eb = _boundary(a), _boundary(b)
    da = ndimage.distance_transform_edt(~ea)
    db = ndimage.distance_transform_edt(~eb)
    d = np.concatenate([db[ea], da[eb]])
    return float(np.percentile(d, 95))


def evaluate_session(
    session_dir: str | Path,
    model_dir: str | Path | None,
    *,
    every: int = 1,
    max_frames: int | None = None,
    isolate: bool = True,
    baseline: bool = True,
    threads: int = 2,
    plots_dir: str | Path | None = None,
) -> dict:
    """Score the model (and the baseline) on the frames of a phantom session whose truth mask is not empty.

    ``model_dir`` None evaluates the baseline alone.
    """
    from fluo_common.io.c3d import read_c3d
    from fluo_common.io.dicom import read_fluoro
    from fluo_common.session import load_session
    from fluo_common.truth import load_truth
    from fluo_segment.baseline import classical_baseline_segment
    from fluo_segment.isolate import isolate_target, knee_and_thigh_uv

    session = load_session(session_dir)
    if not session.has_truth:
        raise ValueError(f"{session.root}: no truth/ folder; `fluo eval segment` needs a phantom session")
    truth = load_truth(session.root)
    series = read_fluoro(session.fluoro_path)
    trial = read_c3d(session.c3d_path)
    acq = np.asarray(series.acquisition_indices, dtype=int)
    truth_pos = {int(a): p for p, a in enumerate(np.asarray(truth.frame_indices, dtype=int))}
    exposure = np.asarray(truth.exposure_times_ns, dtype=np.int64)
    frame_times = trial.frame_times_ns()
    seg = None
    if model_dir is not None:
        from fluo_segment.predict import FemurSegmenter, PredictorConfig

        seg = FemurSegmenter(model_dir, PredictorConfig(threads=threads))

    candidates = [p for p in range(0, series.n_frames, max(1, every)) if int(acq[p]) in truth_pos]
    masks = {p: np.asarray(truth.mask(truth_pos[int(acq[p])]), bool) for p in candidates}
    candidates = [p for p in candidates if masks[p].any()]
    if max_frames is not None and len(candidates) > max_frames:
        pick = np.linspace(0, len(candidates) - 1, max_frames).round().astype(int)
        candidates = [candidates[i] for i in sorted(set(pick.tolist()))]
    if not candidates:
        raise ValueError(f"{session.root}: no frame with a non-empty truth mask to evaluate")

    rows = []
    keep_for_plot = []
    for p in candidates:
        a = int(acq[p])
        image = np.asarray(series.frame(p))
        gt = masks[p]
        t_ns = int(exposure[truth_pos[a]])  # truth arrays are per written frame (position)
        markers = marker_dicts(markers_at(frame_times, trial.points_mm, t_ns), list(trial.labels))[0]
        knee, thigh = knee_and_thigh_uv(markers, session.leg_prefix, truth.intrinsics, truth.T_cam_from_mocap)
        row: dict = {"frame_index": a, "knee_uv": None if knee is None else [float(knee[0]), float(knee[1])]}
        pred = None
        if seg is not None:
            t0 = time.perf_counter()
            raw = seg.predict(image, spacing_mm=session.pixel_spacing_mm)
            if isolate:
                res = isolate_target(raw, knee, thigh_uv=thigh)
                pred = res.mask
                row["isolation_ok"] = res.ok
                if not res.ok:
                    row["isolation_reason"] = res.reason
            else:
                pred = raw
            row["ms"] = (time.perf_counter() - t0) * 1000.0
            row["predict_ms"] = seg.last_ms
            row["raw_dice"] = dice(raw, gt)
            row["dice"] = dice(pred, gt)
            row["hd95_px"] = hd95_px(pred, gt)
        if baseline:
            b = classical_baseline_segment(image, knee_uv=knee, thigh_uv=thigh)
            row["baseline_dice"] = dice(b, gt)
            row["baseline_hd95_px"] = hd95_px(b, gt)
        rows.append(row)
        keep_for_plot.append((a, image, pred, gt, knee))

    def stats(key: str) -> tuple[float, float]:
        v = np.array([r[key] for r in rows if key in r], float)
        return (float(np.mean(v)), float(np.min(v))) if len(v) else (float("nan"), float("nan"))

    def finite_mean(key: str) -> float:
        v = np.array([r[key] for r in rows if key in r], float)
        v = v[np.isfinite(v)]
        return float(np.mean(v)) if len(v) else float("inf")

    out: dict = {"session": str(session.root), "subject": session.subject, "leg": session.leg,
                 "frames": len(rows), "model": None if seg is None else str(seg.model_dir)}
    if seg is not None:
        out["dice_mean"], out["dice_min"] = stats("dice")
        out["hd95_px_mean"] = finite_mean("hd95_px")
        out["hd95_px_inf_frames"] = int(sum(1 for r in rows if not np.isfinite(r.get("hd95_px", 0))))
        out["ms_per_frame"] = float(np.mean([r["ms"] for r in rows]))
        out["predict_ms_per_frame"] = float(np.mean([r["predict_ms"] for r in rows]))
        out["raw_dice_mean"], out["raw_dice_min"] = stats("raw_dice")
        out["isolation"] = bool(isolate)
        out["isolation_failures"] = int(sum(1 for r in rows if r.get("isolation_ok") is False))
        out["model_load_s"] = seg.load_s
    if baseline:
        out["baseline_dice_mean"], out["baseline_dice_min"] = stats("baseline_dice")
        out["baseline_hd95_px_mean"] = finite_mean("baseline_hd95_px")
    out["per_frame"] = rows
    if plots_dir is not None:
        _plots(Path(plots_dir), keep_for_plot, rows, out)
        out["plots"] = str(plots_dir)
    return out


def _plots(folder: Path, frames, rows, summary) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from fluo_segment.predict import overlay

    folder.mkdir(parents=True, exist_ok=True)
    pick = np.linspace(0, len(frames) - 1, min(6, len(frames))).round().astype(int)
    fig, axes = plt.subplots(2, 3, figsize=(12, 8.4))
    for ax in axes.ravel():
        ax.axis("off")
    for ax, i in zip(axes.ravel(), sorted(set(pick.tolist())), strict=False):
        a, image, pred, gt, knee = frames[i]
        shown = pred if pred is not None else np.zeros_like(gt)
        ax.imshow(overlay(image, shown, truth=gt, points_uv=None if knee is None else np.asarray(knee)[None]))
        r = rows[i]
        title = f"frame {a}"
        if "dice" in r:
            title += f"  Dice {r['dice']:.3f}"
        if "baseline_dice" in r:
            title += f"  (baseline {r['baseline_dice']:.3f})"
        ax.set_title(title, fontsize=9)
    fig.suptitle("Predicted femur masks (green) and truth outline (magenta), projected knee (cross)", fontsize=11)
    fig.tight_layout()
    fig.savefig(folder / "segment_overlays.png", dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(8, 3.5))
    idx = [r["frame_index"] for r in rows]
    for key, label in (("dice", "nnU-Net + isolation"), ("raw_dice", "nnU-Net raw"),
                       ("baseline_dice", "classical baseline")):
        if any(key in r for r in rows):
            ax.plot(idx, [r.get(key, np.nan) for r in rows], marker="o", ms=3, label=label)
    ax.set_xlabel("acquisition frame index")
    ax.set_ylabel("Dice")
    ax.set_ylim(0, 1.01)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower left")
    fig.tight_layout()
    fig.savefig(folder / "segment_dice.png", dpi=110)
    plt.close(fig)


def build_parser(prog: str = "fluo eval segment") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=prog,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Femur segmentation Dice / HD95 against phantom truth, with the classical baseline beside it.",
        epilog=(
            "JSON keys: dice_mean, dice_min, hd95_px_mean, frames, ms_per_frame, raw_dice_mean,\n"
            "baseline_dice_mean, baseline_dice_min, isolation_failures, per_frame.\n\n"
            "examples:\n"
            "  fluo eval segment runs/ph/walk_s9 --model runs/nnunet/nnUNet_results/Dataset501_Femur/"
            "nnUNetTrainerFluoCPU__nnUNetPlans__2d --json\n"
            "  fluo eval segment runs/ph/walk_s9 --model MODEL --plots runs/eval_segment --max-frames 12\n"
            "  fluo eval segment runs/ph/walk_s9 --baseline-only --json"
        ),
    )
    p.add_argument("session", help="phantom session folder (with truth/)")
    p.add_argument("--model", default=None, help="nnU-Net model folder")
    p.add_argument("--baseline-only", action="store_true", help="evaluate the classical baseline alone")
    p.add_argument("--no-baseline", action="store_true", help="skip the classical baseline")
    p.add_argument("--no-isolation", action="store_true", help="score nnU-Net's mask without target-leg isolation")
    p.add_argument("--every", type=int, default=1, help="every N-th frame (default 1)")
    p.add_argument("--max-frames", type=int, default=None, help="at most N frames, spread over the session")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--json", action="store_true", help="print the JSON summary")
    p.add_argument("--plots", default=None, help="folder for segment_overlays.png and segment_dice.png")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.model is None and not args.baseline_only:
        raise ValueError("--model MODEL_DIR is required (or --baseline-only)")
    res = evaluate_session(
        args.session, None if args.baseline_only else args.model, every=args.every,
        max_frames=args.max_frames, isolate=not args.no_isolation, baseline=not args.no_baseline,
        threads=args.threads, plots_dir=args.plots,
    )
    if args.json:
        print(json.dumps(res, indent=2, default=float))
    else:
        if "dice_mean" in res:
            print(f"nnU-Net: Dice mean {res['dice_mean']:.4f} (min {res['dice_min']:.4f}, "
                  f"raw {res['raw_dice_mean']:.4f}), HD95 {res['hd95_px_mean']:.1f} px, "
                  f"{res['ms_per_frame']:.0f} ms/frame, {res['frames']} frames")
        if "baseline_dice_mean" in res:
            print(f"classical baseline: Dice mean {res['baseline_dice_mean']:.4f} "
                  f"(min {res['baseline_dice_min']:.4f}), HD95 {res['baseline_hd95_px_mean']:.1f} px")
    return 0


if __name__ == "__main__":
    sys.exit(main())
