"""Optional temporal smoothing of initial poses (beyond the thesis, issue 7 (c)).

Soft-tissue artefact makes MoCap-based poses jitter from frame to frame; the femur itself moves
smoothly at 15 Hz. Two smoothers, both off by default:

* :func:`smooth_poses` (offline, centred): Gaussian-weighted mean of the translations and weighted
  rotation mean (``scipy.spatial.transform.Rotation.mean``) over the neighbouring frames,
  ``w_k = exp(-(t_k - t)^2 / (2 sigma^2))``. Centred, so it adds no lag; used by evaluation.
* :class:`ExponentialPoseSmoother` (online, causal, for the node): ``a = 1 - exp(-dt / tau)``,
  ``t <- t + a (t_new - t)``, ``R <- slerp(R, R_new, a)``. It lags by about ``tau``.

Both restart at a gap longer than ``max_gap_s`` (dropped frames, refused frames) rather than
smoothing across it.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from fluo_common.constants import NS_PER_S
from fluo_common.transforms import RigidTransform

__all__ = ["ExponentialPoseSmoother", "smooth_poses"]


def smooth_poses(
    times_ns: np.ndarray, poses: list[RigidTransform], *, sigma_s: float = 0.07, max_gap_s: float = 0.2,
) -> list[RigidTransform]:
    """Centred Gaussian smoothing of a pose sequence.

    Parameters
    ----------
    times_ns : ndarray, shape (F,)
        Increasing stamps (int ns).
    poses : list of RigidTransform, length F
        Same frames for all.
    sigma_s : float
        Gaussian standard deviation in seconds (0.07 s is about one frame each side at 15 Hz).
    max_gap_s : float
        Frames further apart than this belong to different segments and are smoothed separately.

    Returns
    -------
    list of RigidTransform
    """
    t = np.asarray(times_ns, dtype=np.int64)
    if t.shape != (len(poses),):
        raise ValueError(f"times_ns has shape {t.shape}, expected ({len(poses)},)")
    if not sigma_s > 0:
        raise ValueError(f"sigma_s must be positive, got {sigma_s}")
    if len(poses) == 0:
        return []
    if np.any(np.diff(t) <= 0):
        raise ValueError("times_ns must be strictly increasing")
    ts = (t - t[0]) / NS_PER_S
    seg = np.concatenate([[0], np.cumsum(np.diff(ts) > max_gap_s)])
    tr = np.array([p.t_mm for p in poses])
    rot = Rotation.from_matrix(np.stack([p.R for p in poses]))
    out = []
    for k in range(len(poses)):
        sel = np.flatnonzero((seg == seg[k]) & (np.abs(ts - ts[k]) <= 3 * sigma_s))
        w = np.exp(-0.5 * ((ts[sel] - ts[k]) / sigma_s) ** 2)
        w /= w.sum()
        R = rot[sel].mean(weights=w).as_matrix()
        out.append(RigidTransform(R, w @ tr[sel], poses[k].to_frame, poses[k].from_frame))
    return out


class ExponentialPoseSmoother:
    """Causal first-order smoothing of a pose stream (module docstring).

    Parameters
    ----------
    time_constant_s : float
        ``tau``; 0 passes poses through unchanged.
    max_gap_s : float
        A longer gap restarts the filter at the new pose.
    """

    def __init__(self, *, time_constant_s: float, max_gap_s: float = 0.2):
        if time_constant_s < 0:
            raise ValueError(f"time_constant_s must be >= 0, got {time_constant_s}")
        self.tau = float(time_constant_s)
        self.max_gap_s = float(max_gap_s)
        self._last: tuple[int, RigidTransform] | None = None

    def reset(self) -> None:
        self._last = None

    def update(self, stamp_ns: int, pose: RigidTransform) -> RigidTransform:
        """Filter one pose; stamps must increase (an older stamp restarts the filter)."""
        if self.tau == 0:
            return pose
        if self._last is None:
            self._last = (int(stamp_ns), pose)
            return pose
        t0, prev = self._last
        dt = (int(stamp_ns) - t0) / NS_PER_S
        if dt <= 0 or dt > self.max_gap_s:
            self._last = (int(stamp_ns), pose)
            return pose
        a = 1.0 - np.exp(-dt / self.tau)
        slerp = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([prev.R, pose.R])))
        R = slerp([a]).as_matrix()[0]
        out = RigidTransform(R, prev.t_mm + a * (pose.t_mm - prev.t_mm), pose.to_frame, pose.from_frame)
        self._last = (int(stamp_ns), out)
        return out
