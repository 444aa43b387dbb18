"""Helpers shared by the tests/register files."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fluo_common.io.volume import Volume


def femur_like_volume() -> Volume:
    """A shaft (cylinder, 12 mm radius) ending in an asymmetric condyle block, cut at the top: enough
    shape to fix every DoF, 0.8 mm voxels."""
    s = 0.8
    n = (70, 60, 180)
    i, j, k = np.meshgrid(*(np.arange(m) for m in n), indexing="ij")
    x, y, z = ((i - (n[0] - 1) / 2) * s, (j - (n[1] - 1) / 2) * s, (k - (n[2] - 1) / 2) * s)
    shaft = (x**2 + (y - 3) ** 2 <= 12.0**2) & (z > -40)
    condyle_l = ((x - 12) ** 2 / 14**2 + y**2 / 20**2 + (z + 50) ** 2 / 18**2) <= 1
    condyle_m = ((x + 10) ** 2 / 12**2 + (y + 4) ** 2 / 18**2 + (z + 56) ** 2 / 16**2) <= 1
    data = (shaft | condyle_l | condyle_m).astype(np.float32)
    return Volume(path=Path("synthetic-femur"), data=data, spacing_mm=np.array([s, s, s]), affine_ras=np.eye(4))
