"""``fluo eval init SESSION``: MoCap-based initial femur poses against phantom truth (thesis 3.2).

What it estimates uses only what a lab has: the session's calibration (``calibration.file``, or
``--calibration``; none is an error, never a fallback), the C3D markers and exposure pulses, the DICOM
frames and the bone model. Each frame is paired with its exposure pulse
(:func:`fluo_calib.temporal.pair_frames_to_pulses`, as ``fluo eval projection`` does); the markers are
taken at the paired pulse time (:func:`fluo_common.markers.markers_at`, the sync node's rule) and the
initial pose is estimated with both shaft definitions (AD_AP, THI). Frames it cannot use (no pulse, a
marker missing) are listed with the reason (``unused_frames``).

What it reads from truth/, and only to compare (``_truth_for_comparison`` and the error sums): the true
``T_cam_from_bone`` of each frame (matched by acquisition index) and the true camera pose (to report the
calibration's error):

* per method, signed and mean-absolute errors per DoF (the analogue of the thesis' Table 3.2):
  translations along the camera axes (x in-plane horizontal, y out-of-plane, z in-plane vertical) of
  the bone origin in the camera frame (DiffDRR ``t_used``), rotations as differences of the DiffDRR
  "ZXY" Euler angles ``alpha, beta, gamma`` (``R = Rz Rx Ry``, :mod:`fluo_common.transforms`), wrapped
  to [-180, 180). These are the thesis tables' rotation columns (labelled there "x, y, z (bone)"; its
  numbers follow ZXY, not the z-y-x of its text): alpha = x_rt, beta = y_rt, gamma = z_rt; in a
  lateral view gamma is the thigh's tilt in the image plane;
* the difference between the two methods (Table 3.1 analogue: mean Euclidean translation
  difference, mean absolute Euler differences);
* with ``--registered POSES.json`` (poses registered by hand or by the registration node), the AD_AP
  poses after depth-bias correction (:mod:`fluo_init.bias`) against those registered poses; without
  it there is no corrected figure (``bias_corrected`` is null).

Examples::

    fluo eval init bags/sessions/walk --json
    fluo eval init runs/walk --calibration runs/walk_box/calibration.yaml --plots runs/walk/plots
    fluo eval init runs/walk --construction thesis --bone-axis ras_superior   # the thesis as written
    fluo eval init runs/walk --registered runs/walk/registered.json          # bias-corrected figure too

``POSES.json``: ``{"frames": [{"acquisition_index": 12, "T_cam_from_bone": [[...4x4...]]}, ...]}``
(mm, the session's bone frame).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fluo_common.frames import CAM, MOCAP
from fluo_common.io.mesh import MESH_SUFFIXES
from fluo_common.markers import marker_dicts, markers_at
from fluo_common.session import Session, load_session
from fluo_common.transforms import Pose6, RigidTransform
from fluo_init.bias import BIAS_MODES, DepthBiasCorrector
from fluo_init.cubes import CONSTRUCTIONS, DISTAL_MM, SHAFT_METHODS, required_markers
from fluo_init.pose import BONE_AXES, BoneModel, InitConfig, Initializer
from fluo_init.smoothing import smooth_poses

__all__ = [
    "THESIS_TABLE_3_1",
    "THESIS_TABLE_3_2",
    "LabInitialPoses",
    "evaluate_session",
    "lab_initial_poses",
    "main",
    "pose_errors",
]

#: Thesis Table 3.2 means (AD_AP vs manual registration): signed errors.
#: Rotation keys: the ZXY angles, the thesis's columns x_rt, y_rt, z_rt (module docstring).
THESIS_TABLE_3_2 = {"translation_mm": {"x": -1.93, "y": -36.4, "z": 7.5},
                    "rotation_deg": {"alpha": 12.1, "beta": -3.8, "gamma": -5.9}}
#: Thesis 3.2.1: mean AD_AP vs THI differences.
THESIS_TABLE_3_1 = {"translation_mm": 0.39, "rotation_deg": {"alpha": 0.32, "beta": 0.61, "gamma": 2.16}}

_AXES = ("x", "y", "z")
#: The Euler order of every figure (DiffDRR's, the thesis tables').
EULER_ORDER = "ZXY"
_ANGLES = ("alpha", "beta", "gamma")


def _wrap_deg(a: np.ndarray) -> np.ndarray:
    return (np.asarray(a) + 180.0) % 360.0 - 180.0


def pose_errors(est6: np.ndarray, true6: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Signed per-DoF errors of 6-DoF poses (``Pose6.as_array`` rows).

    Returns
    -------
    translation_mm : ndarray, shape (F, 3)
        ``t_used`` differences along camera x, y, z.
    rotation_deg : ndarray, shape (F, 3)
        Differences of the Euler angles ``(alpha, beta, gamma)`` in the rows' order (ZXY for every
        figure here: the thesis's x_rt, y_rt, z_rt), wrapped to [-180, 180).
    """
    e = np.atleast_2d(np.asarray(est6, float))
    t = np.atleast_2d(np.asarray(true6, float))
    dtr = e[:, 3:] - t[:, 3:]
    drot = _wrap_deg(np.degrees(e[:, :3] - t[:, :3]))
    return dtr, drot


