"""Camera update between trials from the marker cluster on the X-ray tube (thesis 2.1.4).

The cluster is rigid with the X-ray source, so the rigid motion ``T_cc`` that takes the cluster from
where it was during the calibration trial to where it is in the current trial moves the camera the
same way:

    T_cm      = T_mc^-1                (camera pose in the MoCap frame, T_mocap_from_cam)
    T_cm_new  = T_cc @ T_cm
    T_mc_new  = T_cm_new^-1            (T_cam_from_mocap of the trial)

``T_cc`` is a least-squares rigid fit (Kabsch) of the calibration-time cluster onto the trial's
cluster; both are in the MoCap frame, so ``T_cc`` maps ``mocap`` to ``mocap`` (named
``T_mocap_from_mocap``: the frame names chain, the meaning is "after from before"). The update is
refused, and the caller keeps its last good camera, when a cluster marker is missing or the fit
residual shows that the cluster did not move rigidly (a marker knocked off, a swapped label).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fluo_common.transforms import RigidTransform, kabsch

__all__ = ["TubeUpdate", "cluster_positions", "tube_update", "update_camera"]


@dataclass(frozen=True)
class TubeUpdate:
    """Result of a tube-cluster camera update.

    Attributes
    ----------
    ok : bool
    T_cc : RigidTransform or None
        Cluster motion ``T_mocap_from_mocap`` (calibration -> trial).
    rms_mm : float
        Fit residual (RMS over the cluster markers).
    residuals_mm : dict label -> float
    moved_mm, moved_deg : float
        Size of the motion: translation of the cluster centroid and rotation angle.
    missing : list of str
        Configured cluster markers not seen in the trial.
    reason : str
    """

    ok: bool
    T_cc: RigidTransform | None
    rms_mm: float
    residuals_mm: dict[str, float] = field(default_factory=dict)
    moved_mm: float = float("nan")
    moved_deg: float = float("nan")
    missing: list[str] = field(default_factory=list)
    reason: str = ""

    def __bool__(self) -> bool:
        return self.ok


def cluster_positions(markers_mm: dict[str, np.ndarray], labels: list[str] | tuple[str, ...]) -> dict[str, np.ndarray]:
    """Time-averaged cluster marker positions.

    Parameters
    ----------
    markers_mm : dict label -> ndarray, shape (F, 3) or (3,)
        Trajectories (NaN where occluded) or single positions.
    labels : sequence of str
        The cluster's marker labels.

    Returns
    -------
    dict label -> ndarray (3,)
        The per-axis median over the visible frames (robust to a few flickering samples); labels
        never seen are absent.
    """
    out: dict[str, np.ndarray] = {}
    for lab in labels:
        if lab not in markers_mm:
            continue
        a = np.asarray(markers_mm[lab], float).reshape(-1, 3)
        ok = np.all(np.isfinite(a), axis=1)
        if ok.any():
            out[lab] = np.median(a[ok], axis=0)
    return out


def tube_update(
    calib_cluster_mm: dict[str, np.ndarray],
    trial_cluster_mm: dict[str, np.ndarray],
    *,
    labels: list[str] | tuple[str, ...] | None = None,
    max_rms_mm: float = 1.0,
    min_markers: int | None = None,
) -> TubeUpdate:
    """Least-squares rigid motion of the tube cluster from the calibration trial to this trial.

    Parameters
    ----------
    calib_cluster_mm, trial_cluster_mm : dict label -> ndarray (3,)
        Cluster marker positions (MoCap frame, mm) at calibration time and in the trial.
    labels : sequence of str, optional
        The cluster's labels; default: those of ``calib_cluster_mm``.
    max_rms_mm : float
        Refuse the update when the fit RMS exceeds this (the cluster did not move rigidly).
    min_markers : int, optional
        Markers that must be present; default all of ``labels`` (a missing marker is refused
        rather than silently fitting on fewer, since three markers leave no residual check).

    Returns
    -------
    TubeUpdate
    """
    labels = list(labels) if labels is not None else list(calib_cluster_mm)
    need = len(labels) if min_markers is None else int(min_markers)
    nan = float("nan")
    if len(labels) < 3:
        return TubeUpdate(False, None, nan,
                          reason=f"the tube cluster needs at least 3 markers, {len(labels)} configured")

    def absent(d, lab):
        return lab not in d or not np.all(np.isfinite(d[lab]))

    missing_cal = [lab for lab in labels if absent(calib_cluster_mm, lab)]
    if missing_cal:
        return TubeUpdate(False, None, nan, missing=missing_cal,
                          reason=f"tube markers missing from the calibration: {', '.join(missing_cal)}")
    missing = [lab for lab in labels if absent(trial_cluster_mm, lab)]
    present = [lab for lab in labels if lab not in missing]
    if len(present) < max(need, 3):
        return TubeUpdate(False, None, nan, missing=missing,
                          reason=f"tube markers missing: {', '.join(missing)} ({len(present)} of {len(labels)} seen, "
                                 f"{max(need, 3)} required)")
    src = np.array([calib_cluster_mm[lab] for lab in present], float).reshape(-1, 3)
    dst = np.array([trial_cluster_mm[lab] for lab in present], float).reshape(-1, 3)
    fit = kabsch(src, dst, to_frame="mocap", from_frame="mocap")
    if not fit.ok:
        return TubeUpdate(False, None, nan, missing=missing, reason=f"tube cluster fit failed: {fit.reason}")
    res = {lab: float(r) for lab, r in zip(present, fit.residuals_mm, strict=True)}
    T = fit.transform
    moved = float(np.linalg.norm(T.apply(src.mean(axis=0)) - src.mean(axis=0)))
    if fit.rms_mm > max_rms_mm:
        worst = max(res, key=res.get)
        return TubeUpdate(False, T, fit.rms_mm, res, moved, T.rotation_angle_deg(), missing,
                          f"tube cluster fit is poor: RMS {fit.rms_mm:.2f} mm > {max_rms_mm:.2f} mm "
                          f"(worst marker {worst}: {res[worst]:.2f} mm)")
    return TubeUpdate(True, T, fit.rms_mm, res, moved, T.rotation_angle_deg(), missing)


def update_camera(T_cam_from_mocap: RigidTransform, T_cc: RigidTransform) -> RigidTransform:
    """Thesis 2.1.4: ``T_mc_new = (T_cc @ T_mc^-1)^-1``, returned as ``T_cam_from_mocap``."""
    if (T_cc.to_frame, T_cc.from_frame) != ("mocap", "mocap"):
        raise ValueError(f"T_cc must map mocap to mocap, got {T_cc.name}")
    T_mocap_from_cam = T_cc @ T_cam_from_mocap.inverse()
    return T_mocap_from_cam.inverse()
