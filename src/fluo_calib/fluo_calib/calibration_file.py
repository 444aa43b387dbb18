"""The calibration file that ``fluo calibrate`` writes and sessions reference
(``calibration.file`` in ``session.yaml``).

Schema (YAML, millimetres, pixels)::

    format: fluo-calibration/1
    created_utc: 2026-01-01T12:00:00Z
    provenance: {box_session: /abs/path, trial: box01, frame_index: 0, method: annotations|auto-detect,
                 tool: fluo calibrate, version: 0.1.0}
    image: {width_px: 1024, height_px: 1024, pixel_spacing_mm: [0.3, 0.3]}
    sid_mm: {nominal: 1300.0, estimated: 1338.2, used: 1338.2}   # estimated: null when the box is shallow
    focal: {estimated: true, f_px: ..., f_std_px: ..., relative_error: ..., reason: ""}
    intrinsics: {fx_px, fy_px, cx_px, cy_px, width_px, height_px}   # calibrated (used) intrinsics
    T_cam_from_mocap: [[4x4]]            # thesis camera frame (cam) from MoCap
    T_mocap_from_cam: [[4x4]]            # its inverse, the camera pose in the MoCap frame
    tube_cluster: {labels: [TUBE1, ...], positions_mm: {TUBE1: [x, y, z], ...}}
    reprojection: {mean_px, max_px, per_marker_px: {label: px}, rejected: [label, ...], n_markers}

Reading validates every field and names the file and the field in the error.
"""

from __future__ import annotations

import datetime as _dt
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from fluo_common.camera import Intrinsics
from fluo_common.errors import FieldError
from fluo_common.transforms import RigidTransform

__all__ = ["FORMAT", "Calibration", "CalibrationFileError", "find_calibration_file", "load_calibration",
           "save_calibration"]

FORMAT = "fluo-calibration/1"


class CalibrationFileError(FieldError):
    """A calibration file is missing or malformed (the message names the file and the field)."""


@dataclass(frozen=True)
class Calibration:
    """A camera calibration from a box trial.

    Attributes
    ----------
    intrinsics : Intrinsics
        Calibrated intrinsics (focal length from the estimated SID when it could be estimated).
    T_cam_from_mocap : RigidTransform
    sid_nominal_mm : float
        The SID the system reported for the box trial.
    sid_estimated_mm : float or None
        The effective SID from the box, None when the box lacked depth.
    pixel_spacing_mm : (row, column)
    tube_labels : tuple of str
    tube_positions_mm : dict label -> ndarray (3,)
        The tube cluster during the calibration trial (MoCap frame).
    reprojection : dict
    focal : dict
    provenance : dict
    """

    intrinsics: Intrinsics
    T_cam_from_mocap: RigidTransform
    sid_nominal_mm: float
    sid_estimated_mm: float | None
    pixel_spacing_mm: tuple[float, float]
    tube_labels: tuple[str, ...] = ()
    tube_positions_mm: dict[str, np.ndarray] = field(default_factory=dict)
    reprojection: dict = field(default_factory=dict)
    focal: dict = field(default_factory=dict)
    provenance: dict = field(default_factory=dict)

    @property
    def sid_used_mm(self) -> float:
        return float(self.sid_estimated_mm if self.sid_estimated_mm is not None else self.sid_nominal_mm)

    @property
    def T_mocap_from_cam(self) -> RigidTransform:
        return self.T_cam_from_mocap.inverse()

    def to_dict(self) -> dict[str, Any]:
        i = self.intrinsics
        return {
            "format": FORMAT,
            "created_utc": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "provenance": _plain(self.provenance),
            "image": {"width_px": int(i.width_px), "height_px": int(i.height_px),
                      "pixel_spacing_mm": [float(v) for v in self.pixel_spacing_mm]},
            "sid_mm": {"nominal": float(self.sid_nominal_mm),
                       "estimated": None if self.sid_estimated_mm is None else float(self.sid_estimated_mm),
                       "used": self.sid_used_mm},
            "focal": _plain(self.focal),
            "intrinsics": {"fx_px": float(i.fx_px), "fy_px": float(i.fy_px), "cx_px": float(i.cx_px),
                           "cy_px": float(i.cy_px), "width_px": int(i.width_px), "height_px": int(i.height_px)},
            "T_cam_from_mocap": self.T_cam_from_mocap.as_matrix().tolist(),
            "T_mocap_from_cam": self.T_mocap_from_cam.as_matrix().tolist(),
            "tube_cluster": {"labels": list(self.tube_labels),
                             "positions_mm": {k: [float(x) for x in v] for k, v in self.tube_positions_mm.items()}},
            "reprojection": _plain(self.reprojection),
        }


def _plain(x):
    """numpy scalars/arrays -> plain Python for YAML."""
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, np.ndarray):
        return _plain(x.tolist())
    if isinstance(x, np.bool_):
        return bool(x)
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.floating):
        return float(x)
    return x