def _xyz(v) -> dict[str, float]:
    return {k: float(x) for k, x in zip(_AXES, np.asarray(v, float), strict=True)}


def _abg(v) -> dict[str, float]:
    return {k: float(x) for k, x in zip(_ANGLES, np.asarray(v, float), strict=True)}


def _summary(dtr: np.ndarray, drot: np.ndarray) -> dict:
    if dtr.shape[0] == 0:
        return {"frames": 0, "translation_error_mm": _xyz([np.nan] * 3), "rotation_error_deg": _abg([np.nan] * 3)}
    return {
        "frames": int(dtr.shape[0]),
        "translation_error_mm": _xyz(np.mean(np.abs(dtr), axis=0)),
        "rotation_error_deg": _abg(np.mean(np.abs(drot), axis=0)),
        "signed_translation_error_mm": _xyz(np.mean(dtr, axis=0)),
        "signed_rotation_error_deg": _abg(np.mean(drot, axis=0)),
        "sd_translation_error_mm": _xyz(np.std(dtr, axis=0)),
        "sd_rotation_error_deg": _abg(np.std(drot, axis=0)),
        "max_abs_translation_error_mm": _xyz(np.max(np.abs(dtr), axis=0)),
        "max_abs_rotation_error_deg": _abg(np.max(np.abs(drot), axis=0)),
        "mean_translation_error_norm_mm": float(np.mean(np.linalg.norm(dtr, axis=1))),
    }


@dataclass(frozen=True)
class _Truth:
    frame_indices: np.ndarray
    exposure_ns: np.ndarray
    T_cam_from_bone: list[RigidTransform]
    T_cam_from_mocap: RigidTransform


def _mesh_bone_shift(extras: dict, mesh_path: Path) -> np.ndarray:
    """``T_volume_bone_from_mesh_bone``: a mesh's bone frame has its origin at the mesh's bounding-box
    centre (fluo_common.io.volume); the phantom's truth is in the bone frame of its NIfTI and records
    where the bone mesh it wrote puts that centre (truth only, to compare)."""
    bm = extras.get("bone_model") or {}
    off = bm.get("mesh_bone_frame_in_bone_mm")
    written = (bm.get("files") or {}).get("bone_mesh")
    if off is None or written is None or Path(written).name != mesh_path.name:
        raise ValueError(f"{mesh_path}: files.bone is a mesh the phantom's truth does not describe "
                         "(only its own bone/femur.stl can be evaluated)")
    T = np.eye(4)
    T[:3, 3] = np.asarray(off, float)
    return T


