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

Offline use (``fluo segment predict MODEL_DIR IMAGES... --out DIR``, in :mod:`fluo_segment.cli`, which
reads and writes the files) writes, per image, ``<stem>_mask.png`` (0/255), ``<stem>_overlay.png`` (mask in
green over the frame, as thesis figure 3.8) and, for NIfTI inputs, ``<stem>_mask.nii.gz`` on the input's
grid.
"""

from __future__ import annotations

import contextlib
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fluo_segment.env import DEFAULT_THREADS, configure_inprocess

__all__ = ["FemurSegmenter", "PredictorConfig", "find_model_folder", "overlay", "to_display"]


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
