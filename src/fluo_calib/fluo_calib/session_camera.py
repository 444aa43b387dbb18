"""The camera of a trial: its session's calibration, moved with the tube cluster, focal length for
the trial's SID (thesis 2.1.4), and :class:`CameraTracker`, the same logic fed marker frame by
marker frame (what the calibration node runs).

The functions take data: the caller reads the C3D trial (:func:`fluo_common.io.c3d.read_c3d`) and the
calibration (:func:`fluo_calib.calibration_file.load_calibration`, the file found with
:func:`fluo_calib.calibration_file.find_calibration_file`).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

from fluo_calib.calibration_file import Calibration
from fluo_calib.intrinsics import updated_sid_mm
from fluo_calib.tube import TubeUpdate, cluster_positions, tube_update, update_camera
from fluo_common.camera import Intrinsics
from fluo_common.transforms import RigidTransform

__all__ = ["DEFAULT_MAX_RMS_MM", "CameraTracker", "SessionCamera", "TrackerConfig", "TrackerEvent",
           "camera_for_session", "intrinsics_for_trial"]


def intrinsics_for_trial(cal: Calibration, *, sid_mm: float, pixel_spacing_mm,
                         sid_model: str = "ratio") -> tuple[Intrinsics, float]:
    """Calibrated intrinsics for a trial with nominal ``sid_mm``: the calibration's principal point,
    the focal length of the trial's *true* SID (the calibration's SID error carried over with
    ``sid_model``, see :func:`fluo_calib.intrinsics.updated_sid_mm`). Returns (intrinsics, true SID)."""
    true_sid = sid_mm
    if cal.sid_estimated_mm is not None:
        true_sid = updated_sid_mm(sid_mm, calib_nominal_sid_mm=cal.sid_nominal_mm,
                                  calib_true_sid_mm=cal.sid_estimated_mm, model=sid_model)
    return cal.intrinsics.with_sid(sid_mm=true_sid, pixel_spacing_mm=pixel_spacing_mm), float(true_sid)


@dataclass(frozen=True)
class SessionCamera:
    """The camera of one trial.

    Attributes
    ----------
    intrinsics : Intrinsics
    T_cam_from_mocap : RigidTransform
    sid_mm : float
        The SID used for the focal length.
    tube : TubeUpdate or None
        None when no tube markers are configured (the camera is assumed not to have moved).
    calibration : Calibration
    notes : list of str
    """

    intrinsics: Intrinsics
    T_cam_from_mocap: RigidTransform
    sid_mm: float
    tube: TubeUpdate | None
    calibration: Calibration
    notes: list[str] = field(default_factory=list)


#: Tube-cluster fit residual (mm) above which a camera update is refused (thesis 2.1.4).
DEFAULT_MAX_RMS_MM = 1.0


def camera_for_session(session, trial, *, calibration: Calibration, sid_model: str = "ratio",
                       max_rms_mm: float = DEFAULT_MAX_RMS_MM, notes: list[str] | None = None) -> SessionCamera:
    """Camera of ``session``: its calibration moved with the tube cluster, focal length for its SID.

    Parameters
    ----------
    session : fluo_common.session.Session
        SID, pixel spacing, tube labels; its C3D path names the file in messages.
    trial : fluo_common.io.c3d.C3DTrial
        The session's markers (tube cluster positions, mm). Needed when tube markers are configured
        (None is refused then, naming the session).
    calibration : Calibration
        The lab's calibration (:func:`fluo_calib.calibration_file.load_calibration`).
    sid_model : {"ratio", "offset"}
        How the calibration's SID error carries over (:func:`fluo_calib.intrinsics.updated_sid_mm`).
    max_rms_mm : float
        Tube-cluster fit residual above which the update is refused.
    notes : list of str, optional
        Notes to start from (e.g. how the calibration file was found).

    Returns
    -------
    SessionCamera

    Raises
    ------
    ValueError
        Tube markers missing or the cluster fit poor (the message names the C3D file and says which
        markers and by how much).
    """
    notes = list(notes or [])
    cal = calibration
    intr, sid = intrinsics_for_trial(cal, sid_mm=session.sid_mm, pixel_spacing_mm=session.pixel_spacing_mm,
                                     sid_model=sid_model)
    labels = list(cal.tube_labels or session.tube_markers)
    if not labels:
        notes.append("no tube markers configured: camera assumed where it was at calibration")
        return SessionCamera(intr, cal.T_cam_from_mocap, sid, None, cal, notes)
    if trial is None:
        raise ValueError(f"{session.root / 'session.yaml'}: tube markers {', '.join(labels)} configured but "
                         "no marker trial given to move the camera with")
    traj = {lab: trial.marker(lab) for lab in labels if lab in trial.labels}
    upd = tube_update(cal.tube_positions_mm, cluster_positions(traj, labels), labels=labels, max_rms_mm=max_rms_mm)
    if not upd.ok:
        raise ValueError(f"{session.c3d_path}: camera update refused: {upd.reason}")
    T = update_camera(cal.T_cam_from_mocap, upd.T_cc)
    return SessionCamera(intr, T, sid, upd, cal, notes)


@dataclass(frozen=True)
class TrackerEvent:
    """What :meth:`CameraTracker.update` decided.

    ``publish`` is True when the camera moved beyond the threshold (or for the first camera);
    ``refused`` carries the reason when the update was refused (the last good camera stays).
    """

    publish: bool
    T_cam_from_mocap: RigidTransform
    tube: TubeUpdate | None = None
    refused: str = ""


@dataclass(frozen=True)
class TrackerConfig:
    """Settings of :class:`CameraTracker` (the calibration node declares them as its ROS parameters).

    Attributes
    ----------
    window : int
        Marker frames whose per-axis median forms the cluster estimate (noise averaging).
    move_threshold_mm, move_threshold_deg : float
        A new camera is published when the source moved more than this (mm, deg) from the published one.
    max_rms_mm : float
        Cluster fit residual (mm) above which an update is refused.
    min_frames : int
        Once a camera is published, no decision on fewer frames than this (a one-frame median is
        noisy enough to look like a move); at most ``window``.
    """

    window: int = 100
    move_threshold_mm: float = 1.0
    move_threshold_deg: float = 0.1
    max_rms_mm: float = DEFAULT_MAX_RMS_MM
    min_frames: int = 25

    def __post_init__(self):
        if self.window < 1 or self.min_frames < 1:
            raise ValueError(f"window and min_frames must be >= 1, got {self.window}, {self.min_frames}")
        if not (self.move_threshold_mm >= 0 and self.move_threshold_deg >= 0 and self.max_rms_mm > 0):
            raise ValueError("move_threshold_mm and move_threshold_deg must be >= 0 and max_rms_mm > 0, got "
                             f"{self.move_threshold_mm}, {self.move_threshold_deg}, {self.max_rms_mm}")


class CameraTracker:
    """Follows the tube cluster in a marker stream and says when to publish a new camera (thesis 2.1.4).

    Parameters
    ----------
    calibration : Calibration
    labels : sequence of str
        Tube cluster labels (default: the calibration's).
    config : TrackerConfig
    """

    def __init__(self, calibration: Calibration, *, labels=None, config: TrackerConfig | None = None):
        config = TrackerConfig() if config is None else config
        self.config = config
        self.calibration = calibration
        self.labels = list(labels if labels is not None else calibration.tube_labels)
        self.window: deque[dict[str, np.ndarray]] = deque(maxlen=int(config.window))
        self.move_threshold_mm = float(config.move_threshold_mm)
        self.move_threshold_deg = float(config.move_threshold_deg)
        self.max_rms_mm = float(config.max_rms_mm)
        self.min_frames = min(self.window.maxlen, int(config.min_frames))
        self.current = calibration.T_cam_from_mocap
        self.last_update: TubeUpdate | None = None
        self.refusals = 0
        self.updates = 0

    def update(self, markers_mm: dict[str, np.ndarray]) -> TrackerEvent:
        """Feed one marker frame ``{label: xyz mm}`` (occluded markers absent)."""
        if not self.labels:
            return TrackerEvent(False, self.current, None, "no tube markers configured")
        self.window.append({lab: np.asarray(markers_mm[lab], float) for lab in self.labels if lab in markers_mm})
        missing = [lab for lab in self.labels if lab not in markers_mm]
        if missing:
            self.refusals += 1
            return TrackerEvent(False, self.current, None,
                                f"tube markers missing: {', '.join(missing)}; keeping the last good camera")
        if len(self.window) < self.min_frames and self.updates > 0:
            return TrackerEvent(False, self.current, None)  # too few frames for a steady estimate
        traj = {lab: np.array([w[lab] for w in self.window if lab in w]) for lab in self.labels}
        upd = tube_update(self.calibration.tube_positions_mm, cluster_positions(traj, self.labels),
                          labels=self.labels, max_rms_mm=self.max_rms_mm)
        self.last_update = upd
        if not upd.ok:
            self.refusals += 1
            return TrackerEvent(False, self.current, upd, f"{upd.reason}; keeping the last good camera")
        T = update_camera(self.calibration.T_cam_from_mocap, upd.T_cc)
        dt, dr = T.inverse().distance_to(self.current.inverse())
        if dt > self.move_threshold_mm or dr > self.move_threshold_deg or self.updates == 0:
            self.current = T
            self.updates += 1
            return TrackerEvent(True, T, upd)
        return TrackerEvent(False, self.current, upd)
