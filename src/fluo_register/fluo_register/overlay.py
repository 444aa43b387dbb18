"""Registered outlines drawn on the frame: ``/register/overlay`` (mono8) and overlay PNGs (RGB)."""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from fluo_common.camera import Intrinsics
from fluo_common.transforms import RigidTransform
from fluo_register.render import RenderModel, render

__all__ = ["display_mono8", "outline", "overlay_mono8", "overlay_rgb", "silhouette_mask"]


def silhouette_mask(model: RenderModel, T_cam_from_bone: RigidTransform, intrinsics: Intrinsics, *,
                    threshold: float = 0.5) -> np.ndarray:
    """Binary silhouette of the model at a pose, shape (H, W) of the intrinsics (soft silhouette
    >= ``threshold``; all False when the bone is outside the image)."""
    r = render(model, T_cam_from_bone, intrinsics)
    if r is None:
        return np.zeros((intrinsics.height_px, intrinsics.width_px), dtype=bool)
    return r.full(r.silhouette()) >= threshold


def outline(mask: np.ndarray, *, width_px: int = 1) -> np.ndarray:
    """Boundary pixels of a binary mask (inner boundary, ``width_px`` thick), shape of ``mask``."""
    m = np.asarray(mask, dtype=bool)
    return m & ~ndimage.binary_erosion(m, iterations=max(int(width_px), 1))


def display_mono8(image: np.ndarray) -> np.ndarray:
    """The frame as 8-bit grey for display: 0.5 and 99.5 percentiles of the non-zero pixels to 0..220
    (220, not 255, so a white outline stands out)."""
    img = np.asarray(image, dtype=np.float64)
    vals = img[img > 0] if np.any(img > 0) else img.ravel()
    lo, hi = np.percentile(vals, [0.5, 99.5]) if vals.size else (0.0, 1.0)
    return (np.clip((img - lo) / max(hi - lo, 1e-9), 0, 1) * 220).astype(np.uint8)


def overlay_mono8(image: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """The frame (8-bit grey) with the outline of ``mask`` in white (255), shape (H, W) uint8."""
    out = display_mono8(image)
    out[outline(mask)] = 255
    return out


def overlay_rgb(image: np.ndarray, outlines: list[tuple[np.ndarray, tuple[int, int, int]]]) -> np.ndarray:
    """The frame with the outline of each ``(mask, (r, g, b))`` drawn in its colour, shape (H, W, 3)."""
    grey = display_mono8(image)
    out = np.repeat(grey[:, :, None], 3, axis=2)
    for mask, colour in outlines:
        out[outline(mask, width_px=max(1, round(min(grey.shape) / 400)))] = colour
    return out
