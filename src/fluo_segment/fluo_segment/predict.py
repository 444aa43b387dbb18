"""Femur masks from a trained nnU-Net v2 model: the predictor loads once, then segments frame after frame.

:class:`FemurSegmenter` wraps nnU-Net's own ``nnUNetPredictor`` (``initialize_from_trained_model_folder``
once, ``predict_single_npy_array`` per frame), so preprocessing (z-score normalisation, resampling to the
model's spacing), sliding-window inference and resampling back are nnU-Net's. Test-time mirroring is
off by default (four times faster on CPU for a 2-D model; the thesis used no ensembling either).

For a single model (one fold) the predictor skips two per-frame costs of nnU-Net's
``predict_logits_from_preprocessed_data``, which is written for ensembles: it copies every fold's
weights into the network before each prediction (about 100 ms a frame on 2 CPU cores), and it caps
torch at ``nnUNet_def_n_proc`` threads (1 here, to keep training's workers few) while it predicts.
The single model's weights are loaded once and the network runs on the configured threads; the
sliding window and everything around it stay nnU-Net's. The masks are the same (tested).

Offline use (``fluo segment predict MODEL_DIR IMAGES... --out DIR``) writes, per image, ``<stem>_mask.png``
(0/255), ``<stem>_overlay.png`` (mask in green over the frame, as thesis figure 3.8) and, for NIfTI
inputs, ``<stem>_mask.nii.gz`` on the input's grid.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fluo_segment.env import DEFAULT_THREADS, configure_inprocess

__all__ = ["FemurSegmenter", "PredictorConfig", "find_model_folder", "main", "overlay", "read_image_file"]


def find_model_folder(path: str | Path) -> Path:
    """The nnU-Net model folder (``<Trainer>__<Plans>__<config>`` with ``plans.json``) at or under ``path``.

    ``path`` may be the model folder itself, or a results dataset folder holding exactly one model.
    """
    p = Path(path)
    if (p / "plans.json").is_file() and (p / "dataset.json").is_file():
        return p
    if p.is_dir():
        subs = sorted(d for d in p.iterdir() if (d / "plans.json").is_file())
        if len(subs) == 1:
            return subs[0]
        if len(subs) > 1:
            raise ValueError(f"{p} holds several nnU-Net models ({', '.join(d.name for d in subs)}); name one")
    raise ValueError(f"{p}: not an nnU-Net model folder (no plans.json and dataset.json)")


@dataclass(frozen=True)
class PredictorConfig:
    """Settings of :class:`FemurSegmenter`.

    Attributes
    ----------
    folds : tuple of int/str, or None
        Folds to use (an ensemble if several); None = every fold with the checkpoint.
    checkpoint : str
        ``checkpoint_final.pth`` or ``checkpoint_best.pth``.
    device : {"cpu", "cuda"}
    threads : int
        Torch threads on CPU.
    use_mirroring : bool
        nnU-Net test-time mirroring (slower, marginally smoother).
    tile_step_size : float
        Sliding-window step as a fraction of the patch (nnU-Net default 0.5).
    """

    folds: tuple[int | str, ...] | None = None
    checkpoint: str = "checkpoint_final.pth"
    device: str = "cpu"
    threads: int = DEFAULT_THREADS
    use_mirroring: bool = False
    tile_step_size: float = 0.5

    def __post_init__(self) -> None:
        if self.device not in ("cpu", "cuda"):
            raise ValueError(f"device must be 'cpu' or 'cuda', got {self.device!r}")
        if not 0 < self.tile_step_size <= 1:
            raise ValueError(f"tile_step_size must be in (0, 1], got {self.tile_step_size}")


class FemurSegmenter:
    """A trained nnU-Net femur model, loaded once.

    Parameters
    ----------
    model_dir : path
        nnU-Net model folder (see :func:`find_model_folder`).
    config : PredictorConfig
    """

    def __init__(self, model_dir: str | Path, config: PredictorConfig | None = None):
        import torch

        self.config = config or PredictorConfig()
        self.model_dir = find_model_folder(model_dir)
        configure_inprocess(device=self.config.device, threads=self.config.threads)
        from nnunetv2.inference.predict_from_raw_data import nnUNetPredictor

        t0 = time.perf_counter()
        # nnU-Net prints its set-up (fold detection, trainer search) to stdout: keep stdout for our
        # results (``--json``) and send that chatter to stderr
        with contextlib.redirect_stdout(sys.stderr):
            self._load(nnUNetPredictor, torch)
        self.load_s = time.perf_counter() - t0
        spacing = self._predictor.configuration_manager.spacing  # (row, col) for 2-D
        self.model_spacing_mm: tuple[float, float] = (float(spacing[-2]), float(spacing[-1]))
        self.last_ms = float("nan")

    def _load(self, nnUNetPredictor, torch) -> None:
        self._predictor = _single_model_predictor_class(nnUNetPredictor, torch)(
            tile_step_size=self.config.tile_step_size, use_gaussian=True,
            use_mirroring=self.config.use_mirroring, perform_everything_on_device=self.config.device == "cuda",
            device=torch.device(self.config.device), verbose=False, verbose_preprocessing=False,
            allow_tqdm=False,
        )
        folds = None if self.config.folds is None else tuple(self.config.folds)
        self._predictor.initialize_from_trained_model_folder(
            str(self.model_dir), use_folds=folds, checkpoint_name=self.config.checkpoint
        )

    def predict(self, image: np.ndarray, *, spacing_mm: tuple[float, float] | None = None) -> np.ndarray:
        """Femur mask of one frame.

        Parameters
        ----------
        image : ndarray, shape (rows, cols)
            Any numeric dtype, values as stored (nnU-Net normalises each image itself).
        spacing_mm : (row, col), optional
            Pixel size of ``image``; nnU-Net resamples to the model's spacing and back. Default: the
            model's own spacing (no resampling), right for frames of the same detector set-up.

        Returns
        -------
        ndarray of bool, shape (rows, cols)
        """
        a = np.asarray(image)
        if a.ndim != 2:
            raise ValueError(f"image must be 2-D (rows, cols), got shape {a.shape}")
        sp = self.model_spacing_mm if spacing_mm is None else tuple(float(v) for v in spacing_mm)
        t0 = time.perf_counter()
        seg = self._predictor.predict_single_npy_array(
            a.astype(np.float32)[None, None], {"spacing": [999.0, sp[0], sp[1]]}, None, None, False
        )
        self.last_ms = (time.perf_counter() - t0) * 1000.0
        return np.asarray(seg)[0] > 0


def _single_model_predictor_class(nnUNetPredictor, torch):
    """nnU-Net's predictor whose single model keeps its weights and threads between frames (module docstring)."""

    class _SingleModelPredictor(nnUNetPredictor):
        _weights_in_network = None  # the parameter dict last copied into the network

        def predict_logits_from_preprocessed_data(self, data):
            if len(self.list_of_parameters) != 1:  # an ensemble: nnU-Net's own loop over the folds
                return super().predict_logits_from_preprocessed_data(data)
            with torch.inference_mode():
                params = self.list_of_parameters[0]
                if self._weights_in_network is not params:
                    getattr(self.network, "_orig_mod", self.network).load_state_dict(params)
                    self._weights_in_network = params
                return self.predict_sliding_window_return_logits(data).to("cpu")

    return _SingleModelPredictor


