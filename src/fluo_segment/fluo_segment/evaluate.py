"""``fluo eval segment SESSION --model MODEL_DIR``: femur segmentation against phantom truth (thesis 3.3).

For every frame (``--every`` / ``--max-frames`` thin them out, nothing else does): nnU-Net's mask
(:class:`fluo_segment.predict.FemurSegmenter`), the target leg kept by the projected knee
(:mod:`fluo_segment.isolate`), and the CLASSICAL BASELINE (:mod:`fluo_segment.baseline`) for comparison.

The estimates are made from what a lab has, as the nodes make them:

* the camera is the session's calibration (``calibration.file`` of session.yaml, or ``--calibration
  FILE``), moved with the tube cluster and given the focal length of the session's SID
  (:func:`fluo_calib.session_camera.camera_for_session`), its intrinsics scaled to the series' size;
* the knee comes from the session's C3D markers (with their soft-tissue artefact) taken to each frame's
  exposure pulse: frames paired with the pulses of the C3D's sync channel
  (:func:`fluo_calib.temporal.pair_frames_to_pulses`), markers at that pulse by the sync node's rule
  (:func:`fluo_common.markers.markers_at`). A frame with no paired pulse has no knee: it is segmented
  as the segmentation node does then (nnU-Net's mask kept whole, the baseline without its knee prior),
  scored like the others and listed in ``unpaired_frames`` with the reason.

What is read from the phantom's truth (``truth/``, in :func:`_truth_for_comparison` alone): the true
femur masks (``truth/masks.npz``) of the evaluated frames, by acquisition index. They are only
compared with; no estimate sees them. Without a truth/ folder the CLI refuses (exit 2);
``evaluate_session(..., require_truth=False)`` then returns the estimates without the errors.

Every evaluated frame counts. A frame whose true mask is empty (the femur out of view) scores Dice 0
when the prediction is not empty (a false positive; HD95 ``inf``) and Dice 1 when it is empty too (both
masks agree that there is no femur; HD95 0), as :func:`dice` defines it; both are in the means and the
minimum, and counted: ``truth_empty_frames``, ``false_positive_frames`` / ``both_empty_frames`` (and
``baseline_*`` for the baseline).

JSON (``--json``): ``dice_mean``, ``dice_min``, ``hd95_px_mean`` (finite values;
``hd95_px_inf_frames`` counts the others), ``frames``, ``ms_per_frame`` (nnU-Net prediction + isolation,
wall clock), ``raw_dice_mean`` (before isolation), ``baseline_dice_mean``, ``baseline_dice_min``,
``baseline_hd95_px_mean``, ``isolation_failures``, ``unpaired_frames`` (``[{frame_index, reason}]``),
``truth_empty_frames``, ``false_positive_frames``, ``both_empty_frames``, ``calibration_file``,
``camera_notes`` and ``per_frame``.
``--plots DIR`` writes ``segment_overlays.png`` (six frames, predicted mask in green, truth outline in
magenta, projected knee as a cross: thesis figure 3.8) and ``segment_dice.png``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy import ndimage

__all__ = ["NO_PULSE_REASON", "compare_masks", "dice", "evaluate_session", "hd95_px", "main"]

#: Reason listed in ``unpaired_frames`` for a frame that no exposure pulse pairs with.
NO_PULSE_REASON = "no exposure pulse paired with this frame: no markers, so no knee (mask not isolated)"


def dice(pred: np.ndarray, truth: np.ndarray) -> float:
    """Dice coefficient ``2 |A & B| / (|A| + |B|)``.

    Parameters
    ----------
    pred, truth : ndarray of bool, shape (rows, cols)

    Returns
    -------
    float
        In [0, 1]; 1.0 when both masks are empty (they agree), 0.0 when exactly one is.
    """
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


def compare_masks(pred: np.ndarray, truth: np.ndarray) -> dict:
    """Errors of one predicted mask against the true one; every frame gets a score.

    Parameters
    ----------
    pred, truth : ndarray of bool, shape (rows, cols)

    Returns
    -------
    dict
        ``dice`` (:func:`dice`), ``hd95_px`` (:func:`hd95_px`) and ``case``: ``"overlap"`` (both
        masks non-empty), ``"missed"`` (truth non-empty, prediction empty: Dice 0), ``"false_positive"``
        (truth empty, prediction not: Dice 0, HD95 ``inf``) or ``"both_empty"`` (Dice 1, HD95 0).
    """
    p, g = np.asarray(pred, bool), np.asarray(truth, bool)
    if g.any():
        case = "overlap" if p.any() else "missed"
    else:
        case = "false_positive" if p.any() else "both_empty"
    return {"dice": dice(p, g), "hd95_px": hd95_px(p, g), "case": case}


# ---------------------------------------------------------------- the estimates (no truth here)
def _calibration_path(session, calibration: str | Path | None) -> Path:
    """The calibration file: ``--calibration`` when given, else ``calibration.file`` of session.yaml.

    Raises
    ------
    ValueError
        Neither given, or the file does not exist (the message names the field ``calibration.file``).
    """
    where = session.root / "session.yaml"
    if calibration is not None:
        path = Path(calibration)
        if not path.is_file():
            raise ValueError(f"--calibration {path}: no such file (it stands for field 'calibration.file' "
                             f"of {where}; run `fluo calibrate BOX_SESSION` to write one)")
        return path
    if session.calibration_file is None:
        raise ValueError(f"{where}: field 'calibration.file' is missing: `fluo eval segment` projects the knee "
                         "with the session's calibration; run `fluo calibrate BOX_SESSION` and reference its "
                         "calibration.yaml (or pass --calibration FILE)")
    path = Path(session.calibration_file)
    if not path.is_file():
        box = session.box_session or "BOX_SESSION"
        raise ValueError(f"{where}: field 'calibration.file': {path} does not exist: run `fluo calibrate {box}` "
                         "first (or pass --calibration FILE)")
    return path


def _session_camera(session, trial, series, calibration: str | Path | None):
    """Calibrated camera of the session, intrinsics at the series' size.

    Returns
    -------
    (Intrinsics, RigidTransform, Path, list of str)
        Intrinsics, ``T_cam_from_mocap``, the calibration file used, the camera's notes.
    """
    from fluo_calib.calibration_file import load_calibration
    from fluo_calib.session_camera import camera_for_session

    path = _calibration_path(session, calibration)
    cam = camera_for_session(session, trial, calibration=load_calibration(path))
    intr = cam.intrinsics
    if (intr.width_px, intr.height_px) != (series.columns, series.rows):
        intr = intr.scaled(series.columns / intr.width_px)
    return intr, cam.T_cam_from_mocap, path, list(cam.notes)


@dataclass
class _FrameEstimate:
    """What the segmentation stage produced for one frame (masks None when that method is off)."""

    position: int
    frame_index: int
    image: np.ndarray
    knee: np.ndarray | None
    raw: np.ndarray | None
    pred: np.ndarray | None
    base: np.ndarray | None
    row: dict = field(default_factory=dict)


def _estimates(session, series, trial, intrinsics, T_cam_from_mocap, pulses_ns: np.ndarray, pairing: np.ndarray,
               positions: Sequence[int], seg, *, isolate: bool, baseline: bool) -> Iterator[_FrameEstimate]:
    """Segment the frames at ``positions`` from the lab's data alone (one frame at a time).

    Parameters
    ----------
    session, series, trial
        The session, its fluoroscopy series and its C3D trial.
    intrinsics, T_cam_from_mocap
        The calibrated camera (:func:`_session_camera`).
    pulses_ns : ndarray of int64, shape (P,)
        Exposure pulses on the MoCap clock.
    pairing : ndarray of int, shape (F,)
        Pulse index of every frame, -1 where none pairs (:func:`fluo_calib.temporal.pair_frames_to_pulses`).
    positions : sequence of int
        Frame positions in the series to segment.
    seg : FemurSegmenter or None
        None: the baseline alone.
    isolate, baseline : bool

    Yields
    ------
    _FrameEstimate
        Its ``row`` holds ``frame_index``, ``pulse_index`` (None if unpaired, then ``unpaired`` with
        the reason), ``knee_uv``, and per method the timings, ``mask_px`` / ``baseline_mask_px`` and
        the isolation outcome.
    """
    from fluo_common.markers import marker_dicts, markers_at
    from fluo_segment.baseline import classical_baseline_segment
    from fluo_segment.isolate import isolate_target, knee_and_thigh_uv

    acq = np.asarray(series.acquisition_indices, dtype=int)
    labels = list(trial.labels)
    paired = [p for p in positions if pairing[p] >= 0]
    at_pulse = {}
    if paired:
        t = np.array([pulses_ns[pairing[p]] for p in paired], np.int64)
        at_pulse = dict(zip(paired, marker_dicts(markers_at(trial.frame_times_ns(), trial.points_mm, t), labels),
                            strict=True))
    for p in positions:
        a = int(acq[p])
        image = np.asarray(series.frame(p))
        row: dict = {"frame_index": a, "pulse_index": None}
        knee = thigh = None
        if p in at_pulse:
            row["pulse_index"] = int(pairing[p])
            knee, thigh = knee_and_thigh_uv(at_pulse[p], session.leg_prefix, intrinsics, T_cam_from_mocap)
        else:
            row["unpaired"] = NO_PULSE_REASON
        row["knee_uv"] = None if knee is None else [float(knee[0]), float(knee[1])]
        raw = pred = base = None
        if seg is not None:
            t0 = time.perf_counter()
            raw = np.asarray(seg.predict(image, spacing_mm=session.pixel_spacing_mm), bool)
            if isolate:
                res = isolate_target(raw, knee, thigh_uv=thigh)
                pred = np.asarray(res.mask, bool)
                row["isolation_ok"] = res.ok
                if not res.ok:
                    row["isolation_reason"] = res.reason
            else:
                pred = raw
            row["ms"] = (time.perf_counter() - t0) * 1000.0
            row["predict_ms"] = seg.last_ms
            row["mask_px"] = int(pred.sum())
        if baseline:
            base = np.asarray(classical_baseline_segment(image, knee_uv=knee, thigh_uv=thigh), bool)
            row["baseline_mask_px"] = int(base.sum())
        yield _FrameEstimate(p, a, image, knee, raw, pred, base, row)


# ---------------------------------------------------------------- the comparison (the only truth read)
def _truth_for_comparison(session, frame_indices: Sequence[int]) -> dict[int, np.ndarray]:
    """The true femur masks of the evaluated frames: all this evaluation reads of the phantom's truth.

    Parameters
    ----------
    session : fluo_common.session.Session
        A phantom session (with ``truth/``).
    frame_indices : sequence of int
        Acquisition indices of the evaluated frames.

    Returns
    -------
    dict of int -> ndarray of bool, shape (rows, cols)
        ``truth/masks.npz`` by acquisition index; indices truth does not hold are left out. Only
        compared with the estimates, never given to them.
    """
    from fluo_common.truth import load_truth

    truth = load_truth(session.root)
    pos = {int(a): i for i, a in enumerate(np.asarray(truth.frame_indices, dtype=int))}
    return {int(a): np.asarray(truth.mask(pos[int(a)]), bool) for a in frame_indices if int(a) in pos}


def _score(row: dict, pred: np.ndarray, gt: np.ndarray, prefix: str = "") -> None:
    c = compare_masks(pred, gt)
    row[f"{prefix}dice"], row[f"{prefix}hd95_px"], row[f"{prefix}case"] = c["dice"], c["hd95_px"], c["case"]


def evaluate_session(
    session_dir: str | Path,
    model_dir: str | Path | None,
    *,
    calibration: str | Path | None = None,
    every: int = 1,
    max_frames: int | None = None,
    isolate: bool = True,
    baseline: bool = True,
    threads: int = 2,
    plots_dir: str | Path | None = None,
    require_truth: bool = True,
) -> dict:
    """Score the model (and the baseline) on every frame of a phantom session.

    Parameters
    ----------
    session_dir : str or Path
    model_dir : str, Path or None
        nnU-Net model folder; None evaluates the baseline alone.
    calibration : str or Path, optional
        Calibration file instead of ``calibration.file`` of session.yaml.
    every : int
        Every N-th frame.
    max_frames : int, optional
        At most this many frames, spread over the session.
    isolate : bool
        Keep the target leg by the projected knee.
    baseline : bool
        Evaluate the classical baseline too.
    threads : int
        nnU-Net prediction threads.
    plots_dir : str or Path, optional
        Folder for ``segment_overlays.png`` and ``segment_dice.png``.
    require_truth : bool
        False: a session without ``truth/`` gives the estimates (per-frame knee, mask sizes, timings,
        unpaired frames) without the errors.

    Returns
    -------
    dict
        The summary of the module docstring.

    Raises
    ------
    ValueError
        No truth/ folder (with ``require_truth``), no calibration (naming ``calibration.file``), the
        camera update refused, or no frame to evaluate.
    """
    from fluo_calib.temporal import pair_frames_to_pulses
    from fluo_common.io.c3d import read_c3d
    from fluo_common.io.dicom import read_fluoro
    from fluo_common.io.pulses import pulse_times_from_c3d
    from fluo_common.session import load_session

    session = load_session(session_dir)
    if require_truth and not session.has_truth:
        raise ValueError(f"{session.root}: no truth/ folder; `fluo eval segment` needs a phantom session")
    trial = read_c3d(session.c3d_path)
    series = read_fluoro(session.fluoro_path)
    intr, T, cal_path, notes = _session_camera(session, trial, series, calibration)
    pulses = np.asarray(pulse_times_from_c3d(trial, session.pulse_channel), np.int64)
    pairing = np.asarray(pair_frames_to_pulses(np.asarray(series.frame_times_ns, np.int64), pulses), int)

    positions = list(range(0, series.n_frames, max(1, every)))
    if max_frames is not None and len(positions) > max_frames:
        pick = np.linspace(0, len(positions) - 1, max_frames).round().astype(int)
        positions = [positions[i] for i in sorted(set(pick.tolist()))]
    if not positions:
        raise ValueError(f"{session.root}: no frame to evaluate")
    acq = np.asarray(series.acquisition_indices, dtype=int)
    true_masks = _truth_for_comparison(session, [int(acq[p]) for p in positions]) if session.has_truth else None

    seg = None
    if model_dir is not None:
        from fluo_segment.predict import FemurSegmenter, PredictorConfig

        seg = FemurSegmenter(model_dir, PredictorConfig(threads=threads))
    plot_at = set()
    if plots_dir is not None:
        plot_at = set(np.linspace(0, len(positions) - 1, min(6, len(positions))).round().astype(int).tolist())

    rows, shown = [], []
    for k, est in enumerate(_estimates(session, series, trial, intr, T, pulses, pairing, positions, seg,
                                       isolate=isolate, baseline=baseline)):
        row = est.row
        gt = None if true_masks is None else true_masks.get(est.frame_index)
        if true_masks is not None and gt is None:
            row["no_truth"] = "acquisition index not in truth/frames.npz"
        if gt is not None:
            row["truth_empty"] = not gt.any()
            if est.pred is not None:
                row["raw_dice"] = dice(est.raw, gt)
                _score(row, est.pred, gt)
            if est.base is not None:
                _score(row, est.base, gt, "baseline_")
        rows.append(row)
        if k in plot_at:
            # without a model the figure shows the classical baseline's mask (said in its title)
            shown.append((est.frame_index, est.image, est.base if seg is None else est.pred, gt, est.knee, row))

    out = _summary(session, rows, seg, cal_path, notes, isolate=isolate, baseline=baseline,
                   with_truth=true_masks is not None)
    if plots_dir is not None:
        _plots(Path(plots_dir), shown, rows, baseline_only=seg is None)
        out["plots"] = str(plots_dir)
    return out


def _summary(session, rows: list[dict], seg, cal_path: Path, notes: list[str], *, isolate: bool, baseline: bool,
             with_truth: bool) -> dict:
    def stats(key: str) -> tuple[float, float]:
        v = np.array([r[key] for r in rows if key in r], float)
        return (float(np.mean(v)), float(np.min(v))) if len(v) else (float("nan"), float("nan"))

    def finite_mean(key: str) -> float:
        v = np.array([r[key] for r in rows if key in r], float)
        v = v[np.isfinite(v)]
        return float(np.mean(v)) if len(v) else float("inf")

    def count(key: str, value) -> int:
        return int(sum(1 for r in rows if r.get(key) == value))

    out: dict = {"session": str(session.root), "subject": session.subject, "leg": session.leg,
                 "frames": len(rows), "model": None if seg is None else str(seg.model_dir),
                 "calibration_file": str(cal_path), "camera_notes": notes, "truth": with_truth,
                 "unpaired_frames": [{"frame_index": r["frame_index"], "reason": r["unpaired"]}
                                     for r in rows if "unpaired" in r]}
    if with_truth:
        out["scored_frames"] = int(sum(1 for r in rows if "truth_empty" in r))
        out["truth_empty_frames"] = count("truth_empty", True)
        out["frames_without_truth"] = [r["frame_index"] for r in rows if "no_truth" in r]
    else:
        out["note"] = "no truth/ folder: the estimates only, no errors"
    if seg is not None:
        out["ms_per_frame"] = float(np.mean([r["ms"] for r in rows]))
        out["predict_ms_per_frame"] = float(np.mean([r["predict_ms"] for r in rows]))
        out["isolation"] = bool(isolate)
        out["isolation_failures"] = int(sum(1 for r in rows if r.get("isolation_ok") is False))
        out["model_load_s"] = seg.load_s
        if with_truth:
            out["dice_mean"], out["dice_min"] = stats("dice")
            out["hd95_px_mean"] = finite_mean("hd95_px")
            out["hd95_px_inf_frames"] = int(sum(1 for r in rows if not np.isfinite(r.get("hd95_px", 0))))
            out["raw_dice_mean"], out["raw_dice_min"] = stats("raw_dice")
            out["false_positive_frames"] = count("case", "false_positive")
            out["both_empty_frames"] = count("case", "both_empty")
    if baseline and with_truth:
        out["baseline_dice_mean"], out["baseline_dice_min"] = stats("baseline_dice")
        out["baseline_hd95_px_mean"] = finite_mean("baseline_hd95_px")
        out["baseline_false_positive_frames"] = count("baseline_case", "false_positive")
        out["baseline_both_empty_frames"] = count("baseline_case", "both_empty")
    out["per_frame"] = rows
    return out


def _plots(folder: Path, shown, rows, *, baseline_only: bool = False) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from fluo_segment.predict import overlay

    folder.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(2, 3, figsize=(12, 8.4))
    for ax in axes.ravel():
        ax.axis("off")
    for ax, (a, image, pred, gt, knee, r) in zip(axes.ravel(), shown, strict=False):
        mask = pred if pred is not None else np.zeros(np.shape(image), bool)
        ax.imshow(overlay(image, mask, truth=gt, points_uv=None if knee is None else np.asarray(knee)[None]))
        title = f"frame {a}"
        if "dice" in r:
            title += f"  Dice {r['dice']:.3f}"
        if "baseline_dice" in r:
            title += f"  (baseline {r['baseline_dice']:.3f})"
        if "unpaired" in r:
            title += "  (no pulse)"
        ax.set_title(title, fontsize=9)
    what = "Classical-baseline femur masks" if baseline_only else "Predicted femur masks"
    fig.suptitle(f"{what} (green) and truth outline (magenta), projected knee (cross)", fontsize=11)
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
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="lower left")
    fig.tight_layout()
    fig.savefig(folder / "segment_dice.png", dpi=110)
    plt.close(fig)


def build_parser(prog: str = "fluo eval segment") -> argparse.ArgumentParser:
    """The ``fluo eval segment`` argument parser."""
    p = argparse.ArgumentParser(
        prog=prog,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Femur segmentation Dice / HD95 against phantom truth, with the classical baseline beside it. "
        "The knee is projected with the session's calibration at each frame's exposure pulse; truth/ is only "
        "compared with.",
        epilog=(
            "JSON keys: dice_mean, dice_min, hd95_px_mean, frames, ms_per_frame, raw_dice_mean,\n"
            "baseline_dice_mean, baseline_dice_min, isolation_failures, unpaired_frames, truth_empty_frames,\n"
            "false_positive_frames, both_empty_frames, calibration_file, per_frame.\n"
            "Every frame counts: true mask empty and prediction not -> Dice 0; both empty -> Dice 1.\n\n"
            "examples:\n"
            "  fluo eval segment runs/ph/walk_s9 --model runs/nnunet/nnUNet_results/Dataset501_Femur/"
            "nnUNetTrainerFluoCPU__nnUNetPlans__2d --json\n"
            "  fluo eval segment runs/ph/walk_s9 --model MODEL --plots runs/eval_segment --max-frames 12\n"
            "  fluo eval segment runs/ph/walk_s9 --baseline-only --calibration runs/ph/walk_s9_box/calibration.yaml"
        ),
    )
    p.add_argument("session", help="phantom session folder (with truth/ and calibration.file in session.yaml)")
    p.add_argument("--model", default=None, help="nnU-Net model folder")
    p.add_argument("--calibration", default=None,
                   help="calibration file to use instead of calibration.file of session.yaml")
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
    """``fluo eval segment``; a ValueError (no calibration, no truth/) is turned into exit 2 by ``fluo``."""
    args = build_parser().parse_args(argv)
    if args.model is None and not args.baseline_only:
        raise ValueError("--model MODEL_DIR is required (or --baseline-only)")
    res = evaluate_session(
        args.session, None if args.baseline_only else args.model, calibration=args.calibration, every=args.every,
        max_frames=args.max_frames, isolate=not args.no_isolation, baseline=not args.no_baseline,
        threads=args.threads, plots_dir=args.plots,
    )
    if args.json:
        print(json.dumps(res, indent=2, default=float))
    else:
        print(f"{res['frames']} frames ({len(res['unpaired_frames'])} without a pulse, "
              f"{res.get('truth_empty_frames', 0)} with an empty true mask); camera {res['calibration_file']}")
        if "dice_mean" in res:
            print(f"nnU-Net: Dice mean {res['dice_mean']:.4f} (min {res['dice_min']:.4f}, "
                  f"raw {res['raw_dice_mean']:.4f}), HD95 {res['hd95_px_mean']:.1f} px, "
                  f"{res['ms_per_frame']:.0f} ms/frame, {res['false_positive_frames']} false-positive frames")
        if "baseline_dice_mean" in res:
            print(f"classical baseline: Dice mean {res['baseline_dice_mean']:.4f} "
                  f"(min {res['baseline_dice_min']:.4f}), HD95 {res['baseline_hd95_px_mean']:.1f} px, "
                  f"{res['baseline_false_positive_frames']} false-positive frames")
    return 0


if __name__ == "__main__":
    sys.exit(main())
