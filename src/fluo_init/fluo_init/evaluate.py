"""``fluo eval init SESSION``: MoCap-based initial femur poses against phantom truth (thesis 3.2).

For every fluoroscopy frame of a phantom walk session the markers of the C3D are interpolated to the
true exposure instant (:func:`fluo_common.markers.markers_at`, the rule the sync node uses), the
initial pose is estimated with both shaft definitions (AD_AP, THI) and compared with the true ``T_cam_from_bone``:

* per method, signed and mean-absolute errors per DoF (the analogue of the thesis' Table 3.2):
  translations along the camera axes (x in-plane horizontal, y out-of-plane, z in-plane vertical) of
  the bone origin in the camera frame (DiffDRR ``t_used``), rotations as differences of the z-y-x
  Euler angles (x = gamma, y = beta, z = alpha, about the bone's RAS axes), wrapped to [-180, 180);
* the difference between the two methods (Table 3.1 analogue: mean Euclidean translation
  difference, mean absolute Euler differences);
* the same errors after depth-bias correction (:mod:`fluo_init.bias`) of the AD_AP poses, using the
  true pose of earlier frames as the "registered" pose (a perfect registration: the best case).

Camera: the session's calibration (``fluo calibrate``, via :func:`fluo_calib.session_camera.
camera_for_session`) when the session references one that exists, else the phantom truth's
``T_cam_from_mocap``; the JSON says which (``camera.source``).

Examples::

    fluo eval init bags/sessions/walk --json
    fluo eval init runs/walk_ideal --json --plots runs/walk_ideal/plots
    fluo eval init runs/walk --construction thesis --bone-axis ras_superior   # the thesis as written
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
from fluo_init.cubes import CONSTRUCTIONS, SHAFT_METHODS, required_markers
from fluo_init.pose import BONE_AXES, BoneModel, InitConfig, Initializer
from fluo_init.smoothing import smooth_poses

__all__ = [
    "THESIS_TABLE_3_1",
    "THESIS_TABLE_3_2",
    "evaluate_session",
    "main",
    "pose_errors",
]

#: Thesis Table 3.2 means (AD_AP vs manual registration): signed errors.
THESIS_TABLE_3_2 = {"translation_mm": {"x": -1.93, "y": -36.4, "z": 7.5},
                    "rotation_deg": {"x": 12.1, "y": -3.8, "z": -5.9}}
#: Thesis 3.2.1: mean AD_AP vs THI differences.
THESIS_TABLE_3_1 = {"translation_mm": 0.39, "rotation_deg": {"x": 0.32, "y": 0.61, "z": 2.16}}

_AXES = ("x", "y", "z")


def _wrap_deg(a: np.ndarray) -> np.ndarray:
    return (np.asarray(a) + 180.0) % 360.0 - 180.0


def pose_errors(est6: np.ndarray, true6: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Signed per-DoF errors of 6-DoF poses (``Pose6.as_array`` rows).

    Returns
    -------
    translation_mm : ndarray, shape (F, 3)
        ``t_used`` differences along camera x, y, z.
    rotation_deg : ndarray, shape (F, 3)
        Euler-angle differences about bone x (gamma), y (beta), z (alpha), wrapped.
    """
    e = np.atleast_2d(np.asarray(est6, float))
    t = np.atleast_2d(np.asarray(true6, float))
    dtr = e[:, 3:] - t[:, 3:]
    drot = _wrap_deg(np.degrees(e[:, :3] - t[:, :3]))[:, ::-1]
    return dtr, drot


def _xyz(v) -> dict[str, float]:
    return {k: float(x) for k, x in zip(_AXES, np.asarray(v, float), strict=True)}


def _summary(dtr: np.ndarray, drot: np.ndarray) -> dict:
    if dtr.shape[0] == 0:
        nan = _xyz([np.nan] * 3)
        return {"frames": 0, "translation_error_mm": nan, "rotation_error_deg": nan}
    return {
        "frames": int(dtr.shape[0]),
        "translation_error_mm": _xyz(np.mean(np.abs(dtr), axis=0)),
        "rotation_error_deg": _xyz(np.mean(np.abs(drot), axis=0)),
        "signed_translation_error_mm": _xyz(np.mean(dtr, axis=0)),
        "signed_rotation_error_deg": _xyz(np.mean(drot, axis=0)),
        "sd_translation_error_mm": _xyz(np.std(dtr, axis=0)),
        "sd_rotation_error_deg": _xyz(np.std(drot, axis=0)),
        "max_abs_translation_error_mm": _xyz(np.max(np.abs(dtr), axis=0)),
        "max_abs_rotation_error_deg": _xyz(np.max(np.abs(drot), axis=0)),
        "mean_translation_error_norm_mm": float(np.mean(np.linalg.norm(dtr, axis=1))),
    }


