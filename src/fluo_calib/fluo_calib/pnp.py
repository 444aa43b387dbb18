"""Camera extrinsics from the calibration box: Perspective-n-Point (thesis 2.1.3).

OpenCV's ``solvePnP`` with the iterative Levenberg-Marquardt method and zero distortion (a flat panel
has no lens distortion to speak of, thesis 2.1.3). OpenCV works in its own camera frame and returns
``T_cam_cv_from_mocap``; it is converted to the thesis frame once, with
:func:`fluo_common.camera.T_cam_from_cam_cv`, and everything this module returns is
``T_cam_from_mocap``.

The robust variant survives wrong correspondences (a mislabelled or mis-clicked marker): RANSAC over
minimal sets, then the LM refinement on the inliers; the rejected markers are reported.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from fluo_common.camera import Intrinsics, T_cam_from_cam_cv, project_points
from fluo_common.transforms import RigidTransform

__all__ = ["PnPResult", "check_configuration", "reprojection_errors", "solve_pnp"]


@dataclass(frozen=True)
class PnPResult:
    """Outcome of a PnP solve.

    Attributes
    ----------
    ok : bool
        False (with ``reason``) when no pose could be estimated.
    T_cam_from_mocap : RigidTransform or None
        Thesis camera frame from MoCap frame.
    errors_px : ndarray, shape (N,)
        Reprojection error of every input marker (outliers included) in px.
    inliers : ndarray, shape (N,) bool
        Markers used for the final fit.
    labels : list of str
        Marker labels in input order (empty when none were given).
    reason : str
    """

    ok: bool
    T_cam_from_mocap: RigidTransform | None
    errors_px: np.ndarray = field(default_factory=lambda: np.zeros(0))
    inliers: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    labels: list[str] = field(default_factory=list)
    reason: str = ""

    def __bool__(self) -> bool:
        return self.ok

    @property
    def mean_px(self) -> float:
        e = self.errors_px[self.inliers] if self.inliers.any() else self.errors_px
        return float(np.mean(e)) if e.size else float("nan")

    @property
    def max_px(self) -> float:
        e = self.errors_px[self.inliers] if self.inliers.any() else self.errors_px
        return float(np.max(e)) if e.size else float("nan")

    @property
    def rejected(self) -> list[str]:
        """Labels (or indices as strings) of the markers the robust fit left out."""
        names = self.labels or [str(i) for i in range(self.inliers.size)]
        return [names[i] for i in np.flatnonzero(~self.inliers)]

    def per_marker(self) -> dict[str, float]:
        names = self.labels or [str(i) for i in range(self.errors_px.size)]
        return {n: float(e) for n, e in zip(names, self.errors_px, strict=True)}


def check_configuration(points_mm: np.ndarray, *, min_points: int = 4, rel_tol: float = 1e-3) -> str:
    """Why these 3D markers cannot give a pose, or ``""`` when they can.

    Fewer than ``min_points`` markers, non-finite coordinates, or markers (nearly) on one line
    (second singular value of the centred set below ``rel_tol`` of the first) are refused.
    """
    P = np.asarray(points_mm, float)
    if P.ndim != 2 or P.shape[1] != 3:
        return f"3D points must have shape (N, 3), got {P.shape}"
    if P.shape[0] < min_points:
        return f"need at least {min_points} box correspondences, got {P.shape[0]}"
    if not np.all(np.isfinite(P)):
        return "3D points contain NaN (occluded markers must be removed first)"
    s = np.linalg.svd(P - P.mean(axis=0), compute_uv=False)
    if s[0] < 1e-9 or s[1] < rel_tol * s[0]:
        return "the box markers are collinear: a pose cannot be determined"
    return ""


def reprojection_errors(points_mocap_mm: np.ndarray, points_px: np.ndarray, intrinsics: Intrinsics,
                        T_cam_from_mocap: RigidTransform) -> np.ndarray:
    """Distance in px between observed ``points_px`` (N, 2) and the projections of (N, 3) markers."""
    proj = project_points(points_mocap_mm, intrinsics, T_cam_from_mocap)
    return np.linalg.norm(proj - np.asarray(points_px, float).reshape(-1, 2), axis=1)


def _to_thesis(rvec: np.ndarray, tvec: np.ndarray, world: str) -> RigidTransform:
    T_cv = RigidTransform.from_rotvec(np.ravel(rvec), np.ravel(tvec), to_frame="cam_cv", from_frame=world)
    return T_cam_from_cam_cv() @ T_cv


def _lm(P: np.ndarray, p: np.ndarray, K: np.ndarray, guess=None):
    """solvePnP ITERATIVE (LM, the thesis' method). Start values: ``guess``, else OpenCV's own
    initialisation (DLT / homography, 6+ points) and the SQPnP, EPnP (and P3P for 4 points)
    solutions; each is refined by LM and the one with the smallest reprojection error wins (with 4-5
    points a single initialisation can land in a wrong local minimum)."""
    dist = np.zeros(5)
    P = np.ascontiguousarray(P, dtype=np.float64).reshape(-1, 1, 3)
    p = np.ascontiguousarray(p, dtype=np.float64).reshape(-1, 1, 2)
    starts = []
    if guess is not None:
        starts.append(tuple(np.asarray(g, np.float64).reshape(3, 1).copy() for g in guess))
    else:
        flags = [cv2.SOLVEPNP_SQPNP, cv2.SOLVEPNP_EPNP] + ([cv2.SOLVEPNP_ITERATIVE] if P.shape[0] >= 6 else [])
        if P.shape[0] == 4:
            flags.append(cv2.SOLVEPNP_AP3P)
        for fl in flags:
            try:
                n, rvecs, tvecs, _ = cv2.solvePnPGeneric(P, p, K, dist, flags=fl)
            except cv2.error:
                continue
            starts += [(r.reshape(3, 1), t.reshape(3, 1)) for r, t in zip(rvecs[:n], tvecs[:n], strict=True)]
    best, best_err = None, np.inf
    for rvec, tvec in starts:
        if not (np.all(np.isfinite(rvec)) and np.all(np.isfinite(tvec))):
            continue
        try:
            ok, rvec, tvec = cv2.solvePnP(P, p, K, dist, rvec.copy(), tvec.copy(), useExtrinsicGuess=True,
                                          flags=cv2.SOLVEPNP_ITERATIVE)
        except cv2.error:
            continue
        if not ok or tvec[2, 0] <= 0:
            continue
        proj, _ = cv2.projectPoints(P, rvec, tvec, K, dist)
        err = float(np.sum((proj.reshape(-1, 2) - p.reshape(-1, 2)) ** 2))
        if err < best_err:
            best, best_err = (rvec, tvec), err
    return best


def solve_pnp(
    points_mocap_mm: np.ndarray,
    points_px: np.ndarray,
    intrinsics: Intrinsics,
    *,
    labels: list[str] | None = None,
    robust: bool = False,
    inlier_threshold_px: float = 8.0,
    world_frame: str = "mocap",
) -> PnPResult:
    """Camera pose from 3D-2D correspondences.

    Parameters
    ----------
    points_mocap_mm : ndarray, shape (N, 3)
        Box markers in the MoCap frame (mm), N >= 4, not collinear.
    points_px : ndarray, shape (N, 2)
        Their image positions ``(u, v)`` (column, row) in px.
    intrinsics : Intrinsics
    labels : list of str, optional
        Marker labels, for the per-marker report.
    robust : bool
        RANSAC (threshold ``inlier_threshold_px``) before the LM refinement on the inliers; needs at
        least 6 markers to reject one and still be over-determined.
    world_frame : str
        Name of the 3D points' frame.

    Returns
    -------
    PnPResult
        ``T_cam_from_mocap`` in the thesis camera frame; ``ok`` False with a reason on bad input.

    Notes
    -----
    ``[u, v, 1]^T ~ K (R P + t)`` in the OpenCV frame (thesis 2.1.3); the result is
    ``T_cam_from_cam_cv @ T_cam_cv_from_mocap``.
    """
    P = np.asarray(points_mocap_mm, float)
    p = np.asarray(points_px, float)
    names = list(labels) if labels is not None else []
    n = P.shape[0] if P.ndim == 2 else 0
    if p.shape != (n, 2):
        raise ValueError(f"points_px must have shape ({n}, 2) to match the 3D points, got {p.shape}")
    if names and len(names) != n:
        raise ValueError(f"got {len(names)} labels for {n} points")
    why = check_configuration(P)
    if not why and not np.all(np.isfinite(p)):
        why = "2D points contain NaN"
    if why:
        return PnPResult(False, None, np.full(n, np.nan), np.zeros(n, bool), names, why)
    K = intrinsics.K
    inl = np.ones(n, bool)
    guess = None
    if robust and n >= 6:
        try:
            ok, rvec, tvec, idx = cv2.solvePnPRansac(
                P.reshape(-1, 1, 3), p.reshape(-1, 1, 2), K, np.zeros(5), iterationsCount=500,
                reprojectionError=float(inlier_threshold_px), confidence=0.999, flags=cv2.SOLVEPNP_SQPNP,
            )
        except cv2.error:
            ok, idx = False, None
        if ok and idx is not None and len(idx) >= 4:
            inl = np.zeros(n, bool)
            inl[np.ravel(idx)] = True
            guess = (rvec, tvec)
    sol = _lm(P[inl], p[inl], K, guess)
    if sol is None:
        return PnPResult(False, None, np.full(n, np.nan), inl, names, "solvePnP did not converge")
    T = _to_thesis(*sol, world_frame)
    err = reprojection_errors(P, p, intrinsics, T)
    if robust:
        # Re-admit markers the refined pose explains (RANSAC's minimal fits are noisier), then refit.
        inl2 = err <= inlier_threshold_px
        if inl2.sum() >= 4 and not np.array_equal(inl2, inl):
            inl = inl2
            sol = _lm(P[inl], p[inl], K, sol)
            if sol is not None:
                T = _to_thesis(*sol, world_frame)
                err = reprojection_errors(P, p, intrinsics, T)
    if not np.all(np.isfinite(err[inl])):
        return PnPResult(False, None, err, inl, names, "pose puts markers behind the X-ray source")
    return PnPResult(True, T, err, inl, names)
