"""Small synthetic scenes for tests and examples: a camera, a box of markers, rendered bead images.

Not the phantom (``fluo phantom`` renders physically); these are quick, exact and seeded, for unit
tests of the calibration cores.
"""

from __future__ import annotations

import numpy as np

from fluo_common.camera import Intrinsics, project_points
from fluo_common.constants import BEAD_DIAMETER_MM
from fluo_common.transforms import RigidTransform, matrix_from_euler_zyx

__all__ = ["box_markers", "camera", "render_beads", "tube_cluster"]


def camera(*, sid_mm: float = 1300.0, spacing_mm: float = 0.3, width_px: int = 1280, height_px: int = 1280,
           source_mocap_mm=(50.0, -800.0, 950.0),
           euler_zyx_rad=(0.05, -0.03, 0.02)) -> tuple[Intrinsics, RigidTransform]:
    """(intrinsics, T_cam_from_mocap): the beam roughly along MoCap +y, image up roughly MoCap +z."""
    intr = Intrinsics.from_sid(sid_mm=sid_mm, pixel_spacing_mm=spacing_mm, width_px=width_px, height_px=height_px)
    T_mocap_from_cam = RigidTransform(matrix_from_euler_zyx(*euler_zyx_rad), source_mocap_mm, "mocap", "cam")
    return intr, T_mocap_from_cam.inverse()


def box_markers(T_cam_from_mocap: RigidTransform, *, depth_mm: float = 300.0, half_width_mm: float = 80.0,
                n: int = 12, distance_mm: float = 800.0, seed: int = 0) -> dict[str, np.ndarray]:
    """``n`` markers (``BOX01``...) spread in a box centred ``distance_mm`` along the beam, spanning
    ``depth_mm`` along it; positions in the MoCap frame."""
    rng = np.random.default_rng(seed)
    T_mocap_from_cam = T_cam_from_mocap.inverse()
    # in-plane positions on a jittered grid (no two beads overlap in the image, as on a real box),
    # depths spread evenly over the box depth in random order
    cols = int(np.ceil(np.sqrt(n)))
    rows = int(np.ceil(n / cols))
    gx, gz = np.meshgrid(np.linspace(-1, 1, cols), np.linspace(-1, 1, rows))
    cell = 2.0 / max(cols - 1, 1)
    xz = np.column_stack([gx.ravel(), gz.ravel()])[:n] + rng.uniform(-0.2, 0.2, (n, 2)) * cell
    local = np.column_stack([xz[:, 0] * half_width_mm,
                             np.linspace(-depth_mm / 2, depth_mm / 2, n)[rng.permutation(n)] + distance_mm,
                             xz[:, 1] * half_width_mm])
    pts = T_mocap_from_cam.apply(local)
    return {f"BOX{i + 1:02d}": pts[i] for i in range(n)}


def tube_cluster(T_cam_from_mocap: RigidTransform) -> dict[str, np.ndarray]:
    """Four tube markers rigid with the source (``XR_TUBE1..4``), MoCap frame."""
    local = np.array([[-140.0, -60.0, 170.0], [150.0, -40.0, 150.0], [110.0, -90.0, -140.0], [-95.0, -30.0, -185.0]])
    pts = T_cam_from_mocap.inverse().apply(local)
    return {f"XR_TUBE{i + 1}": pts[i] for i in range(4)}


def render_beads(points_mm: np.ndarray, intrinsics: Intrinsics, T_cam_from_mocap: RigidTransform, *,
                 bead_diameter_mm: float = BEAD_DIAMETER_MM, seed: int = 0, background: float = 3000.0,
                 contrast: float = -1500.0, noise: float = 20.0) -> np.ndarray:
    """uint16 image of spherical beads (dark, path-length profile) on a smooth background with noise."""
    rng = np.random.default_rng(seed)
    W, H = intrinsics.width_px, intrinsics.height_px
    yy, xx = np.mgrid[0:H, 0:W]
    img = np.full((H, W), background) + 250.0 * np.sin(xx / 170.0) * np.cos(yy / 230.0)
    P = np.asarray(points_mm, float).reshape(-1, 3)
    uv = project_points(P, intrinsics, T_cam_from_mocap)
    depth = T_cam_from_mocap.apply(P)[:, 1]
    for (u, v), d in zip(uv, depth, strict=True):
        if not np.all(np.isfinite([u, v])):
            continue
        r = 0.5 * bead_diameter_mm * intrinsics.fx_px / d
        r0, r1 = max(int(v - r - 3), 0), min(int(v + r + 4), H)
        c0, c1 = max(int(u - r - 3), 0), min(int(u + r + 4), W)
        if r0 >= r1 or c0 >= c1:
            continue
        # 4x4 supersampled path length through the sphere
        acc = np.zeros((r1 - r0, c1 - c0))
        for dy in (-0.375, -0.125, 0.125, 0.375):
            for dx in (-0.375, -0.125, 0.125, 0.375):
                q = np.hypot(xx[r0:r1, c0:c1] + dx - u, yy[r0:r1, c0:c1] + dy - v) / r
                acc += np.sqrt(np.clip(1.0 - q**2, 0.0, None))
        img[r0:r1, c0:c1] += contrast * acc / 16.0
    img += rng.normal(0.0, noise, img.shape)
    return np.clip(img, 0, 4095).astype(np.uint16)