@dataclass(frozen=True)
class _Truth:
    frame_indices: np.ndarray
    exposure_ns: np.ndarray
    T_cam_from_bone: list[RigidTransform]
    pose6: np.ndarray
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
    pose6 = np.array([Pose6.from_T_cam_from_bone(T).as_array() for T in T_list])
    T_cm = tr.T_cam_from_mocap
    if not isinstance(T_cm, RigidTransform):
        T_cm = RigidTransform.from_matrix(np.asarray(T_cm), to_frame=CAM, from_frame=MOCAP)
    return _Truth(idx, exp, T_list, pose6, T_cm)


def _camera(session: Session, trial, truth: _Truth, choice: str) -> tuple[RigidTransform, dict]:
    if choice not in ("auto", "calibration", "truth"):
        raise ValueError(f"--camera must be auto, calibration or truth; got {choice!r}")
    if choice == "truth":
        return truth.T_cam_from_mocap, {"source": "truth", "note": "requested"}
    have = session.calibration_file is not None and session.calibration_file.is_file()
    if not have:
        if choice == "calibration":
            raise ValueError(f"{session.root / 'session.yaml'}: field 'calibration.file' "
                             f"({session.calibration_file}) does not exist; run `fluo calibrate` first")
        return truth.T_cam_from_mocap, {
            "source": "truth",
            "note": "session has no calibration file"
            + (f" ({session.calibration_file} missing)" if session.calibration_file else "")}
    from fluo_calib.calibration_file import load_calibration
    from fluo_calib.session_camera import camera_for_session

    cam = camera_for_session(session, trial, calibration=load_calibration(session.calibration_file))
    T = cam.T_cam_from_mocap
    dt, dr = T.distance_to(truth.T_cam_from_mocap)
    return T, {"source": "calibration", "file": str(session.calibration_file),
               "notes": list(cam.notes), "error_vs_truth_mm": dt, "error_vs_truth_deg": dr}