def _load_truth(session: Session) -> _Truth:
    if not session.has_truth:
        raise ValueError(f"{session.root}: no truth/ folder; `fluo eval init` needs a phantom session "
                         "(fluo phantom OUT --kind walk)")
    from fluo_common.truth import load_truth

    tr = load_truth(session.root)
    idx = np.asarray(tr.frame_indices, dtype=int)
    Ts = np.asarray(tr.T_cam_from_bone, float)
    if session.bone_path is not None and session.bone_path.name.lower().endswith(MESH_SUFFIXES):
        Ts = Ts @ _mesh_bone_shift(tr.extras, session.bone_path)
    exp = np.asarray(tr.exposure_times_ns, dtype=np.int64)
    if exp.shape[0] != Ts.shape[0]:  # exposures listed by acquisition index, poses per written frame
        exp = exp[idx]
    T_list = [RigidTransform.from_matrix(M, to_frame=CAM, from_frame="bone") for M in Ts]
    T_cm = tr.T_cam_from_mocap
    if not isinstance(T_cm, RigidTransform):
        T_cm = RigidTransform.from_matrix(np.asarray(T_cm), to_frame=CAM, from_frame=MOCAP)
    return _Truth(idx, exp, T_list, T_cm)


def _camera(session: Session, trial, calibration: str | Path | None) -> tuple[RigidTransform, dict, object]:
    """The calibrated camera of the session (``--calibration`` or ``calibration.file``); never the truth."""
    from fluo_calib.calibration_file import load_calibration
    from fluo_calib.session_camera import camera_for_session

    if calibration is not None:
        path = Path(calibration)
        if not path.is_file():
            raise ValueError(f"--calibration {path}: no such file")
    else:
        path = session.calibration_file
        if path is None:
            raise ValueError(f"{session.root / 'session.yaml'}: field 'calibration.file' is missing: `fluo eval "
                             "init` needs the calibrated camera (run `fluo calibrate BOX_SESSION`, or pass "
                             "--calibration)")
        if not path.is_file():
            raise ValueError(f"{session.root / 'session.yaml'}: field 'calibration.file' ({path}) does not exist; "
                             "run `fluo calibrate` on the box session first, or pass --calibration")
    cam = camera_for_session(session, trial, calibration=load_calibration(path))
    return cam.T_cam_from_mocap, {"source": "calibration", "file": str(path), "notes": list(cam.notes)}, cam


def _paired_instants(session: Session, trial) -> tuple[np.ndarray, np.ndarray, list[dict]]:
    """Acquisition index and paired pulse time (MoCap clock, ns) of every DICOM frame; -1 where none."""
    from fluo_calib.temporal import pair_frames_to_pulses
    from fluo_common.io.dicom import read_fluoro
    from fluo_common.io.pulses import session_pulse_times

    series = read_fluoro(session.fluoro_path)
    pulses = session_pulse_times(session, trial)
    pf = pair_frames_to_pulses(np.asarray(series.frame_times_ns, np.int64), pulses)
    acq = np.asarray(series.acquisition_indices, dtype=int)
    t = np.array([pulses[j] if j >= 0 else -1 for j in pf], dtype=np.int64)
    unused = [{"acquisition_index": int(acq[i]), "reason": "no exposure pulse paired with the frame"}
              for i in range(acq.size) if pf[i] < 0]
    return acq, t, unused


@dataclass(frozen=True)
class LabInitialPoses:
    """The AD_AP initial poses of a walk session from what a lab has (for other stages' evaluations).

    Attributes
    ----------
    acquisition_indices : ndarray, shape (N,)
        Frames paired with an exposure pulse.
    pulse_times_ns : ndarray, shape (N,)
        Their paired pulse instants (MoCap clock).
    estimates : list of InitialPose
        One per paired frame (``ok`` False, with the reason, where markers are missing).
    unused : list of dict
        Frames without a pulse, with the reason.
    intrinsics : Intrinsics
        The calibrated intrinsics.
    T_cam_from_mocap : RigidTransform
    camera : dict
        Where the camera came from (``source``, ``file``, ``notes``).
    """

    acquisition_indices: np.ndarray
    pulse_times_ns: np.ndarray
    estimates: list
    unused: list
    intrinsics: object
    T_cam_from_mocap: RigidTransform
    camera: dict