# ---------------------------------------------------------------- display
def to_display(image: np.ndarray, *, low_pct: float = 0.5, high_pct: float = 99.5) -> np.ndarray:
    """uint8 grey image for display (percentile window; the data themselves are never changed)."""
    a = np.asarray(image, dtype=np.float64)
    lo, hi = np.percentile(a, [low_pct, high_pct])
    if hi <= lo:
        hi = lo + 1.0
    return (np.clip((a - lo) / (hi - lo), 0, 1) * 255).astype(np.uint8)


def overlay(
    image: np.ndarray,
    mask: np.ndarray,
    *,
    truth: np.ndarray | None = None,
    color=(0, 255, 0),
    truth_color=(255, 0, 255),
    alpha: float = 0.35,
    points_uv: np.ndarray | None = None,
) -> np.ndarray:
    """RGB uint8 overlay: ``mask`` filled in ``color`` with its outline, ``truth`` outline optional.

    ``points_uv`` (N, 2) (column, row) are drawn as small yellow crosses (e.g. the projected knee).
    """
    import cv2

    g = to_display(image)
    rgb = np.repeat(g[..., None], 3, axis=2).astype(np.float64)
    m = np.asarray(mask, dtype=bool)
    col = np.asarray(color, dtype=np.float64)
    rgb[m] = (1 - alpha) * rgb[m] + alpha * col
    out = np.clip(rgb, 0, 255).astype(np.uint8)
    thick = max(1, round(max(out.shape[:2]) / 400))
    cs, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(out, cs, -1, tuple(int(c) for c in color), thick)
    if truth is not None:
        cs, _ = cv2.findContours(np.asarray(truth, dtype=np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(out, cs, -1, tuple(int(c) for c in truth_color), thick)
    if points_uv is not None:
        for u, v in np.asarray(points_uv, float).reshape(-1, 2):
            if np.all(np.isfinite([u, v])):
                cv2.drawMarker(out, (round(u), round(v)), (255, 255, 0), cv2.MARKER_CROSS,
                               max(6, 6 * thick), thick)
    return out


def write_png(path: str | Path, rgb_or_grey: np.ndarray) -> None:
    import cv2

    a = np.asarray(rgb_or_grey)
    if a.ndim == 3:
        a = a[..., ::-1]  # OpenCV writes BGR
    if not cv2.imwrite(str(path), np.ascontiguousarray(a)):
        raise OSError(f"{path}: could not write PNG")


# ---------------------------------------------------------------- files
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


def build_parser(prog: str = "fluo segment predict") -> argparse.ArgumentParser:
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


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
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


if __name__ == "__main__":
    sys.exit(main())
