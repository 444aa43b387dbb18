"""``fluo segment dataset|train|predict``: nnU-Net v2 femur segmentation.

Usage::

    fluo segment dataset SESSIONS... --out DIR --id N [--masks FOLDER ...] [--split image|subject]
    fluo segment train DATASET_DIR --fold F [--trainer NAME] [--epochs N] [--device cpu|cuda]
    fluo segment predict MODEL_DIR IMAGES... --out DIR

A typical CPU run on phantom sessions::

    fluo phantom runs/ph/s1 --kind walk --seed 1 ...      (one folder per subject)
    fluo segment dataset runs/ph/s1 runs/ph/s2 --out runs/nnunet/nnUNet_raw --id 501
    fluo segment train runs/nnunet/nnUNet_raw/Dataset501_Femur --fold 0
    fluo eval segment runs/ph/s3 \
        --model runs/nnunet/nnUNet_results/Dataset501_Femur/nnUNetTrainerFluoCPU__nnUNetPlans__2d

Each sub-command has its own ``--help``; the nnU-Net environment is described in ``fluo_segment.env``.

This module is where the segmentation stage reads and writes files (sessions, DICOM, truth, lab masks,
images, masks and overlays); :mod:`fluo_segment.dataset` and :mod:`fluo_segment.predict` take arrays.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

import numpy as np

from fluo_segment.dataset import DatasetError
from fluo_segment.env import DEFAULT_THREADS

__all__ = ["SUBCOMMANDS", "cases_from_session", "dataset_main", "main", "masks_in_folder", "predict_main",
           "read_image_file", "read_mask_file"]

#: sub-command -> (module, function taking argv, help)
SUBCOMMANDS = {
    "dataset": ("fluo_segment.cli", "dataset_main", "export frames and masks as an nnU-Net raw dataset"),
    "train": ("fluo_segment.train", "main", "plan, preprocess and train nnU-Net (subprocess, progress shown)"),
    "predict": ("fluo_segment.cli", "predict_main", "segment images with a trained model; masks and overlays"),
}


# ---------------------------------------------------------------- dataset
def read_mask_file(path: str | Path) -> np.ndarray:
    """A lab mask (NIfTI via SimpleITK, or PNG/TIFF) -> bool (rows, cols); non-zero = femur."""
    path = Path(path)
    name = path.name.lower()
    if name.endswith((".nii", ".nii.gz", ".nrrd", ".mha")):
        import SimpleITK as sitk  # noqa: N813 (the library's usual alias)

        arr = sitk.GetArrayFromImage(sitk.ReadImage(str(path)))
    elif name.endswith(".png"):
        import cv2

        arr = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if arr is None:
            raise DatasetError(f"{path}: cannot read this PNG file")
    elif name.endswith((".tif", ".tiff")):
        import tifffile

        arr = tifffile.imread(path)
    else:
        raise DatasetError(f"{path}: mask files must be .nii, .nii.gz, .png or .tif")
    arr = np.asarray(arr)
    if arr.ndim == 3 and arr.shape[0] == 1:
        arr = arr[0]
    if arr.ndim == 3 and arr.shape[-1] in (3, 4):  # colour PNG: any non-zero colour channel
        arr = arr[..., :3].max(axis=-1)
    if arr.ndim != 2:
        raise DatasetError(f"{path}: a mask must be a 2-D image, got shape {arr.shape}")
    return arr != 0


_INDEX_RE = re.compile(r"(\d+)(?:\.nii\.gz|\.nii|\.png|\.tiff?)$", re.IGNORECASE)


def masks_in_folder(folder: str | Path) -> dict[int, Path]:
    """``{acquisition index: mask file}`` for the files of ``folder`` whose name ends in a number."""
    folder = Path(folder)
    if not folder.is_dir():
        raise DatasetError(f"{folder}: --masks must be a folder of NIfTI/PNG masks")
    out: dict[int, Path] = {}
    for p in sorted(folder.iterdir()):
        m = _INDEX_RE.search(p.name)
        if not m:
            continue
        idx = int(m.group(1))
        if idx in out:
            raise DatasetError(f"{folder}: two masks for frame {idx}: {out[idx].name} and {p.name}")
        out[idx] = p
    if not out:
        raise DatasetError(f"{folder}: no mask files named like 0017.png or frame_17.nii.gz")
    return out


def cases_from_session(session_dir: str | Path, *, masks: str | Path | None = None, every: int = 1,
                       max_frames: int | None = None, skip_empty: bool = False,
                       skipped: list[str] | None = None) -> list:
    """Read one session (its DICOM, and its phantom truth or the lab's mask folder ``masks``) and
    return its cases (:func:`fluo_segment.dataset.cases_from_series`, which documents the options)."""
    from fluo_common.io.dicom import read_fluoro
    from fluo_common.session import load_session
    from fluo_segment.dataset import cases_from_series

    session = load_session(session_dir)
    series = read_fluoro(session.fluoro_path)
    if masks is not None:
        files = masks_in_folder(masks)
        acq = set(np.asarray(series.acquisition_indices, dtype=int).tolist())
        unknown = sorted(set(files) - acq)
        if unknown:
            raise DatasetError(f"{masks}: masks for frames {unknown} that {session.fluoro_path} does not have")
        return cases_from_series(session, series, masks={i: read_mask_file(f) for i, f in files.items()},
                                 mask_sources={i: str(f) for i, f in files.items()}, every=every,
                                 max_frames=max_frames, skip_empty=skip_empty, skipped=skipped)
    truth = None
    if session.has_truth:
        from fluo_common.truth import load_truth

        truth = load_truth(session.root)
    return cases_from_series(session, series, truth=truth, every=every, max_frames=max_frames,
                             skip_empty=skip_empty, skipped=skipped)


def dataset_parser(prog: str = "fluo segment dataset") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=prog,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Export session frames and femur masks as an nnU-Net v2 raw dataset.",
        epilog=(
            "Labels come from phantom truth (truth/ of a `fluo phantom` session) unless --masks is given.\n"
            "Lab masks: a folder of NIfTI or PNG files named by acquisition frame number (0017.png,\n"
            "frame_17.nii.gz); non-zero = femur; give --masks once per session, in the same order.\n\n"
            "examples:\n"
            "  fluo segment dataset runs/ph/walk_s1 runs/ph/walk_s2 --out runs/nnunet/nnUNet_raw --id 501\n"
            "  fluo segment dataset lab/P001 lab/P002 --masks lab/P001/masks --masks lab/P002/masks \\\n"
            "      --out runs/nnunet/nnUNet_raw --id 527 --split subject\n"
            "then: fluo segment train runs/nnunet/nnUNet_raw/Dataset501_Femur --fold 0"
        ),
    )
    p.add_argument("sessions", nargs="+", help="session folders (session.yaml)")
    p.add_argument("--out", required=True, help="nnU-Net raw folder to write DatasetNNN_<name>/ into")
    p.add_argument("--id", type=int, required=True, dest="dataset_id", help="nnU-Net dataset id, 1..999")
    p.add_argument("--name", default="Femur", help="dataset name (default Femur)")
    p.add_argument("--masks", action="append", default=None,
                   help="folder of lab masks for a session (once per session, in order)")
    p.add_argument("--split", choices=("image", "subject"), default="image",
                   help="five folds over images (thesis, default) or over subjects")
    p.add_argument("--folds", type=int, default=5, help="number of folds (default 5)")
    p.add_argument("--every", type=int, default=1, help="keep every N-th frame (default 1: all)")
    p.add_argument("--max-frames", type=int, default=None, help="at most N frames per session")
    p.add_argument("--skip-empty", action="store_true",
                   help="skip frames whose mask is empty (femur out of view) instead of refusing them")
    p.add_argument("--overwrite", action="store_true", help="replace an existing dataset folder")
    return p


def dataset_main(argv: list[str] | None = None) -> int:
    """``fluo segment dataset``: read the sessions, export their cases."""
    from fluo_segment.dataset import Case, export_dataset

    args = dataset_parser().parse_args(argv)
    if args.masks is not None and len(args.masks) != len(args.sessions):
        raise DatasetError(
            f"--masks was given {len(args.masks)} times for {len(args.sessions)} sessions; give it once per session"
        )
    cases: list[Case] = []
    skipped: list[str] = []
    for i, s in enumerate(args.sessions):
        cases += cases_from_session(
            s, masks=None if args.masks is None else args.masks[i], every=args.every,
            max_frames=args.max_frames, skip_empty=args.skip_empty, skipped=skipped,
        )
    dest = export_dataset(cases, args.out, dataset_id=args.dataset_id, name=args.name, split=args.split,
                          n_folds=args.folds, overwrite=args.overwrite)
    subjects = sorted({c.subject for c in cases})
    print(f"wrote {dest}: {len(cases)} cases from {len(subjects)} subject(s) ({', '.join(subjects)}), "
          f"{args.split}-level folds")
    for s in skipped:
        print(f"skipped (empty mask): {s}", file=sys.stderr)
    return 0



# ---------------------------------------------------------------- predict
def write_png(path: str | Path, rgb_or_grey: np.ndarray) -> None:
    import cv2

    a = np.asarray(rgb_or_grey)
    if a.ndim == 3:
        a = a[..., ::-1]  # OpenCV writes BGR
    if not cv2.imwrite(str(path), np.ascontiguousarray(a)):
        raise OSError(f"{path}: could not write PNG")


def read_image_file(path: str | Path) -> list[tuple[str, np.ndarray, tuple[float, float] | None]]:
    """Frames of an image file: ``[(name, array (rows, cols), spacing (row, col) or None)]``.

    NIfTI/MHA (SimpleITK), PNG/JPEG (OpenCV, grey), TIFF (tifffile), DICOM (every frame, project reader).
    """
    path = Path(path)
    low = path.name.lower()
    stem = path.name[:-7] if low.endswith(".nii.gz") else path.stem  # keep inner dots (frame numbers)
    if low.endswith((".nii", ".nii.gz", ".mha", ".nrrd")):
        import SimpleITK as sitk  # noqa: N813 (the library's usual alias)

        img = sitk.ReadImage(str(path))
        a = sitk.GetArrayFromImage(img)
        if a.ndim == 3 and a.shape[0] == 1:
            a = a[0]
        if a.ndim != 2:
            raise ValueError(f"{path}: expected a 2-D image, got shape {a.shape}")
        sx, sy = img.GetSpacing()[:2]
        return [(stem, a, (float(sy), float(sx)))]
    if low.endswith((".png", ".jpg", ".jpeg")):
        import cv2

        a = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if a is None:
            raise ValueError(f"{path}: cannot read this image")
        if a.ndim == 3:
            a = cv2.cvtColor(a[..., :3], cv2.COLOR_BGR2GRAY)
        return [(stem, a, None)]
    if low.endswith((".tif", ".tiff")):
        import tifffile

        a = np.asarray(tifffile.imread(path))
        if a.ndim == 3 and a.shape[-1] in (3, 4):
            a = a[..., :3].mean(axis=-1)
        if a.ndim == 3:
            return [(f"{stem}_{i:04d}", a[i], None) for i in range(a.shape[0])]
        return [(stem, a, None)]
    if low.endswith((".dcm", ".dicom")) or path.is_dir():
        from fluo_common.io.dicom import read_fluoro

        s = read_fluoro(path)
        sp = tuple(s.pixel_spacing_mm) if s.pixel_spacing_mm is not None else None
        return [(f"{stem}_{int(a):04d}", s.frame(i), sp) for i, a in enumerate(s.acquisition_indices)]
    raise ValueError(f"{path}: unsupported image type (NIfTI, PNG, JPEG, TIFF or DICOM)")


def predict_parser(prog: str = "fluo segment predict") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=prog,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Segment the femur in images with a trained nnU-Net v2 model; write masks and overlays.",
        epilog=(
            "Outputs per image: <stem>_mask.png (0/255), <stem>_overlay.png (green mask), and for NIfTI\n"
            "inputs <stem>_mask.nii.gz. Pixel size: taken from NIfTI/DICOM; PNG/TIFF are assumed to have the\n"
            "model's pixel size unless --spacing-mm is given (nnU-Net resamples to the model's spacing).\n\n"
            "examples:\n"
            "  fluo segment predict \\\n"
            "      runs/nnunet/nnUNet_results/Dataset501_Femur/nnUNetTrainerFluoCPU__nnUNetPlans__2d \\\n"
            "      frames/*.nii.gz --out runs/pred\n"
            "  fluo segment predict MODEL knee.tif --spacing-mm 0.1 0.1 --rotate 1 --out runs/pred_knee"
        ),
    )
    p.add_argument("model_dir", help="nnU-Net model folder (<Trainer>__<Plans>__2d)")
    p.add_argument("images", nargs="+", help="NIfTI, PNG, TIFF or DICOM files")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--spacing-mm", type=float, nargs=2, metavar=("ROW", "COL"), default=None,
                   help="pixel size of the inputs in mm (overrides the files' own)")
    p.add_argument("--rotate", type=int, default=0, choices=(0, 1, 2, 3),
                   help="quarter turns (counter-clockwise) applied before prediction and undone on the mask, "
                        "for images whose femur does not point up as in the training frames (default 0)")
    p.add_argument("--folds", default=None, help="comma-separated folds (default: all available)")
    p.add_argument("--checkpoint", default="checkpoint_final.pth")
    p.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    p.add_argument("--threads", type=int, default=DEFAULT_THREADS)
    p.add_argument("--mirroring", action="store_true", help="nnU-Net test-time mirroring (slower)")
    p.add_argument("--figure", default=None, metavar="FILE",
                   help="also write every overlay side by side into one figure (PNG or JPEG)")
    return p


def write_figure(path: str | Path, panels: list[tuple[str, np.ndarray]], *, title: str = "",
                 panel_px: int = 600) -> None:
    """The overlays ``[(name, rgb (H, W, 3) uint8)]`` side by side, each shrunk to ``panel_px``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(panels)
    fig, axes = plt.subplots(1, n, figsize=(4.0 * n, 4.4), squeeze=False)
    for ax, (name, rgb) in zip(axes[0], panels, strict=True):
        step = max(1, int(np.ceil(max(rgb.shape[:2]) / panel_px)))
        ax.imshow(rgb[::step, ::step], interpolation="antialiased")
        ax.set_title(name, fontsize=9)
        ax.set_axis_off()
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(str(path), dpi=110)
    plt.close(fig)


def predict_main(argv: list[str] | None = None) -> int:
    """``fluo segment predict``: read the images, segment them, write masks and overlays."""
    from fluo_segment.predict import FemurSegmenter, PredictorConfig, overlay

    args = predict_parser().parse_args(argv)
    folds = None if args.folds is None else tuple(
        f if f == "all" else int(f) for f in args.folds.split(",") if f
    )
    seg = FemurSegmenter(args.model_dir, PredictorConfig(
        folds=folds, checkpoint=args.checkpoint, device=args.device, threads=args.threads,
        use_mirroring=args.mirroring,
    ))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    times = []
    panels: list[tuple[str, np.ndarray]] = []
    for f in args.images:
        for name, image, sp in read_image_file(f):
            spacing = tuple(args.spacing_mm) if args.spacing_mm else sp
            if args.rotate:
                turned_sp = spacing if spacing is None or args.rotate % 2 == 0 else (spacing[1], spacing[0])
                mask = np.rot90(seg.predict(np.rot90(image, args.rotate), spacing_mm=turned_sp), -args.rotate)
            else:
                mask = seg.predict(image, spacing_mm=spacing)
            times.append(seg.last_ms)
            write_png(out / f"{name}_mask.png", mask.astype(np.uint8) * 255)
            ov = overlay(image, mask)
            write_png(out / f"{name}_overlay.png", ov)
            if args.figure:
                panels.append((name, ov))
            if str(f).lower().endswith((".nii", ".nii.gz")):
                import SimpleITK as sitk  # noqa: N813 (the library's usual alias)

                ref = sitk.ReadImage(str(f))
                m = sitk.GetImageFromArray(mask.astype(np.uint8).reshape(sitk.GetArrayFromImage(ref).shape))
                m.CopyInformation(ref)
                sitk.WriteImage(m, str(out / f"{name}_mask.nii.gz"), useCompression=True)
            print(f"{name}: {int(mask.sum())} femur pixels, {seg.last_ms:.0f} ms")
    if times:
        print(f"{len(times)} image(s), {np.mean(times):.0f} ms per image; outputs in {out}")
    if args.figure and panels:
        write_figure(args.figure, panels, title=f"femur masks (green) by {Path(args.model_dir).name}")
        print(f"figure: {args.figure}")
    return 0



# ---------------------------------------------------------------- dispatch
def _usage() -> str:
    return "\n".join(["usage: fluo segment {dataset,train,predict} ...", ""]
                     + [f"  {k:<8} {h}" for k, (_, _, h) in SUBCOMMANDS.items()])


def main(argv: list[str] | None = None) -> int:
    import importlib

    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__.strip() + "\n\n" + _usage())
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in SUBCOMMANDS:
        raise ValueError(f"unknown segment command {name!r}; choose one of {', '.join(SUBCOMMANDS)}")
    module, func, _ = SUBCOMMANDS[name]
    return int(getattr(importlib.import_module(module), func)(rest) or 0)


if __name__ == "__main__":
    sys.exit(main())
