"""CLASSICAL BASELINE (not nnU-Net): top-hat threshold + morphology femur segmentation, for comparison only.

What a lab could do without a trained network. A global threshold fails on fluoroscopy (thick soft
tissue is as dark as thin bone), so the baseline thresholds *local* contrast: the morphological
black top-hat (grey closing minus image, with a window wider than the femur) picks out structures
darker than their surroundings and narrower than the window (bone in the "black bone" display; the
white top-hat for "white bone" displays, polarity detected from the image border, which is air or soft
tissue). Otsu's threshold on that response, opening, hole filling, and one connected component: the
one at the projected knee when known (:mod:`fluo_segment.isolate`), else the largest. It cannot tell
the femur from the tibia or patella where they touch, nor skin markers from bone: that is the point
of the comparison.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from fluo_segment.isolate import IsolationConfig, isolate_target

__all__ = ["BaselineConfig", "classical_baseline_segment"]


@dataclass(frozen=True)
class BaselineConfig:
    """Attributes
    ----------
    window_frac : float
        Top-hat window side as a fraction of the image's larger side (default 0.2, wider than the
        condyles in a knee-centred field).
    smooth_px : float
        Gaussian sigma before the top-hat.
    open_px : int
        Opening square side.
    """

    window_frac: float = 0.2
    smooth_px: float = 1.0
    open_px: int = 3


def classical_baseline_segment(
    image: np.ndarray,
    *,
    knee_uv: np.ndarray | None = None,
    thigh_uv: np.ndarray | None = None,
    config: BaselineConfig | None = None,
) -> np.ndarray:
    """CLASSICAL BASELINE femur mask of one frame (bool, same shape as ``image``).

    Notes
    -----
    Response ``r = closing_w(I) - I`` (black top-hat, window ``w``) or ``I - opening_w(I)`` (white
    top-hat); foreground ``r > otsu(r)`` (Otsu 1979); then opening, hole filling, component selection.
    """
    from skimage.filters import threshold_otsu

    cfg = config or BaselineConfig()
    a = np.asarray(image, dtype=np.float64)
    if a.ndim != 2:
        raise ValueError(f"image must be 2-D, got shape {a.shape}")
    if np.ptp(a) == 0:
        return np.zeros(a.shape, bool)
    s = ndimage.gaussian_filter(a, cfg.smooth_px)
    k = 2 * max(1, round(cfg.window_frac * max(a.shape) / 2)) + 1
    border = np.concatenate([s[0], s[-1], s[:, 0], s[:, -1]])
    black_bone = np.median(border) > np.median(s)  # air / soft tissue at the border brighter than the rest
    resp = ndimage.grey_closing(s, size=(k, k)) - s if black_bone else s - ndimage.grey_opening(s, size=(k, k))
    if np.ptp(resp) == 0:
        return np.zeros(a.shape, bool)
    bone = resp > threshold_otsu(resp)
    bone = ndimage.binary_opening(bone, np.ones((cfg.open_px, cfg.open_px), bool))
    bone = ndimage.binary_fill_holes(bone)
    if not bone.any():
        return bone
    if knee_uv is not None:
        res = isolate_target(bone, knee_uv, thigh_uv=thigh_uv, config=IsolationConfig(max_distance_frac=0.2))
        return res.mask
    labels, n = ndimage.label(bone)
    sizes = ndimage.sum(bone, labels, index=np.arange(1, n + 1))
    return labels == int(np.argmax(sizes)) + 1