def evaluate_session(
    session_path: str | Path,
    *,
    camera: str = "auto",
    construction: str = "midpoint",
    bone_axis: str = "auto",
    bias_mode: str = "camera",
    bias_reference: str = "running",
    bias_frames: int = 1,
    smooth_sigma_s: float = 0.0,
) -> tuple[dict, dict]:
    """Run the evaluation; returns ``(report, per_frame)`` (the JSON and arrays for the plots).

    Parameters
    ----------
    camera : {"auto", "calibration", "truth"}
    construction, bone_axis
        See :class:`fluo_init.pose.InitConfig`.
    bias_mode : {"camera", "rigid"}
        Correction model of the ``bias_corrected`` section (both are listed under
        ``bias_corrected_variants``).
    bias_reference : {"running", "first"}
        ``running``: each frame is corrected with the offset of all frames before it; ``first``: the
        first ``bias_frames`` frames are the reference set and are left out of the errors.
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

    truth = _load_truth(session)
    trial = read_c3d(session.c3d_path)
    T_cam_from_mocap, cam_info = _camera(session, trial, truth, camera)
    cfg = InitConfig(leg=session.leg, construction=construction, bone_axis=bone_axis)
    if session.bone_path is None:
        raise ValueError(f"{session.root / 'session.yaml'}: field 'files.bone' is missing: "
                         "`fluo eval init` needs the segmented femur")
    bone = BoneModel.from_volume(read_volume(session.bone_path), cfg, source=session.bone_path)
    init = Initializer(bone, cfg)

    wanted = tuple(sorted({m for s in SHAFT_METHODS for m in required_markers(s, cfg.prefix)}))
    markers = marker_dicts(markers_at(trial.frame_times_ns(), trial.points_mm, truth.exposure_ns),
                           list(trial.labels), wanted=wanted)

    per_method: dict[str, dict] = {}
    results: dict[str, list] = {}
    for method in SHAFT_METHODS:
        res = [init.estimate(m, T_cam_from_mocap, shaft_method=method) for m in markers]
        results[method] = res
        ok = np.array([r.ok for r in res])
        est6 = np.array([r.pose6.as_array() for r in res if r.ok]).reshape(-1, 6)
        dtr, drot = pose_errors(est6, truth.pose6[ok])
        s = _summary(dtr, drot)
        s["frames_refused"] = int((~ok).sum())
        s["refusals"] = sorted({r.reason for r in res if not r.ok})[:5]
        per_method[method] = s | {"_ok": ok, "_dtr": dtr, "_drot": drot}

    both = np.array([a.ok and b.ok for a, b in zip(results["AD_AP"], results["THI"], strict=True)])
    if both.any():
        a6 = np.array([r.pose6.as_array() for r, k in zip(results["AD_AP"], both, strict=True) if k])
        b6 = np.array([r.pose6.as_array() for r, k in zip(results["THI"], both, strict=True) if k])
        dtr, drot = pose_errors(a6, b6)
        diff = {"frames": int(both.sum()), "translation_mm": float(np.mean(np.linalg.norm(dtr, axis=1))),
                "translation_sd_mm": float(np.std(np.linalg.norm(dtr, axis=1))),
                "rotation_deg": _xyz(np.mean(np.abs(drot), axis=0))}
    else:
        diff = {"frames": 0, "translation_mm": float("nan"), "rotation_deg": _xyz([np.nan] * 3)}

    # ---- bias correction of AD_AP, with the true pose standing in for the registered one
    ok_idx = np.flatnonzero(per_method["AD_AP"]["_ok"])
    ad = results["AD_AP"]
    variants: dict[str, dict] = {}
    series: dict[str, tuple] = {}
    for mode in BIAS_MODES:
        for ref in ("running", "first"):
            corr = DepthBiasCorrector(mode=mode, max_pairs=bias_frames if ref == "first" else None,
                                      keep="first")
            rows, rows_true, used = [], [], []
            for n, i in enumerate(ok_idx):
                if ref == "first" and n < bias_frames:
                    corr.add_pair(ad[i].T_cam_from_bone, truth.T_cam_from_bone[i])
                    continue
                if corr.estimate is not None:
                    T = corr.correct(ad[i].T_cam_from_bone)
                    rows.append(Pose6.from_T_cam_from_bone(T).as_array())
                    rows_true.append(truth.pose6[i])
                    used.append(i)
                if ref == "running":
                    corr.add_pair(ad[i].T_cam_from_bone, truth.T_cam_from_bone[i])
            dtr, drot = pose_errors(np.array(rows).reshape(-1, 6), np.array(rows_true).reshape(-1, 6))
            s = _summary(dtr, drot)
            est = corr.estimate
            s["offset_cam_mm"] = _xyz(est.offset_cam_mm) if est is not None else None
            s["reference_frames"] = int(corr.n_pairs) if ref == "first" else "all earlier frames"
            variants[f"{mode}/{ref}"] = s
            series[f"{mode}/{ref}"] = (np.array(used, dtype=int), dtr, drot)
    key = f"{bias_mode}/{bias_reference}"
    bias_corrected = {"method": "AD_AP", "mode": bias_mode, "reference": bias_reference,
                      "registered_pose": "phantom truth (a perfect registration)"} | variants[key]

    report = {
        "session": str(session.root),
        "frames": len(markers),
        "leg": session.leg,
        "view": session.view,
        "camera": cam_info,
        "config": {"construction": construction, "bone_axis": bone_axis,
                   "bone_axis_used": bone.shaft.method, "bone_axis_reason": bone.shaft.reason,
                   "bone_axis_tilt_deg": bone.shaft.tilt_deg,
                   "epicondylar_width_mm": bone.cube.length_mm},
        "methods": {m: {k: v for k, v in s.items() if not k.startswith("_")} for m, s in per_method.items()},
        "method_difference": diff,
        "bias_corrected": bias_corrected,
        "bias_corrected_variants": variants,
        "thesis": {"table_3_2_signed_mean": THESIS_TABLE_3_2, "table_3_1_difference": THESIS_TABLE_3_1},
    }
    if smooth_sigma_s > 0 and ok_idx.size:
        t_ns = truth.exposure_ns[ok_idx]
        order = np.argsort(t_ns, kind="stable")
        sm = smooth_poses(t_ns[order], [ad[i].T_cam_from_bone for i in ok_idx[order]], sigma_s=smooth_sigma_s)
        est6 = np.array([Pose6.from_T_cam_from_bone(T).as_array() for T in sm])
        dtr, drot = pose_errors(est6, truth.pose6[ok_idx[order]])
        report["smoothed"] = {"method": "AD_AP", "sigma_s": smooth_sigma_s} | _summary(dtr, drot)
    per_frame = {"frame_indices": truth.frame_indices,
                 "methods": {m: (np.flatnonzero(s["_ok"]), s["_dtr"], s["_drot"]) for m, s in per_method.items()},
                 "bias": series[key]}
    return report, per_frame


def write_plots(per_frame: dict, out_dir: str | Path) -> list[Path]:
    """Per-frame signed errors (translation and rotation) of AD_AP, THI and bias-corrected AD_AP."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    idx = per_frame["frame_indices"]
    rows = [*per_frame["methods"].items(), ("AD_AP bias-corrected", per_frame["bias"])]
    fig, axes = plt.subplots(len(rows), 2, figsize=(11, 2.6 * len(rows)), sharex=True, squeeze=False)
    for r, (name, (sel, dtr, drot)) in enumerate(rows):
        x = idx[sel] if len(sel) else sel
        for c, (vals, unit) in enumerate(((dtr, "mm"), (drot, "deg"))):
            ax = axes[r, c]
            for k, lab in enumerate(_AXES):
                ax.plot(x, vals[:, k] if len(vals) else [], ".-", ms=3, lw=0.8, label=lab)
            ax.axhline(0.0, color="k", lw=0.5)
            ax.set_ylabel(f"{name}\n{'translation' if c == 0 else 'rotation'} error ({unit})")
            ax.grid(alpha=0.3)
            if r == 0:
                ax.legend(ncol=3, fontsize=8)
    for ax in axes[-1]:
        ax.set_xlabel("fluoroscopy frame (acquisition index)")
    fig.suptitle("MoCap-based initial pose minus truth (camera axes: y = out-of-plane)")
    fig.tight_layout()
    p = out / "init_errors.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return [p]


