"""The X-ray camera model: pinhole intrinsics from SID and pixel spacing, and the two camera frames.

Conventions
-----------
* Frames. ``cam`` is the thesis camera frame (section 2.2.1): origin at the X-ray source, x in-plane
  horizontal (image columns increasing), y along the beam from source to detector, z in-plane vertical
  (image rows *decreasing*, i.e. up), right-handed. ``cam_cv`` is OpenCV's camera frame: x along
  columns, y along rows (down), z along the beam. ``p_cam = R_CAM_FROM_CV @ p_cam_cv`` with
  ``(x, y, z)_cam = (x_cv, z_cv, -y_cv)``; this is the only place that flip is written.
* Intrinsics (thesis 2.1.3): ``f = SID / pixel_spacing`` in pixels, square pixels, principal point at
  the image centre ``((W - 1) / 2, (H - 1) / 2)`` (pixel centres at integer coordinates, as OpenCV).
* Pixel coordinates are ``(u, v)`` = (column, row), zero-based, in detector pixels of the image as
  stored (after any downscale the caller applied).
* The detector plane is perpendicular to the beam at distance SID from the source.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from fluo_common.transforms import RigidTransform

__all__ = [
    "R_CAM_FROM_CV",
    "Intrinsics",
    "T_cam_cv_from_cam",
    "T_cam_from_cam_cv",
    "project_points",
]

#: Rotation taking OpenCV camera coordinates to thesis camera coordinates.
R_CAM_FROM_CV = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


def T_cam_from_cam_cv() -> RigidTransform:
    """Thesis camera frame from OpenCV camera frame (same origin, axes permuted)."""
    return RigidTransform(R_CAM_FROM_CV, np.zeros(3), "cam", "cam_cv")


def T_cam_cv_from_cam() -> RigidTransform:
    return T_cam_from_cam_cv().inverse()


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of a flat-panel X-ray system (no distortion, thesis 2.1.3).

    Attributes
    ----------
    fx_px, fy_px : float
        Focal lengths in pixels.
    cx_px, cy_px : float
        Principal point (column, row) in pixels.
    width_px, height_px : int
        Image size (columns, rows).
    """

    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    width_px: int
    height_px: int

    def __post_init__(self) -> None:
        for name in ("fx_px", "fy_px"):
            v = getattr(self, name)
            if not np.isfinite(v) or v <= 0:
                raise ValueError(f"{name} must be positive and finite, got {v}")
        for name in ("width_px", "height_px"):
            v = getattr(self, name)
            if int(v) != v or v <= 0:
                raise ValueError(f"{name} must be a positive integer, got {v}")

    @classmethod
    def from_sid(
        cls,
        *,
        sid_mm: float,
        pixel_spacing_mm: float | tuple[float, float],
        width_px: int,
        height_px: int,
        principal_point_px: tuple[float, float] | None = None,
    ) -> Intrinsics:
        """``f = SID / spacing`` (thesis 2.1.3).

        Parameters
        ----------
        sid_mm : float
            Source-to-image distance in mm. There is no default: an unknown SID is an error.
        pixel_spacing_mm : float or (row, column) pair
            Detector pixel spacing in mm (DICOM ImagerPixelSpacing order: row spacing first).
        width_px, height_px : int
            Image size.
        principal_point_px : (cx, cy), optional
            Defaults to the image centre.
        """
        if sid_mm is None or not np.isfinite(sid_mm) or sid_mm <= 0:
            raise ValueError(f"sid_mm must be a positive number of mm, got {sid_mm!r}")
        sp = np.broadcast_to(np.asarray(pixel_spacing_mm, float), (2,))
        if np.any(~np.isfinite(sp)) or np.any(sp <= 0):
            raise ValueError(f"pixel_spacing_mm must be positive, got {pixel_spacing_mm!r}")
        row_sp, col_sp = float(sp[0]), float(sp[1])
        if principal_point_px is None:
            principal_point_px = ((width_px - 1) / 2.0, (height_px - 1) / 2.0)
        return cls(
            sid_mm / col_sp, sid_mm / row_sp, float(principal_point_px[0]), float(principal_point_px[1]),
            int(width_px), int(height_px),
        )

    @classmethod
    def from_K(cls, K: np.ndarray, *, width_px: int, height_px: int) -> Intrinsics:
        K = np.asarray(K, dtype=float)
        if K.shape != (3, 3):
            raise ValueError(f"K must have shape (3, 3), got {K.shape}")
        if abs(K[0, 1]) > 1e-9 or np.any(np.abs(K[2] - [0, 0, 1]) > 1e-9) or abs(K[1, 0]) > 1e-9:
            raise ValueError("K must be upper triangular with zero skew and last row [0, 0, 1]")
        return cls(K[0, 0], K[1, 1], K[0, 2], K[1, 2], int(width_px), int(height_px))

    @property
    def K(self) -> np.ndarray:
        """3x3 intrinsic matrix."""
        return np.array([[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px], [0.0, 0.0, 1.0]])

    def with_sid(self, *, sid_mm: float, pixel_spacing_mm: float | tuple[float, float]) -> Intrinsics:
        """Same detector and principal point, focal length for a new SID (thesis 2.1.4)."""
        new = Intrinsics.from_sid(
            sid_mm=sid_mm, pixel_spacing_mm=pixel_spacing_mm, width_px=self.width_px,
            height_px=self.height_px, principal_point_px=(self.cx_px, self.cy_px),
        )
        return new

    def scaled(self, factor: float) -> Intrinsics:
        """Intrinsics of the image resized by ``factor`` (pixel centres kept consistent)."""
        w = round(self.width_px * factor)
        h = round(self.height_px * factor)
        sx, sy = w / self.width_px, h / self.height_px
        return replace(
            self, fx_px=self.fx_px * sx, fy_px=self.fy_px * sy,
            cx_px=(self.cx_px + 0.5) * sx - 0.5, cy_px=(self.cy_px + 0.5) * sy - 0.5,
            width_px=w, height_px=h,
        )


def project_points(
    points_mm: np.ndarray, intrinsics: Intrinsics, T_cam_from_world: RigidTransform
) -> np.ndarray:
    """Project 3D points into the image.

    Parameters
    ----------
    points_mm : ndarray, shape (N, 3)
        Points in ``T_cam_from_world.from_frame`` (for example ``mocap``), mm.
    intrinsics : Intrinsics
    T_cam_from_world : RigidTransform
        Must have ``to_frame == "cam"`` (thesis frame) or ``"cam_cv"`` (OpenCV frame).

    Returns
    -------
    ndarray, shape (N, 2)
        ``(u, v)`` pixel coordinates; NaN for points at or behind the source.

    Notes
    -----
    ``[u, v, 1]^T ~ K (R p + t)`` in the OpenCV frame (thesis 2.1.3).
    """
    if T_cam_from_world.to_frame == "cam":
        T = T_cam_cv_from_cam() @ T_cam_from_world
    elif T_cam_from_world.to_frame == "cam_cv":
        T = T_cam_from_world
    else:
        raise ValueError(f"projection needs a transform into 'cam' or 'cam_cv', got {T_cam_from_world.name}")
    p = T.apply(np.asarray(points_mm, float).reshape(-1, 3))
    z = p[:, 2]
    out = np.full((p.shape[0], 2), np.nan)
    ok = z > 1e-9
    out[ok, 0] = intrinsics.fx_px * p[ok, 0] / z[ok] + intrinsics.cx_px
    out[ok, 1] = intrinsics.fy_px * p[ok, 1] / z[ok] + intrinsics.cy_px
    return out