def save_calibration(cal: Calibration, path: str | Path) -> Path:
    """Write ``cal`` as YAML; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("# Camera calibration written by `fluo calibrate` (mm, px; thesis camera frame 'cam').\n"
                    + yaml.safe_dump(cal.to_dict(), sort_keys=False, default_flow_style=None))
    return path


def _get(d: dict, key: str, path: Path, prefix: str = ""):
    if not isinstance(d, dict) or key not in d or d[key] is None:
        raise CalibrationFileError(path, prefix + key, "is missing")
    return d[key]


def _matrix(v, path: Path, name: str, to_frame: str, from_frame: str) -> RigidTransform:
    try:
        M = np.asarray(v, float)
        return RigidTransform.from_matrix(M, to_frame=to_frame, from_frame=from_frame)
    except (ValueError, TypeError) as exc:
        raise CalibrationFileError(path, name, f"is not a rigid 4x4 matrix ({exc})") from None


def load_calibration(path: str | Path) -> Calibration:
    """Read and validate a calibration file.

    Raises
    ------
    CalibrationFileError
        Naming the file and the field.
    """
    path = Path(path)
    if not path.is_file():
        raise CalibrationFileError(path, None, "no such calibration file (run `fluo calibrate BOX_SESSION`)")
    try:
        raw = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise CalibrationFileError(path, None, f"is not valid YAML ({exc.__class__.__name__})") from None
    if not isinstance(raw, dict):
        raise CalibrationFileError(path, None, "must be a YAML mapping")
    if raw.get("format") != FORMAT:
        raise CalibrationFileError(path, "format", f"must be {FORMAT!r}, got {raw.get('format')!r}")
    ii = _get(raw, "intrinsics", path)
    try:
        vals = [float(_get(ii, k, path, "intrinsics.")) for k in ("fx_px", "fy_px", "cx_px", "cy_px")]
        size = [int(_get(ii, k, path, "intrinsics.")) for k in ("width_px", "height_px")]
        intr = Intrinsics(*vals, *size)
    except (TypeError, ValueError) as exc:
        if isinstance(exc, CalibrationFileError):
            raise
        raise CalibrationFileError(path, "intrinsics", str(exc)) from None
    T = _matrix(_get(raw, "T_cam_from_mocap", path), path, "T_cam_from_mocap", "cam", "mocap")
    if raw.get("T_mocap_from_cam") is not None:
        T2 = _matrix(raw["T_mocap_from_cam"], path, "T_mocap_from_cam", "mocap", "cam")
        dt, dr = T2.inverse().distance_to(T)
        if dt > 1e-3 or dr > 1e-4:
            raise CalibrationFileError(path, "T_mocap_from_cam", "is not the inverse of T_cam_from_mocap")
    sid = _get(raw, "sid_mm", path)
    nominal = float(_get(sid, "nominal", path, "sid_mm."))
    est = sid.get("estimated")
    img = _get(raw, "image", path)
    sp = _get(img, "pixel_spacing_mm", path, "image.")
    if not isinstance(sp, list) or len(sp) != 2:
        raise CalibrationFileError(path, "image.pixel_spacing_mm", f"must be [row, column], got {sp!r}")
    tube = raw.get("tube_cluster") or {}
    labels = tuple(tube.get("labels") or ())
    pos_raw = tube.get("positions_mm") or {}
    pos = {}
    for k, v in pos_raw.items():
        a = np.asarray(v, float).reshape(-1)
        if a.shape != (3,):
            raise CalibrationFileError(path, f"tube_cluster.positions_mm.{k}", f"must be [x, y, z], got {v!r}")
        pos[str(k)] = a
    missing = [lab for lab in labels if lab not in pos]
    if missing:
        raise CalibrationFileError(path, "tube_cluster.positions_mm", f"lacks {', '.join(missing)}")
    return Calibration(intr, T, nominal, None if est is None else float(est), (float(sp[0]), float(sp[1])),
                       labels, pos, raw.get("reprojection") or {}, raw.get("focal") or {}, raw.get("provenance") or {})


def find_calibration_file(session) -> tuple[Path, list[str]]:
    """The calibration file of a session and a note on how it was found.

    ``calibration.file`` of session.yaml; when that field is not set, the conventional places: the box
    session's ``calibration.yaml`` (``calibration.box_session``), then the session's own.

    Returns
    -------
    (Path, list of str)
        The file (it may not exist: :func:`load_calibration` says so, naming it) and the notes.

    Raises
    ------
    ValueError
        Field ``calibration.file`` missing and no conventional file found (names session.yaml).
    """
    if session.calibration_file is not None:
        return Path(session.calibration_file), []
    for cand in ([session.box_session / "calibration.yaml"] if session.box_session else []) + [
            session.root / "calibration.yaml"]:
        if cand.is_file():
            return cand, [f"calibration.file not set in session.yaml; using {cand}"]
    raise ValueError(f"{session.root / 'session.yaml'}: field 'calibration.file' is missing: "
                     "run `fluo calibrate BOX_SESSION` and reference its output (or pass --calibration)")