def _table(report: dict) -> str:
    lines = [f"session {report['session']}: {report['frames']} frames, camera from {report['camera']['source']}",
             f"{'':24}{'x_tr':>8}{'y_tr':>8}{'z_tr':>8}{'x_rt':>8}{'y_rt':>8}{'z_rt':>8}   (signed mean; mm, deg)"]

    def row(name, s):
        t = s.get("signed_translation_error_mm") or s["translation_error_mm"]
        r = s.get("signed_rotation_error_deg") or s["rotation_error_deg"]
        vals = [t[a] for a in _AXES] + [r[a] for a in _AXES]
        return f"{name:<24}" + "".join(f"{v:8.2f}" for v in vals) + f"   n={s['frames']}"

    for m, s in report["methods"].items():
        lines.append(row(m, s))
    lines.append(row("AD_AP bias-corrected", report["bias_corrected"]))
    th = report["thesis"]["table_3_2_signed_mean"]
    lines.append(f"{'thesis Table 3.2':<24}" + "".join(
        f"{v:8.2f}" for v in [*th["translation_mm"].values(), *th["rotation_deg"].values()]))
    d = report["method_difference"]
    lines.append(f"AD_AP vs THI: {d['translation_mm']:.2f} mm, rotation "
                 + ", ".join(f"{a} {d['rotation_deg'][a]:.2f}" for a in _AXES) + " deg "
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
    p.add_argument("--camera", default="auto", choices=("auto", "calibration", "truth"),
                   help="camera pose: the session's calibration if present (auto, default) or the truth")
    p.add_argument("--construction", default="midpoint", choices=CONSTRUCTIONS,
                   help="cube anchors: midpoint for both (default) or the thesis' p1 / midpoint mix")
    p.add_argument("--bone-axis", default="auto", choices=BONE_AXES,
                   help="bone-cube shaft axis: principal axis of the shaft part with fallback (auto, "
                        "default) or the RAS superior axis (the thesis)")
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
        a.session, camera=a.camera, construction=a.construction, bone_axis=a.bone_axis,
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