def lab_initial_poses(session: Session, *, calibration: str | Path | None = None,
                      config: InitConfig | None = None) -> LabInitialPoses:
    """Initial poses of every paired frame as the graph makes them: the session's calibration (or
    ``calibration``; none is an error naming ``calibration.file``), the sync pairing, markers at the
    paired pulse time, the AD_AP reference cubes. Reads no truth."""
    from fluo_common.io.c3d import read_c3d
    from fluo_common.io.volume import read_volume

    trial = read_c3d(session.c3d_path)
    T_cam_from_mocap, cam_info, cam = _camera(session, trial, calibration)
    cfg = config or InitConfig(leg=session.leg)
    if session.bone_path is None:
        raise ValueError(f"{session.root / 'session.yaml'}: field 'files.bone' is missing: the initial pose "
                         "needs the segmented femur")
    init = Initializer(BoneModel.from_volume(read_volume(session.bone_path), cfg, source=session.bone_path), cfg)
    acq, t_pulse, unused = _paired_instants(session, trial)
    paired = t_pulse >= 0
    wanted = required_markers(cfg.shaft_method, cfg.prefix)
    markers = marker_dicts(markers_at(trial.frame_times_ns(), trial.points_mm, t_pulse[paired]),
                           list(trial.labels), wanted=wanted)
    est = [init.estimate(mk, T_cam_from_mocap) for mk in markers]
    return LabInitialPoses(acq[paired], t_pulse[paired], est, unused, cam.intrinsics, T_cam_from_mocap, cam_info)


