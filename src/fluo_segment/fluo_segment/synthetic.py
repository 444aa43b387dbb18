"""Small synthetic femur-like frames for tests and benchmarks of the nnU-Net mechanics.

Not the phantom (``fluo phantom`` renders real geometry with truth): a shaft (a rotated bar) ending in
a condyle blob, over a soft-tissue band, with noise; optional skin-marker discs and a second
("contralateral") femur. Intensities follow the phantom's convention (``fluo_mocap_bringup.phantom.xray``):
air brightest, soft tissue mid-grey, bone darker, metal markers darkest. uint16, 12-bit range.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["SyntheticFrame", "synthetic_frame", "synthetic_frames"]


@dataclass(frozen=True)
class SyntheticFrame:
    """image (rows, cols) uint16; mask (rows, cols) bool of the target femur; knee_uv (column, row)."""

    image: np.ndarray
    mask: np.ndarray
    knee_uv: tuple[float, float]
    other_mask: np.ndarray | None = None


def _femur(shape: tuple[int, int], knee_uv, angle_rad: float, width: float, length: float) -> np.ndarray:
    rows, cols = shape
    v, u = np.mgrid[0:rows, 0:cols].astype(float)
    ku, kv = knee_uv
    # shaft axis pointing from the knee towards the hip (upwards in the image, tilted by angle)
    du, dv = np.sin(angle_rad), -np.cos(angle_rad)
    s = (u - ku) * du + (v - kv) * dv  # along the axis
    n = -(u - ku) * dv + (v - kv) * du  # across
    shaft = (s >= 0) & (s <= length) & (np.abs(n) <= width / 2)
    condyle = ((s - 0.1 * width) / (0.55 * width)) ** 2 + (n / (0.85 * width)) ** 2 <= 1.0
    return shaft | condyle


def synthetic_frame(
    size: int | tuple[int, int] = 128,
    *,
    seed: int = 0,
    markers: bool = False,
    contralateral: bool = False,
) -> SyntheticFrame:
    """One frame; ``seed`` decides pose, width, contrast and noise."""
    rng = np.random.default_rng(seed)
    shape = (size, size) if isinstance(size, int) else tuple(size)
    rows, cols = shape
    knee = (cols * rng.uniform(0.35, 0.65), rows * rng.uniform(0.6, 0.75))
    width = min(rows, cols) * rng.uniform(0.14, 0.2)
    angle = rng.uniform(-0.35, 0.35)
    mask = _femur(shape, knee, angle, width, rows)
    v, u = np.mgrid[0:rows, 0:cols].astype(float)
    tissue = np.abs((u - knee[0]) * np.cos(angle) + (v - knee[1]) * np.sin(angle)) <= width * 1.6
    img = np.full(shape, 600.0)
    img[tissue] += 500 * rng.uniform(0.8, 1.2)
    other = None
    if contralateral:
        k2 = (knee[0] + cols * rng.choice([-1, 1]) * rng.uniform(0.3, 0.4), knee[1] - rows * rng.uniform(0, 0.1))
        other = _femur(shape, k2, -angle + rng.uniform(-0.2, 0.2), width * 1.1, rows) & ~mask
        img[other] += 700 * rng.uniform(0.7, 1.0)
    img[mask] += 900 * rng.uniform(0.8, 1.2)
    if markers:
        for _ in range(2):
            mu = knee[0] + rng.uniform(-1.2, 1.2) * width
            mv = knee[1] + rng.uniform(-0.5, 0.8) * width
            disc = (u - mu) ** 2 + (v - mv) ** 2 <= (0.12 * width) ** 2 + 4
            img[disc] = 3900
    img = img + rng.normal(0, 40, shape)
    img = np.clip(4095.0 - img, 0, 4095).astype(np.uint16)  # attenuation -> transmitted (black bone)
    return SyntheticFrame(image=img, mask=mask, knee_uv=(float(knee[0]), float(knee[1])), other_mask=other)


def synthetic_frames(n: int, size: int | tuple[int, int] = 128, *, seed: int = 0, **kwargs) -> list[SyntheticFrame]:
    return [synthetic_frame(size, seed=seed * 1000 + i, **kwargs) for i in range(n)]
