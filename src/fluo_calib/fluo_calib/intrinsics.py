"""Intrinsics of the X-ray camera: nominal ones from SID and pixel spacing, and the effective focal
length (the true SID) estimated from a calibration box with depth (thesis 2.1.3, 4.1).

Conventions follow :mod:`fluo_common.camera`: ``f = SID / spacing`` in pixels, principal point at
the image centre unless given, no distortion (flat panel).

Why estimate the focal length: the nominal SID is what the system reports; the thesis (4.1) names
real-world deviations from it as a likely source of its projection errors. With a pinhole camera,
a relative focal error ``df/f`` scales the depth of everything seen by the same fraction (an object at
``y = 1000 mm`` with 3 % focal error is placed 30 mm off), which fits the 30-40 mm out-of-plane offset
the thesis reports. A box whose markers span a good fraction of the source distance in depth lets
the focal length and the camera distance be told apart; a shallow box does not, and the estimate is
then refused (its standard error is reported).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from fluo_common.camera import Intrinsics, T_cam_from_cam_cv
from fluo_common.transforms import RigidTransform

__all__ = [
    "FocalEstimate",
    "estimate_focal_length",
    "intrinsics_for_sid",
    "intrinsics_from_fluoro",
    "intrinsics_from_session",
    "updated_sid_mm",
]


def intrinsics_from_session(session, *, width_px: int, height_px: int) -> Intrinsics:
    """Nominal intrinsics from a :class:`fluo_common.session.Session` (its ``sid_mm`` and
    ``pixel_spacing_mm``) for an image of ``width_px`` x ``height_px``."""
    return Intrinsics.from_sid(
        sid_mm=session.sid_mm, pixel_spacing_mm=session.pixel_spacing_mm, width_px=width_px, height_px=height_px
    )


def intrinsics_from_fluoro(series, *, sid_mm: float | None = None,
                           pixel_spacing_mm: float | tuple[float, float] | None = None) -> Intrinsics:
    """Nominal intrinsics from DICOM tags of a ``FluoroSeries`` (``sid_mm``, ``pixel_spacing_mm``,
    ``rows``, ``columns``); explicit arguments win over tags.

    Raises
    ------
    ValueError
        When the SID or the pixel spacing is known from neither (it is never guessed).
    """
    sid = sid_mm if sid_mm is not None else getattr(series, "sid_mm", None)
    sp = pixel_spacing_mm if pixel_spacing_mm is not None else getattr(series, "pixel_spacing_mm", None)
    if sid is None:
        raise ValueError("unknown SID: the DICOM has no DistanceSourceToDetector and none was given (sid_mm)")
    if sp is None:
        raise ValueError("unknown pixel spacing: the DICOM has no ImagerPixelSpacing and none was given")
    return Intrinsics.from_sid(sid_mm=float(sid), pixel_spacing_mm=sp, width_px=int(series.columns),
                               height_px=int(series.rows))


def updated_sid_mm(nominal_sid_mm: float, *, calib_nominal_sid_mm: float, calib_true_sid_mm: float,
                   model: str = "ratio") -> float:
    """The true SID of a trial, from its nominal SID and the calibration's nominal/true pair.

    ``model="ratio"`` (default) assumes the effective focal length is off by a constant factor: the
    usual cause is a pixel spacing that does not hold in the detector plane (``f = SID / spacing``,
    so a spacing error is a ratio error at every SID) or a scaled SID readout. ``model="offset"``
    assumes the reported SID is off by a constant distance (focal spot or sensor plane not where the
    readout assumes). One calibration at one SID cannot tell them apart; they differ by
    ``e * dSID`` (3 % of a 100 mm SID change = 3 mm, 0.2 % of f). Thesis 2.1.4 only recomputes ``f``
    from the new nominal SID; both models reduce to that when the calibration found no error.
    """
    if model == "offset":
        return float(nominal_sid_mm + (calib_true_sid_mm - calib_nominal_sid_mm))
    if model == "ratio":
        return float(nominal_sid_mm * calib_true_sid_mm / calib_nominal_sid_mm)
    raise ValueError(f"SID correction model must be 'offset' or 'ratio', got {model!r}")


def intrinsics_for_sid(base: Intrinsics, *, sid_mm: float, pixel_spacing_mm) -> Intrinsics:
    """``base`` with the focal length of ``sid_mm`` (principal point kept, thesis 2.1.4)."""
    return base.with_sid(sid_mm=sid_mm, pixel_spacing_mm=pixel_spacing_mm)


@dataclass(frozen=True)
class FocalEstimate:
    """Effective focal length estimated jointly with the pose from one box view.

    Attributes
    ----------
    ok : bool
        False when the box lacks the depth to tell focal length from distance (``reason`` says so).
    f_px : float
        Estimated focal length (square pixels), NaN when not ok.
    f_std_px : float
        Its standard error from the Gauss-Newton covariance scaled by the residual variance.
    f_nominal_px : float
    relative_error : float
        ``f_nominal / f - 1`` (positive: the nominal SID is too long).
    T_cam_from_mocap : RigidTransform or None
        The pose refined together with ``f``.
    rms_px : float
    reason : str
    """

    ok: bool
    f_px: float
    f_std_px: float
    f_nominal_px: float
    relative_error: float
    T_cam_from_mocap: RigidTransform | None
    rms_px: float
    reason: str = ""

    def sid_mm(self, pixel_spacing_mm: float) -> float:
        """The SID this focal length implies for a square pixel spacing (column spacing)."""
        return float(self.f_px * pixel_spacing_mm)


def _project_cv(params: np.ndarray, pts: np.ndarray, cx: float, cy: float, aspect: float) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    R = Rotation.from_rotvec(params[:3]).as_matrix()
    p = pts @ R.T + params[3:6]
    f = np.exp(params[6])
    u = f * p[:, 0] / p[:, 2] + cx
    v = f * aspect * p[:, 1] / p[:, 2] + cy
    return np.column_stack([u, v])


def estimate_focal_length(
    points_mocap_mm: np.ndarray,
    points_px: np.ndarray,
    intrinsics: Intrinsics,
    T_cam_from_mocap: RigidTransform,
    *,
    max_relative_std: float = 0.003,
    noise_floor_px: float = 0.3,
) -> FocalEstimate:
    """Estimate the effective focal length from one view of a box with depth.

    Parameters
    ----------
    points_mocap_mm : ndarray, shape (N, 3)
        Box markers in the MoCap frame.
    points_px : ndarray, shape (N, 2)
        Their image positions ``(u, v)``.
    intrinsics : Intrinsics
        Nominal intrinsics: principal point and pixel aspect stay fixed, ``fx`` is the start value.
    T_cam_from_mocap : RigidTransform
        Start pose (a PnP result with the nominal intrinsics).
    max_relative_std : float
        Refuse when the standard error of ``f`` exceeds this fraction of ``f`` (default 0.3 %).
    noise_floor_px : float
        Smallest image noise assumed when scaling the covariance, so that a near-perfect fit of a
        shallow box is not mistaken for a well-determined focal length.

    Returns
    -------
    FocalEstimate

    Notes
    -----
    Minimises ``sum |p_i - pi(K(f) (R P_i + t))|^2`` over ``(rvec, t, log f)`` with
    Levenberg-Marquardt. ``f`` and the camera distance are separable only through perspective
    (markers at different depths magnify differently), so the covariance
    ``s^2 (J^T J)^{-1}`` is a direct measure of whether the box is deep enough.
    """
    P = np.asarray(points_mocap_mm, float).reshape(-1, 3)
    p = np.asarray(points_px, float).reshape(-1, 2)
    n = P.shape[0]
    f0 = float(intrinsics.fx_px)
    nan = float("nan")
    if n < 6:
        return FocalEstimate(False, nan, nan, f0, nan, None, nan,
                             f"need at least 6 correspondences to estimate the focal length, got {n}")
    T_cv = T_cam_from_cam_cv().inverse() @ T_cam_from_mocap
    x0 = np.concatenate([T_cv.as_rotvec(), T_cv.t_mm, [np.log(f0)]])
    aspect = intrinsics.fy_px / intrinsics.fx_px

    def resid(x):
        return (_project_cv(x, P, intrinsics.cx_px, intrinsics.cy_px, aspect) - p).ravel()

    sol = least_squares(resid, x0, method="lm", x_scale="jac")
    r = sol.fun
    dof = max(2 * n - 7, 1)
    s2 = float(r @ r) / dof
    J = sol.jac
    try:
        cov = np.linalg.inv(J.T @ J) * max(s2, noise_floor_px**2)
        std_logf = float(np.sqrt(max(cov[6, 6], 0.0)))
    except np.linalg.LinAlgError:
        std_logf = float("inf")
    f = float(np.exp(sol.x[6]))
    rms = float(np.sqrt(np.mean(r**2) * 2))
    T_new_cv = RigidTransform.from_rotvec(sol.x[:3], sol.x[3:6], to_frame="cam_cv", from_frame=T_cv.from_frame)
    T_new = T_cam_from_cam_cv() @ T_new_cv
    rel_std = std_logf  # d(log f) = df / f
    if not np.isfinite(rel_std) or rel_std > max_relative_std:
        return FocalEstimate(
            False, f, f * rel_std, f0, f0 / f - 1.0, T_new, rms,
            f"the box has too little depth to estimate the focal length: standard error "
            f"{100 * rel_std:.2f} % > {100 * max_relative_std:.2f} %",
        )
    return FocalEstimate(True, f, f * rel_std, f0, f0 / f - 1.0, T_new, rms)