def load_registered_poses(path: str | Path) -> dict[int, RigidTransform]:
    """Registered ``T_cam_from_bone`` per acquisition index from a POSES.json (module docstring)."""
    path = Path(path)
    try:
        raw = json.loads(path.read_text())
        frames = raw["frames"]
        out = {}
        for k, f in enumerate(frames):
            M = np.asarray(f["T_cam_from_bone"], float)
            if M.shape != (4, 4):
                raise ValueError(f"frames[{k}].T_cam_from_bone must be 4x4, got shape {M.shape}")
            out[int(f["acquisition_index"])] = RigidTransform.from_matrix(M, to_frame=CAM, from_frame="bone")
    except (OSError, KeyError, TypeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: not a registered-poses file ({exc.__class__.__name__}: {exc})") from None
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None
    if not out:
        raise ValueError(f"{path}: no registered poses in 'frames'")
    return out


def evaluate_session(
    session_path: str | Path,
    *,
    calibration: str | Path | None = None,
    construction: str = "midpoint",
    bone_axis: str = "auto",
    epicondyle_distal_mm: float | None = DISTAL_MM,
    registered: str | Path | None = None,
    bias_mode: str = "camera",
    bias_reference: str = "running",
    bias_frames: int = 1,
    smooth_sigma_s: float = 0.0,
) -> tuple[dict, dict]:
    """Run the evaluation; returns ``(report, per_frame)`` (the JSON and arrays for the plots).

    Parameters
    ----------
    calibration : path, optional
        Calibration file to use instead of the session's ``calibration.file``.
    construction, bone_axis
        See :class:`fluo_init.pose.InitConfig`.
    registered : path, optional
        POSES.json of registered poses (module docstring): enables ``bias_corrected``.
    bias_mode : {"camera", "rigid"}
        Correction model of the ``bias_corrected`` section (both are listed under
        ``bias_corrected_variants``).
    bias_reference : {"running", "first"}
        ``running``: each frame is corrected with the offset of all registered frames before it;
        ``first``: the first ``bias_frames`` registered frames are the reference set and are left out
        of the errors.
    bias_frames : int
        Size of the reference set for ``first``.
    smooth_sigma_s : float
        Also report AD_AP errors after centred temporal smoothing (0 = off).
    """
    session = load_session(session_path)
    if session.kind != "walk":
        raise ValueError(f"{session.root / 'session.yaml'}: field 'kind' is {session.kind!r}; "
                         "`fluo eval init` needs a walk session")
    if bias_mode not in BIAS_MODES:
        raise ValueError(f"--bias-mode must be one of {', '.join(BIAS_MODES)}; got {bias_mode!r}")
    if bias_reference not in ("running", "first"):
        raise ValueError(f"--bias-reference must be running or first; got {bias_reference!r}")
    if bias_frames < 1:
        raise ValueError(f"--bias-frames must be at least 1, got {bias_frames}")
    from fluo_common.io.c3d import read_c3d
    from fluo_common.io.volume import read_volume

    if not session.has_truth:
        raise ValueError(f"{session.root}: no truth/ folder; `fluo eval init` compares with a phantom's truth "
                         "(fluo phantom OUT --kind walk)")
    trial = read_c3d(session.c3d_path)
    T_cam_from_mocap, cam_info, _ = _camera(session, trial, calibration)
    cfg = InitConfig(leg=session.leg, construction=construction, bone_axis=bone_axis,
                     epicondyle_distal_mm=epicondyle_distal_mm)
    if session.bone_path is None:
        raise ValueError(f"{session.root / 'session.yaml'}: field 'files.bone' is missing: "
                         "`fluo eval init` needs the segmented femur")
    bone = BoneModel.from_volume(read_volume(session.bone_path), cfg, source=session.bone_path)
    init = Initializer(bone, cfg)
    reg = load_registered_poses(registered) if registered is not None else None

    # ---- the estimates: only the lab's inputs
    acq, t_pulse, unused = _paired_instants(session, trial)
    paired = t_pulse >= 0
    wanted = tuple(sorted({m for s in SHAFT_METHODS for m in required_markers(s, cfg.prefix)}))
    markers = marker_dicts(markers_at(trial.frame_times_ns(), trial.points_mm, t_pulse[paired]),
                           list(trial.labels), wanted=wanted)
    acq_p = acq[paired]
    results: dict[str, list] = {m: [init.estimate(mk, T_cam_from_mocap, shaft_method=m) for mk in markers]
                                for m in SHAFT_METHODS}
    for k, r in zip(acq_p, results["AD_AP"], strict=True):
        if not r.ok:
            unused.append({"acquisition_index": int(k), "reason": r.reason})
    unused.sort(key=lambda u: u["acquisition_index"])

    # ---- the comparison: the only place truth is read
    true6, cam_err = _truth_for_comparison(session, acq_p, T_cam_from_mocap)
    cam_info = cam_info | cam_err
    per_method: dict[str, dict] = {}
    for method in SHAFT_METHODS:
        res = results[method]
        ok = np.array([r.ok for r in res], dtype=bool)
        est6 = np.array([r.pose6.as_array() for r in res if r.ok]).reshape(-1, 6)
        dtr, drot = pose_errors(est6, true6[ok])
        s = _summary(dtr, drot)
        s["frames_refused"] = int((~ok).sum())
        s["refusals"] = sorted({r.reason for r in res if not r.ok})[:5]
        per_method[method] = s | {"_ok": ok, "_dtr": dtr, "_drot": drot}

    both = np.array([a.ok and b.ok for a, b in zip(results["AD_AP"], results["THI"], strict=True)], dtype=bool)
    if both.any():
        a6 = np.array([r.pose6.as_array() for r, k in zip(results["AD_AP"], both, strict=True) if k])
        b6 = np.array([r.pose6.as_array() for r, k in zip(results["THI"], both, strict=True) if k])
        dtr, drot = pose_errors(a6, b6)
        diff = {"frames": int(both.sum()), "translation_mm": float(np.mean(np.linalg.norm(dtr, axis=1))),
                "translation_sd_mm": float(np.std(np.linalg.norm(dtr, axis=1))),
                "rotation_deg": _abg(np.mean(np.abs(drot), axis=0))}
    else:
        diff = {"frames": 0, "translation_mm": float("nan"), "rotation_deg": _abg([np.nan] * 3)}

    # ---- bias correction of AD_AP against registered poses (a lab's: by hand or /register/pose)
    ok_idx = np.flatnonzero(per_method["AD_AP"]["_ok"])
    ad = results["AD_AP"]
    variants: dict[str, dict] = {}
    series: dict[str, tuple] = {}
    bias_corrected = None
    if reg is not None:
        for mode in BIAS_MODES:
            for ref in ("running", "first"):
                # camera and rigid as the thesis measures (at the bone origin, t_used); depth at the knee,
                # as the initializer node corrects (fluo_init.bias)
                corr = DepthBiasCorrector(mode=mode, max_pairs=bias_frames if ref == "first" else None,
                                          keep="first",
                                          pivot_mm=bone.cube.epicondyle_midpoint_mm if mode == "depth" else None)
                rows, rows_true, used = [], [], []
                for i in ok_idx:
                    reg_T = reg.get(int(acq_p[i]))
                    if ref == "first" and reg_T is not None and corr.n_pairs < bias_frames:
                        corr.add_pair(ad[i].T_cam_from_bone, reg_T)
                        continue
                    if corr.estimate is not None:
                        T = corr.correct(ad[i].T_cam_from_bone)
                        rows.append(Pose6.from_T_cam_from_bone(T, order=EULER_ORDER).as_array())
                        rows_true.append(true6[i])
                        used.append(i)
                    if ref == "running" and reg_T is not None:
                        corr.add_pair(ad[i].T_cam_from_bone, reg_T)
                dtr, drot = pose_errors(np.array(rows).reshape(-1, 6), np.array(rows_true).reshape(-1, 6))
                s = _summary(dtr, drot)
                est = corr.estimate
                s["offset_cam_mm"] = _xyz(est.offset_cam_mm) if est is not None else None
                s["reference_frames"] = int(corr.n_pairs) if ref == "first" else "all earlier registered frames"
                variants[f"{mode}/{ref}"] = s
                series[f"{mode}/{ref}"] = (np.array(used, dtype=int), dtr, drot)
        key = f"{bias_mode}/{bias_reference}"
        bias_corrected = {"method": "AD_AP", "mode": bias_mode, "reference": bias_reference,
                          "registered_pose": f"registered poses from {registered} ({len(reg)} frames)"} \
            | variants[key]

    report = {
        "session": str(session.root),
        "frames": acq.size,
        "frames_estimated": len(markers),
        "unused_frames": unused,
        "timing": "markers at the paired exposure pulse (MoCap clock)",
        "leg": session.leg,
        "view": session.view,
        "camera": cam_info,
        "config": {"construction": construction, "bone_axis": bone_axis, "euler_order": EULER_ORDER,
                   "epicondyle_distal_mm": epicondyle_distal_mm,
                   "bone_axis_used": bone.shaft.method, "bone_axis_reason": bone.shaft.reason,
                   "bone_axis_tilt_deg": bone.shaft.tilt_deg,
                   "epicondylar_width_mm": bone.cube.length_mm},
        "methods": {m: {k: v for k, v in s.items() if not k.startswith("_")} for m, s in per_method.items()},
        "method_difference": diff,
        "bias_corrected": bias_corrected,
        "bias_corrected_variants": variants,
        "thesis": {"table_3_2_signed_mean": THESIS_TABLE_3_2, "table_3_1_difference": THESIS_TABLE_3_1},
    }
    if bias_corrected is None:
        report["bias_corrected_note"] = ("no registered poses (--registered POSES.json): no bias-corrected "
                                         "figure")
    if smooth_sigma_s > 0 and ok_idx.size:
        t_ns = t_pulse[paired][ok_idx]
        order = np.argsort(t_ns, kind="stable")
        sm = smooth_poses(t_ns[order], [ad[i].T_cam_from_bone for i in ok_idx[order]], sigma_s=smooth_sigma_s)
        est6 = np.array([Pose6.from_T_cam_from_bone(T, order=EULER_ORDER).as_array() for T in sm])
        dtr, drot = pose_errors(est6, true6[ok_idx[order]])
        report["smoothed"] = {"method": "AD_AP", "sigma_s": smooth_sigma_s} | _summary(dtr, drot)
    per_frame = {"frame_indices": acq_p,
                 "methods": {m: (np.flatnonzero(s["_ok"]), s["_dtr"], s["_drot"]) for m, s in per_method.items()},
                 "bias": series.get(f"{bias_mode}/{bias_reference}")}
    return report, per_frame


def _truth_for_comparison(session: Session, acq: np.ndarray, T_cam_from_mocap: RigidTransform
                          ) -> tuple[np.ndarray, dict]:
    """The answer key: the true bone poses of the frames ``acq`` (acquisition indices), carried into the
    calibrated camera through the lab frame, as pose6 (shape (N, 6), this evaluation's Euler order), and the
    calibrated camera's error against the true camera. The only function that reads truth.

    The estimate is ``T_calcam_from_mocap T_mocap_from_bone``: the bone's pose in the lab, seen by the
    calibrated camera. Its answer key is the true bone's pose in the lab seen by the same camera,
    ``T_calcam_from_mocap T_truecam_from_mocap^-1 T_truecam_from_bone``, so that the table holds the
    MoCap estimate's own error and the calibration's share is reported beside it (``camera``:
    ``error_vs_truth_mm`` / ``_deg``), as ``fluo eval register`` does. Reading the true camera's pose as is
    put the calibration's error into every row (1.38 mm, 0.076 deg on the realistic seed-5 walk).
    """
    truth = _load_truth(session)
    pos = {int(k): i for i, k in enumerate(truth.frame_indices)}
    missing = [int(k) for k in acq if int(k) not in pos]
    if missing:
        raise ValueError(f"{session.root}: truth has no pose for acquisition indices {missing[:5]}")
    sel = [pos[int(k)] for k in acq]
    dt, dr = T_cam_from_mocap.distance_to(truth.T_cam_from_mocap)
    cal_from_true = T_cam_from_mocap @ truth.T_cam_from_mocap.inverse()  # calibrated cam <- true cam
    pose6 = [Pose6.from_T_cam_from_bone(cal_from_true @ truth.T_cam_from_bone[i], order=EULER_ORDER).as_array()
             for i in sel]
    return np.asarray(pose6, float).reshape(-1, 6), {"error_vs_truth_mm": dt, "error_vs_truth_deg": dr,
                                                     "truth": "carried into the calibrated camera (lab frame)"}


def write_plots(per_frame: dict, out_dir: str | Path) -> list[Path]:
    """Per-frame signed errors (translation and rotation) of AD_AP, THI and bias-corrected AD_AP."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    idx = per_frame["frame_indices"]
    rows = list(per_frame["methods"].items())
    if per_frame.get("bias") is not None:
        rows.append(("AD_AP bias-corrected (registered poses)", per_frame["bias"]))
    fig, axes = plt.subplots(len(rows), 2, figsize=(11, 2.6 * len(rows)), sharex=True, squeeze=False)
    for r, (name, (sel, dtr, drot)) in enumerate(rows):
        x = idx[sel] if len(sel) else sel
        for c, (vals, unit) in enumerate(((dtr, "mm"), (drot, "deg"))):
            ax = axes[r, c]
            for k, lab in enumerate(_AXES if c == 0 else _ANGLES):
                ax.plot(x, vals[:, k] if len(vals) else [], ".-", ms=3, lw=0.8, label=lab)
            ax.axhline(0.0, color="k", lw=0.5)
            ax.set_ylabel(f"{name}\n{'translation' if c == 0 else 'rotation'} error ({unit})")
            ax.grid(alpha=0.3)
            if r == 0:
                ax.legend(ncol=3, fontsize=8)
    for ax in axes[-1]:
        ax.set_xlabel("fluoroscopy frame (acquisition index)")
    fig.suptitle("MoCap-based initial pose minus truth (camera axes: y = out-of-plane; ZXY angles = "
                 "thesis x_rt, y_rt, z_rt)")
    fig.tight_layout()
    p = out / "init_errors.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return [p]


def _table(report: dict) -> str:
    lines = [f"session {report['session']}: {report['frames']} frames ({report['frames_estimated']} paired), "
             f"camera from {report['camera']['source']} {report['camera']['file']}",
             *(f"  frame {u['acquisition_index']} not used: {u['reason']}" for u in report["unused_frames"][:10]),
             f"{'':24}{'x_tr':>8}{'y_tr':>8}{'z_tr':>8}{'alpha':>8}{'beta':>8}{'gamma':>8}   (signed mean; mm, deg; "
             "ZXY angles = thesis x_rt, y_rt, z_rt)"]

    def row(name, s):
        t = s.get("signed_translation_error_mm") or s["translation_error_mm"]
        r = s.get("signed_rotation_error_deg") or s["rotation_error_deg"]
        vals = [t[a] for a in _AXES] + [r[a] for a in _ANGLES]
        return f"{name:<24}" + "".join(f"{v:8.2f}" for v in vals) + f"   n={s['frames']}"

    for m, s in report["methods"].items():
        lines.append(row(m, s))
    if report["bias_corrected"] is not None:
        lines.append(row("AD_AP bias-corr. (reg.)", report["bias_corrected"]))
    else:
        lines.append(report["bias_corrected_note"])
    th = report["thesis"]["table_3_2_signed_mean"]
    lines.append(f"{'thesis Table 3.2':<24}" + "".join(
        f"{v:8.2f}" for v in [*th["translation_mm"].values(), *th["rotation_deg"].values()]))
    d = report["method_difference"]
    lines.append(f"AD_AP vs THI: {d['translation_mm']:.2f} mm, rotation "
                 + ", ".join(f"{a} {d['rotation_deg'][a]:.2f}" for a in _ANGLES) + " deg "
                 "(thesis 0.39 mm; 0.32, 0.61, 2.16 deg)")
    return "\n".join(lines)


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="fluo eval init", description=__doc__.split("\n\n")[0],
        epilog=__doc__[__doc__.index("Examples::"):], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("session", help="phantom walk session folder (with truth/)")
    p.add_argument("--json", action="store_true", help="print the report as JSON (default: a table)")
    p.add_argument("--out", type=Path, help="also write the JSON report to this file")
    p.add_argument("--plots", type=Path, metavar="DIR", help="write per-frame error plots into DIR")
    p.add_argument("--calibration", type=Path, metavar="FILE",
                   help="calibration file (fluo calibrate) instead of the session's calibration.file")
    p.add_argument("--registered", type=Path, metavar="POSES.json",
                   help="registered poses (by hand or /register/pose) for the bias-corrected figure")
    p.add_argument("--construction", default="midpoint", choices=CONSTRUCTIONS,
                   help="cube anchors: midpoint for both (default) or the thesis' p1 / midpoint mix")
    p.add_argument("--bone-axis", default="auto", choices=BONE_AXES,
                   help="bone-cube shaft axis: principal axis of the shaft part with fallback (auto, "
                        "default) or the RAS superior axis (the thesis)")
    p.add_argument("--epicondyle-distal-mm", type=float, default=DISTAL_MM, metavar="MM",
                   help=f"search the bone-model epicondyles within MM of the bone's distal end (default "
                        f"{DISTAL_MM:g}); 0 = the whole band, as the thesis")
    p.add_argument("--bias-mode", default="camera", choices=BIAS_MODES,
                   help="bias model: camera-frame translation (default) or rigid bone-frame offset")
    p.add_argument("--bias-reference", default="running", choices=("running", "first"),
                   help="offset from all earlier frames (running, default) or the first N (first)")
    p.add_argument("--bias-frames", type=int, default=1, metavar="N",
                   help="reference frames for --bias-reference first (default 1)")
    p.add_argument("--smooth-sigma-s", type=float, default=0.0, metavar="S",
                   help="also report AD_AP after centred Gaussian smoothing of sigma S seconds (default off)")
    a = p.parse_args(argv)
    report, per_frame = evaluate_session(
        a.session, calibration=a.calibration, construction=a.construction, bone_axis=a.bone_axis,
        epicondyle_distal_mm=a.epicondyle_distal_mm or None, registered=a.registered,
        bias_mode=a.bias_mode, bias_reference=a.bias_reference, bias_frames=a.bias_frames,
        smooth_sigma_s=a.smooth_sigma_s)
    if a.plots:
        report["plots"] = [str(x) for x in write_plots(per_frame, a.plots)]
    text = json.dumps(report, indent=2, default=_json_default, allow_nan=True)
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(text + "\n")
    print(text if a.json else _table(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
