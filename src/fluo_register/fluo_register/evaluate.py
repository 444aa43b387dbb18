"""``fluo eval register SESSION``: 2D-3D registration against phantom truth (thesis 3.2.3, Fig. 3.6 / 3.7).

What it estimates uses only what a lab has: the session's calibration (``calibration.file`` or
``--calibration``; none is an error), the sync pairing and the markers at the paired pulse time (the
initializer's AD_AP poses, :func:`fluo_init.evaluate.lab_initial_poses`), the DICOM frames, the bone
model (``files.bone``) and, for the ``sm`` metric, segmentation masks (``--masks``: a bag recorded by
``fluo run --record``, whose ``/segment/mask`` the graph's segmentation node published, or a folder of
``<DICOM stem>_mask.png`` files, as ``fluo segment predict`` writes them; without it ``sm`` is not
evaluated, and says so).

Strategies (thesis 2.2.5; ``tracking`` is ours):

* ``reference``: ``--reference-starts`` (10) starts per frame, each DoF uniform in +-6.2 mm / +-4.2 deg
  about the TRUE pose (the thesis's protocol: perturbed manual registrations), Normal bounds;
* ``mocap_normal`` / ``mocap_large``: from the MoCap-based initial pose, Table 2.2's bounds;
* ``tracking``: the first frame from its initial pose, every next one from the registered poses of the
  last frames moved by the MoCap motion between the exposures, their medoid
  (:func:`fluo_register.optimise.consensus_tracking_start`), with the current initial pose's depth
  (:attr:`fluo_register.stream.StreamConfig.tracking_depth`); the frames, their gap and the fall-back to the
  initial pose are the node's (:func:`fluo_register.stream.tracking_history`), and so is the fall-back's
  correction of that pose (:attr:`fluo_register.stream.StreamConfig.tracking_fallback`, from this
  strategy's own earlier results, as ``mocap_online`` below); Normal bounds;
* ``mocap_corrected`` (ours, offline): a second pass of MoCap-Normal, each frame's initial pose corrected
  by the systematic offset between the OTHER frames' initial poses and their first-pass (MoCap-Normal)
  registrations flagged "good": the rigid bone-frame offset of :mod:`fluo_init.bias`, its component-wise
  median so that a few good-looking wrong results do not move it (:data:`fluo_register.stream.CORRECTION`,
  :func:`fluo_register.stream.corrected_start`). Leave-one-out, so no frame starts from its own result.
  What a lab would do with a recorded session: the realistic phantom's initial poses are off by a
  near-constant 5-9 deg about the bone's x axis and 2-8 deg about y (the anatomical frame's construction
  from the thigh markers), which a per-frame search from the raw pose has to undo each time
  (docs/registration.md, "Bias-corrected MoCap starts"). Uses only the lab's poses and flags, never the
  truth. The first pass runs (and is reported) also when ``mocap_normal`` was not asked for;
* ``mocap_online``: the registration node's ``start:=corrected``, the same correction learnt online from
  the frames before (this strategy's own results flagged "good"; the first frames start uncorrected).

What it reads from truth/, and only in ``_truth_for_comparison``: the true ``T_cam_from_bone`` of each
frame (matched by acquisition index) and the true camera's ``T_cam_from_mocap``, which carries the true
pose into the calibrated camera through the lab frame (the registration's frame; the calibration's own
error is reported beside it as ``camera_frame``), (1) to compare, (2) as the centre of the Reference
starts (that strategy is *defined* by the truth; the others never see it) and (3) as the pose
``--depth-scan`` scans about (:func:`depth_scan`, a diagnostic of the image signal, not an estimate).

Errors, per frame and DoF (signed; JSON reports mean absolute, SD, success rates):

* ``knee``: the result as a perturbation of the truth (:func:`fluo_register.optimise.perturbation_of`):
  translation of the model's rotation centre (near the knee) along the camera axes x (in-plane
  horizontal), y (out-of-plane), z (in-plane vertical) in mm, and the rotation vector about the bone
  axes in degrees. Success (issue 14): in-plane (x, z) <= 1 mm, out-of-plane <= 5 mm, each rotation
  <= 2 deg; strict (``strict_rate``, the band of issue 14's acceptance for Reference starts): in-plane
  <= 0.5 mm, out-of-plane <= 3 mm, each rotation <= 1 deg.
* ``pose6``: the thesis's own parameters, DiffDRR ``t_used`` (the bone-volume origin in the camera
  frame) and the ZXY Euler angles (alpha, beta, gamma = the thesis's x_rt, y_rt, z_rt), for
  comparison with its figures.

Each cell also counts the quality flags (``quality``) and, per flag, how many of those results succeeded
(``success_by_quality``; the table's last columns): what "good", "check" and "poor" are worth to a lab,
which sees the flag and not the truth.

Examples::

    fluo eval register runs/walk --frames 10 --json
    fluo eval register runs/walk --strategies mocap_normal,tracking --metrics sm --masks runs/pred
    fluo eval register runs/walk --metrics sm,sm+ned,ncc --masks runs/latest/walk.mcap
    fluo eval register runs/walk --frames 20 --plots runs/walk/plots
    fluo eval register runs/walk --bag runs/walk.mcap         # score what `fluo run --record` published
    fluo eval register runs/walk --depth-scan --frames 0 --exposure-ms 6   # where the image puts depth
    fluo eval register runs/walk --depth-scan --model-scale 1.005   # the depth a 0.5 % larger model costs
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from fluo_common.camera import Intrinsics
from fluo_common.session import Session, load_session
from fluo_common.transforms import Pose6, RigidTransform
from fluo_register.metrics import METRICS, parse_metric
from fluo_register.model import SessionModel, session_model
from fluo_register.optimise import (
    DEPTH_PROFILE_MM,
    RegisterConfig,
    Registrar,
    consensus_tracking_start,
    exposure_smear_px,
    perturb,
    perturbation_of,
)
from fluo_register.render import RenderModel
from fluo_register.stream import (
    StreamConfig,
    corrected_start,
    frame_metric_config,
    tracking_history,
    young_track_config,
)

__all__ = ["ACCEPTANCE", "DEFAULT_METRICS", "DEPTH_SCAN_MM", "STRATEGIES", "SUCCESS", "THESIS", "depth_scan",
           "evaluate_recording", "evaluate_session", "main", "write_plots"]

#: The node's tracking settings, which the ``tracking`` strategy follows.
TRACKING = StreamConfig(start="tracking")
#: What a Reference registration's depth prior pulls toward (``--reference-depth``).
REFERENCE_DEPTHS = ("start", "mocap")
#: Start strategies.
STRATEGIES = ("reference", "mocap_normal", "mocap_large", "tracking", "mocap_online", "mocap_corrected")
#: Success thresholds (issue 14): in-plane mm, out-of-plane mm, rotation deg.
SUCCESS = {"in_plane_mm": 1.0, "out_of_plane_mm": 5.0, "rotation_deg": 2.0}
#: The stricter band of issue 14's acceptance for Reference starts (the "strict" rate): in-plane mm,
#: out-of-plane mm, rotation deg.
ACCEPTANCE = {"in_plane_mm": 0.5, "out_of_plane_mm": 3.0, "rotation_deg": 1.0}
#: Reference start range (thesis 2.2.5): uniform per DoF.
REFERENCE_RANGE = {"translation_mm": 6.2, "rotation_deg": 4.2}
#: What the thesis and the paper it cites report (Figure 3.7's bars are given only as a figure).
THESIS = {
    "figure_3_7": "means and SDs per DoF are given only graphically; the text says: in-plane x, z similar for "
                  "MoCap-Normal and Reference; out-of-plane y and the three rotations larger errors and "
                  "variability for the MoCap conditions; Reference low SDs on every DoF",
    "tsai_2010_wems": {"in_plane_mm": 0.77, "out_of_plane_mm": 3.06, "rotation_deg": 1.13},
}
_DOF = ("x", "y", "z", "rx", "ry", "rz")
#: The metrics an evaluation compares unless told (``--metrics``).
DEFAULT_METRICS = ("wems", "ned", "ncc", "gc")


def _masks_from_bag(path: Path) -> dict[int, np.ndarray]:
    """``/segment/mask`` of a bag recorded by ``fluo run --record`` (what the graph's segmentation node
    published), by acquisition index (:func:`fluo_common.io.recorded.segment_masks_from_bag`)."""
    from fluo_common.io.recorded import segment_masks_from_bag

    try:
        out = segment_masks_from_bag(path)
    except ValueError as exc:
        raise ValueError(f"--masks {exc}") from None
    if not out:
        raise ValueError(f"--masks {path}: the bag has no /segment/mask message")
    return out


def _load_masks(session: Session, masks_dir: Path) -> dict[int, np.ndarray]:
    """Segmentation masks by acquisition index: ``/segment/mask`` of an MCAP bag (:func:`_masks_from_bag`)
    or the ``<DICOM stem>_mask.png`` files of a folder (frames without one are left out)."""
    from PIL import Image

    from fluo_common.io.dicom import read_fluoro

    if masks_dir.suffix == ".mcap" and masks_dir.is_file():
        return _masks_from_bag(masks_dir)
    series = read_fluoro(session.fluoro_path)
    if not masks_dir.is_dir():
        raise ValueError(f"--masks {masks_dir}: no such folder or bag")
    out = {}
    for k, f in enumerate(series.files):
        p = masks_dir / f"{Path(f).stem}_mask.png"
        if p.is_file():
            out[int(series.acquisition_indices[k])] = np.asarray(Image.open(p)) > 0
    if not out:
        raise ValueError(f"--masks {masks_dir}: no <DICOM stem>_mask.png file for the session's frames")
    return out


def _projection_equivalent(points_mm: np.ndarray, K_true: Intrinsics, T_true: RigidTransform, K: Intrinsics,
                           T_guess: RigidTransform) -> RigidTransform:
    """The pose that projects ``points_mm`` (bone frame, shape (N, 3)) through ``K`` where ``K_true`` at
    ``T_true`` projects them: what a perfect registration finds in a calibrated camera that is not the
    true one (least squares over the points' pixel positions, from ``T_guess``)."""
    from scipy.optimize import least_squares
    from scipy.spatial.transform import Rotation

    from fluo_common.camera import project_points

    seen = project_points(points_mm, K_true, T_true)
    ok = np.all(np.isfinite(seen), axis=1)
    pts, seen = points_mm[ok], seen[ok]

    def pose(p):
        return RigidTransform(Rotation.from_rotvec(p[:3]).as_matrix() @ T_guess.R, T_guess.t_mm + p[3:],
                              T_guess.to_frame, T_guess.from_frame)

    def residual(p):
        return (project_points(pts, K, pose(p)) - seen).ravel()

    return pose(least_squares(residual, np.zeros(6), x_scale=np.r_[1e-3, 1e-3, 1e-3, 1.0, 1.0, 1.0],
                              xtol=1e-12, ftol=1e-12).x)


def _truth_for_comparison(session: Session, acq: list[int], T_cam_from_mocap: RigidTransform,
                          intrinsics: Intrinsics, points_mm: np.ndarray, centre_mm: np.ndarray
                          ) -> tuple[dict[int, RigidTransform], dict]:
    """The answer key: the true femur pose of frames ``acq`` (acquisition indices), in the frame of
    ``files.bone``, carried into the *calibrated* camera through the lab (MoCap) frame, and what the
    calibration's own error does to it. The only function that reads truth.

    The registration works in the camera the lab calibrated; the phantom's truth is in the true camera.
    The two differ by the calibration's error (on a realistic phantom chiefly the principal point, which
    the box calibration does not estimate: 0.56 and 1.03 px off the image centre with seed 5 at scale
    0.25, absorbed by a 0.07 deg turn of the solved camera). The true ``T_cam_from_bone`` read as is in
    the calibrated camera is therefore not the pose the image shows there: scored that way, the seed-5
    frames carried an in-plane error of x -0.52, z +1.17 mm at the knee that no registration could
    remove, beyond the 1 mm success band. Scored in the lab frame, ``T_calcam_from_bone =
    T_calcam_from_mocap T_truecam_from_mocap^-1 T_truecam_from_bone``, the registration is judged
    against the truth honestly (what a lab gets is the bone in its lab frame), and the calibration's share
    is reported beside it: ``floor_knee``, the error of the pose a perfect registration would find in the
    calibrated camera (:func:`_projection_equivalent`; with ``--sid-error-pct`` chiefly depth).

    Parameters
    ----------
    session : Session
    acq : list of int
    T_cam_from_mocap : RigidTransform
        The calibrated camera of the trial (the registration's).
    intrinsics : Intrinsics
        The calibrated intrinsics at the frames' size.
    points_mm : ndarray, shape (N, 3)
        Bone points (``files.bone`` frame) for the projection-equivalent pose.
    centre_mm : ndarray, shape (3,)
        The knee centre the errors are measured at.

    Returns
    -------
    poses : dict
        ``T_cam_from_bone`` (calibrated camera) by acquisition index.
    camera_frame : dict
        ``error_vs_truth_mm`` / ``error_vs_truth_deg`` of the calibrated camera; ``focal_error_percent``, its
        focal length (the SID over the pixel spacing) against the true one, in percent (a phantom's
        ``--sid-error-pct`` kept by a calibration that does not estimate the focal length); ``floor_knee`` (mean over
        the frames, signed) and ``floor_knee_max_abs``: the perfect registration's error at the knee (x, y,
        z mm along the camera axes, rotations deg about the bone axes); ``as_is_knee``: the true pose read
        as is minus the answer key (the error the comparison in the true camera put on every frame).
    """
    from fluo_common.truth import load_truth

    if not session.has_truth:
        raise ValueError(f"{session.root}: no truth/ folder; `fluo eval register` compares with a phantom's "
                         "truth (fluo phantom OUT --kind walk)")
    truth = load_truth(session.root)
    if session.bone_path is not None and session.bone_path.name.lower().endswith((".stl", ".ply", ".obj")):
        raise ValueError(f"{session.root / 'session.yaml'}: files.bone is a mesh; evaluate with the volume "
                         "(files.bone: bone/femur.nii.gz)")
    pos = {int(k): i for i, k in enumerate(truth.frame_indices)}
    missing = [k for k in acq if k not in pos]
    if missing:
        raise ValueError(f"{session.root}: truth has no pose for acquisition indices {missing[:5]}")
    K_true = truth.intrinsics
    if (K_true.width_px, K_true.height_px) != (intrinsics.width_px, intrinsics.height_px):
        K_true = K_true.scaled(intrinsics.width_px / K_true.width_px)
    cal_from_true = T_cam_from_mocap @ truth.T_cam_from_mocap.inverse()  # calibrated cam <- true cam
    key, floor, as_is = {}, [], []
    for k in acq:
        raw = truth.T_cam_from_bone_at(pos[k])
        key[k] = cal_from_true @ raw
        best = _projection_equivalent(points_mm, K_true, raw, intrinsics, key[k])
        floor.append(perturbation_of(best, key[k], centre_mm))
        as_is.append(perturbation_of(raw, key[k], centre_mm))
    dt, dr = T_cam_from_mocap.distance_to(truth.T_cam_from_mocap)
    floor, as_is = np.array(floor), np.array(as_is)
    focal_pct = 100.0 * (intrinsics.fx_px - K_true.fx_px) / K_true.fx_px
    return key, {"error_vs_truth_mm": round(float(dt), 4), "error_vs_truth_deg": round(float(dr), 5),
                 "focal_error_percent": round(float(focal_pct), 3),
                 "floor_knee": dict(zip(_DOF, np.round(floor.mean(0), 3).tolist(), strict=True)),
                 "floor_knee_max_abs": dict(zip(_DOF, np.round(np.abs(floor).max(0), 3).tolist(), strict=True)),
                 "as_is_knee": dict(zip(_DOF, np.round(as_is.mean(0), 3).tolist(), strict=True))}


def _comparison_geometry(session: Session, intrinsics: Intrinsics, shape: tuple[int, int]
                         ) -> tuple[Intrinsics, np.ndarray, np.ndarray]:
    """What every comparison with the answer key needs: the calibrated intrinsics at the frames' size
    ``shape`` (rows, columns), the rotation centre of ``files.bone``'s model (the knee point the errors
    are measured at, bone frame, mm) and about 4000 of its bone points, shape (N, 3), for
    :func:`_truth_for_comparison`."""
    from fluo_common.io.volume import read_volume

    K = intrinsics
    if (K.height_px, K.width_px) != tuple(shape):
        K = K.scaled(shape[1] / K.width_px)
    bone_volume = read_volume(session.bone_path)
    centre = RenderModel.from_volume(bone_volume).centre_mm
    ijk = np.argwhere(np.asarray(bone_volume.data) > 0.5)
    points = bone_volume.voxel_to_bone(ijk[:: max(1, len(ijk) // 4000)].astype(float))
    return K, centre, points


def _errors(T: RigidTransform, T_true: RigidTransform, centre_mm: np.ndarray) -> dict[str, np.ndarray]:
    knee = perturbation_of(T, T_true, centre_mm)
    a = Pose6.from_T_cam_from_bone(T).as_array()
    b = Pose6.from_T_cam_from_bone(T_true).as_array()
    rot = (np.degrees(a[:3] - b[:3]) + 180.0) % 360.0 - 180.0
    return {"knee": knee, "pose6": np.concatenate([a[3:] - b[3:], rot])}


def _success(knee: np.ndarray, band: dict = SUCCESS) -> bool:
    """Within ``band`` (:data:`SUCCESS`, :data:`ACCEPTANCE`): knee errors (x, y, z mm; rx, ry, rz deg)."""
    return bool(max(abs(knee[0]), abs(knee[2])) <= band["in_plane_mm"]
                and abs(knee[1]) <= band["out_of_plane_mm"]
                and np.max(np.abs(knee[3:])) <= band["rotation_deg"])


def _failure_cause(reg: Registrar, fixed: dict, T_result: RigidTransform, T_true: RigidTransform) -> dict:
    """Why a registration missed the success band: the metric or the search.

    The truth is touched here only to compare (an evaluation's answer key): both poses are scored the
    same way (:meth:`fluo_register.optimise.Registrar.score`, the metric at the fine scale). ``metric``:
    the metric rates the wrong result at least as well as the true pose, so no search could have found
    the truth with it; ``search``: the truth scores better, the search stopped in a local minimum.
    """
    result_score = reg.score(fixed, T_result)
    truth_score = reg.score(fixed, T_true)
    return {"result_score_fine": round(result_score, 5), "truth_score_fine": round(truth_score, 5),
            "failure_cause": "metric" if result_score <= truth_score else "search"}


def _rate(flags: list) -> float | None:
    return round(float(np.mean(flags)), 4) if flags else None


def _cell_summary(rows: list[dict]) -> dict:
    if not rows:
        return {"registrations": 0}
    knee = np.array([r["error_knee"] for r in rows])
    p6 = np.array([r["error_pose6"] for r in rows])
    ok = np.array([r["success"] for r in rows])
    frames = sorted({r["index"] for r in rows})
    per_frame_ok = [np.mean([r["success"] for r in rows if r["index"] == f]) for f in frames]
    in_view = [r["success"] for r in rows if r.get("knee_in_view") == 1.0]
    in_box = [r["success"] for r in rows if r.get("truth_in_bounds")]
    return {
        "registrations": len(rows), "frames": len(frames),
        "mean_abs_error_knee": dict(zip(_DOF, np.round(np.mean(np.abs(knee), 0), 3).tolist(), strict=True)),
        "sd_error_knee": dict(zip(_DOF, np.round(np.std(knee, 0), 3).tolist(), strict=True)),
        "mean_abs_error_pose6": dict(zip(("tx", "ty", "tz", "alpha", "beta", "gamma"),
                                         np.round(np.mean(np.abs(p6), 0), 3).tolist(), strict=True)),
        "success_rate": round(float(ok.mean()), 4),
        # what a lab keeps: the results whose knee lies whole in the field of view (RegisterConfig's check)
        "knee_in_view": len(in_view),
        "success_rate_knee_in_view": _rate(in_view),
        "strict_rate": round(float(np.mean([r["strict"] for r in rows])), 4),
        "frames_all_starts_succeeded": round(float(np.mean([v == 1.0 for v in per_frame_ok])), 4),
        "s_per_registration": round(float(np.mean([r["time_s"] for r in rows])), 3),
        "evals_per_registration": round(float(np.mean([r["n_evals"] for r in rows])), 1),
        "quality": {q: int(sum(r["quality"] == q for r in rows)) for q in ("good", "check", "poor", "failed")},
        # what each flag is worth: the successes among the results flagged so (a lab sees the flag, not the truth)
        "success_by_quality": {q: int(sum(bool(r["success"]) for r in rows if r["quality"] == q))
                               for q in ("good", "check", "poor")},
        "on_bound": int(sum(bool(r["on_bound"]) for r in rows)),
        # the starts whose search box holds the truth, and the successes among them: a start outside its
        # box cannot succeed within the bounds, whatever the metric and the search
        "truth_in_bounds": len(in_box),
        "success_truth_in_bounds": int(sum(bool(v) for v in in_box)),
        "success_rate_truth_in_bounds": _rate(in_box),
        # of the misses: the metric preferred the wrong pose, or the search stopped short of the truth
        "failure_cause": {c: int(sum(r.get("failure_cause") == c for r in rows)) for c in ("metric", "search")},
    }


def _smear_by_index(lab, K: Intrinsics, centre: np.ndarray, exposure_ms: float | None) -> dict[int, np.ndarray]:
    """Each frame's smear (px, :func:`exposure_smear_px`) from the MoCap initial poses of its neighbours and
    their pulse times, by acquisition index; empty without an exposure time."""
    from fluo_common.camera import project_points

    if exposure_ms is None:
        return {}
    if not exposure_ms >= 0:
        raise ValueError(f"--exposure-ms must be >= 0, got {exposure_ms}")
    order = np.argsort(lab.acquisition_indices)
    acq = np.asarray(lab.acquisition_indices)[order]
    t_s = np.asarray(lab.pulse_times_ns, float)[order] * 1e-9
    uv = np.full((len(acq), 2), np.nan)
    for i, j in enumerate(order):
        e = lab.estimates[j]
        if e.ok:
            uv[i] = project_points(centre[None], K, e.T_cam_from_bone)[0]
    return {int(k): exposure_smear_px(t_s, uv, i, exposure_ms * 1e-3) for i, k in enumerate(acq)}


def evaluate_session(session_path: str | Path, *, calibration: str | Path | None = None,
                     strategies: tuple[str, ...] = STRATEGIES,
                     metrics: tuple[str, ...] = DEFAULT_METRICS,
                     frames: int | None = 10, masks: str | Path | None = None, reference_starts: int = 10,
                     seed: int = 0, progress: bool = True,
                     exposure_ms: float | None = None,
                     reference_depth: str = "start", model_scale: float = 1.0) -> tuple[dict, list[dict]]:
    """Run the evaluation; returns ``(report, rows)`` (rows: one per registration, for the plots).

    Parameters
    ----------
    session_path : path
        A phantom walk session with a calibration.
    calibration : path, optional
        Instead of the session's ``calibration.file``.
    strategies, metrics : tuple of str
        Subsets of :data:`STRATEGIES` and :data:`fluo_register.metrics.METRICS`.
    frames : int or None
        The first N frames with an initial pose (consecutive, so tracking tracks); None = all.
    masks : path, optional
        Segmentation masks for ``sm`` (module docstring).
    reference_starts : int
        Starts per frame of the Reference strategy.
    seed : int
        Random seed of the Reference starts.
    reference_depth : {"start", "mocap"}
        What the depth prior of a Reference registration pulls toward: the perturbed start's depth (the
        default, the thesis's protocol: a registration that knows nothing but its start) or the frame's
        MoCap initial pose's (what the graph has for every frame). Which is better depends on the MoCap
        depth's error (docs/registration.md, "Tracking from three frames").
    exposure_ms : float, optional
        The fluoroscope's exposure time: each frame's renderings are smeared by the bone's image motion
        during it (the rotation centre at the neighbouring frames' MoCap initial poses,
        :func:`fluo_register.optimise.exposure_smear_px`); None: no smear.
    model_scale : float
        Register a bone model this many times as large about its rotation centre
        (:meth:`fluo_register.render.RenderModel.scaled`; 1, the default: as given): how far the results'
        depth follows a segmentation's scale error (docs/registration.md, "The bone model's scale is the
        depth"). The answer key is the truth, unscaled.
    """
    from fluo_common.io.dicom import read_fluoro
    from fluo_init.evaluate import lab_initial_poses

    _check_model_scale(model_scale)
    if reference_depth not in REFERENCE_DEPTHS:
        raise ValueError(f"--reference-depth must be one of {', '.join(REFERENCE_DEPTHS)}; got {reference_depth!r}")
    for s in strategies:
        if s not in STRATEGIES:
            raise ValueError(f"--strategies: {s!r} is not one of {', '.join(STRATEGIES)}")
    for m in metrics:
        parse_metric(m)
    session = load_session(session_path)
    if session.kind != "walk":
        raise ValueError(f"{session.root / 'session.yaml'}: field 'kind' is {session.kind!r}; "
                         "`fluo eval register` needs a walk session")
    notes = []
    metrics = tuple(metrics)
    mask_by_index = _load_masks(session, Path(masks)) if masks is not None else {}
    if any("sm" in parse_metric(m) for m in metrics) and not mask_by_index:
        metrics = tuple(m for m in metrics if "sm" not in parse_metric(m))
        notes.append("sm not evaluated: it needs segmentation masks (--masks DIR of <DICOM stem>_mask.png)")
    lab = lab_initial_poses(session, calibration=calibration)
    series = read_fluoro(session.fluoro_path)
    pos = {int(k): i for i, k in enumerate(series.acquisition_indices)}
    usable = [(int(k), e) for k, e in zip(lab.acquisition_indices, lab.estimates, strict=True) if e.ok]
    unused = list(lab.unused) + [{"acquisition_index": int(k), "reason": e.reason}
                                 for k, e in zip(lab.acquisition_indices, lab.estimates, strict=True) if not e.ok]
    if frames is not None:
        usable = usable[: int(frames)]
    if not usable:
        raise ValueError(f"{session.root}: no frame has an initial pose (see unused_frames)")
    # errors and Reference starts about one centre for every metric: that of files.bone's model
    models: dict[str, SessionModel] = {}
    K, centre, points = _comparison_geometry(session, lab.intrinsics, series.frame(pos[usable[0][0]]).shape)
    # the metric's lengths for the frames' pixels (as the registration node's: RegisterStream's pixel_mm)
    metric_config = frame_metric_config(float(np.mean(session.pixel_spacing_mm)), lab.intrinsics, K)
    # the answer key: compared with, and the centre of the Reference starts (module docstring)
    answer_key, camera_frame = _truth_for_comparison(session, [k for k, _ in usable], lab.T_cam_from_mocap,
                                                     K, points, centre)
    smear = _smear_by_index(lab, K, centre, exposure_ms)
    rng = np.random.default_rng(seed)
    registrars = {}
    rows: list[dict] = []
    t_start = time.perf_counter()
    total = len(usable) * sum(reference_starts if s == "reference" else 1 for s in strategies) * len(metrics)
    done = 0
    prev: dict[str, dict[int, tuple]] = {}
    #: (initial, registered, quality) by (strategy, metric) and frame: what corrected starts learn from
    #: (mocap_corrected from mocap_normal's first pass; mocap_online and tracking from their own results)
    pairs: dict[tuple[str, str], dict[int, tuple]] = {}

    def registrar(metric: str, bounds: str) -> tuple[Registrar, SessionModel]:
        if metric not in models:
            models[metric] = scaled_session_model(session_model(session, metric), model_scale)
        if (metric, bounds) not in registrars:
            registrars[(metric, bounds)] = Registrar(models[metric].model, K,
                                                     RegisterConfig(metric=metric, bounds=bounds),
                                                     metric_config=metric_config)
        return registrars[(metric, bounds)], models[metric]

    def register_one(k, metric, strategy, reg, smodel, image, mask, fixed, T0, prior_from, extra=None):
        nonlocal done
        res = reg.register(image, smodel.to_model(T0), mask=mask, fixed=fixed, depth_prior_from=prior_from)
        if res.ok:  # back to files.bone's frame
            res = replace(res, T_cam_from_bone=smodel.to_bone(res.T_cam_from_bone), T_start=T0)
        done += 1
        row = {"index": k, "strategy": strategy, "metric": metric, "ok": res.ok,
               "quality": res.quality, "time_s": res.time_s, "n_evals": res.n_evals,
               "on_bound": list(res.on_bound), "score": res.score,
               "depth_halfwidth_mm": res.quality_basis.get("depth_halfwidth_mm"),
               "depth_vertex_mm": res.quality_basis.get("depth_vertex_mm"),
               "knee_in_view": res.quality_basis.get("knee_in_view"),
               "smear_px": fixed["fine"].smear_px} | (extra or {})
        start_err = _errors(T0, answer_key[k], centre)["knee"]
        row["start_error_knee"] = start_err.round(3).tolist()
        # does the search box about the start hold the truth? (a miss from outside it is the start's)
        row["truth_in_bounds"] = reg.holds(smodel.to_model(answer_key[k]), smodel.to_model(T0))
        if res.ok:
            e = _errors(res.T_cam_from_bone, answer_key[k], centre)
            row |= {"error_knee": e["knee"].round(4).tolist(), "error_pose6": e["pose6"].round(4).tolist(),
                    "success": _success(e["knee"]), "strict": _success(e["knee"], ACCEPTANCE)}
            if not row["success"]:
                row |= _failure_cause(reg, fixed, smodel.to_model(res.T_cam_from_bone),
                                      smodel.to_model(answer_key[k]))
        rows.append(row)
        if progress:
            print(f"\r[{done}/{total}] frame {k} {metric} {strategy}: "
                  f"{'ok' if row.get('success') else 'miss'} {res.time_s:.2f} s",
                  end="", file=sys.stderr, flush=True)
        return res

    first = [s for s in strategies if s != "mocap_corrected"]
    if "mocap_corrected" in strategies and "mocap_normal" not in first:
        first.append("mocap_normal")  # the second pass learns from the first (module docstring)
        notes.append("mocap_normal run as the first pass of mocap_corrected")
        total += len(usable) * len(metrics)

    def frames_and_metrics():
        """(index, initial estimate, image, mask, metric) of every frame and metric to register."""
        for k, est in usable:
            image = series.frame(pos[k])
            mask = mask_by_index.get(k)
            for metric in metrics:
                if "sm" not in parse_metric(metric) or mask is not None:
                    yield k, est, image, mask, metric

    for k, est, image, mask, metric in frames_and_metrics():
        for strategy in first:
            reg, smodel = registrar(metric, "large" if strategy == "mocap_large" else "normal")
            fixed = reg.prepare(image, mask=mask, smear_px=smear.get(k))
            history = None
            if strategy == "reference":
                starts = []
                for _ in range(reference_starts):
                    x0 = np.concatenate([rng.uniform(-1, 1, 3) * REFERENCE_RANGE["translation_mm"],
                                         rng.uniform(-1, 1, 3) * REFERENCE_RANGE["rotation_deg"]])
                    starts.append(perturb(answer_key[k], x0, centre))
            elif strategy == "tracking" and (history := tracking_history(
                    prev.get(metric, {}), k, TRACKING.tracking_max_gap, TRACKING.tracking_window)):
                starts = [consensus_tracking_start(history, est.T_cam_from_bone, centre_mm=centre,
                                                   depth_from_init=TRACKING.tracking_depth == "init")]
            elif strategy == "mocap_online" or (strategy == "tracking" and TRACKING.corrects_initial_pose):
                # the node's start:=corrected (and tracking's fallback), from the frames before
                starts = [corrected_start(pairs.get((strategy, metric), {}), k, est.T_cam_from_bone)[0]]
            else:
                starts = [est.T_cam_from_bone]
            if strategy == "tracking":  # the node's settings for a young track (young_track_config)
                cfg = young_track_config(reg.config, TRACKING, len(history or []))
                if cfg != reg.config:
                    reg = Registrar(smodel.model, K, cfg, metric_config=metric_config)
            prior_from = (smodel.to_model(est.T_cam_from_bone)
                          if strategy == "reference" and reference_depth == "mocap" else None)
            for T0 in starts:
                res = register_one(k, metric, strategy, reg, smodel, image, mask, fixed, T0, prior_from)
                if strategy == "tracking":
                    prev.setdefault(metric, {})[k] = (est.T_cam_from_bone, res)
                if res.ok and strategy != "reference":  # Reference starts come from the answer key
                    pairs.setdefault((strategy, metric), {})[k] = (est.T_cam_from_bone, res.T_cam_from_bone,
                                                                   res.quality)
    if "mocap_corrected" in strategies:
        # the second pass: each frame's initial pose corrected by the offset the OTHER frames' first-pass
        # registrations flagged good show (leave-one-out, a robust rigid offset; module docstring)
        for k, est, image, mask, metric in frames_and_metrics():
            reg, smodel = registrar(metric, "normal")
            fixed = reg.prepare(image, mask=mask, smear_px=smear.get(k))
            T0, n_pairs = corrected_start(pairs.get(("mocap_normal", metric), {}), k, est.T_cam_from_bone)
            register_one(k, metric, "mocap_corrected", reg, smodel, image, mask, fixed, T0, None,
                         {"correction_pairs": n_pairs})
    if progress:
        print(file=sys.stderr)
    strategies = tuple(first) + (("mocap_corrected",) if "mocap_corrected" in strategies else ())
    cells = {s: {m: _cell_summary([r for r in rows if r["strategy"] == s and r["metric"] == m and r["ok"]])
                 for m in metrics} for s in strategies}
    failed = [r for r in rows if not r["ok"]]
    report = {
        "session": str(session.root), "frames": len(usable), "frame_indices": [k for k, _ in usable],
        "unused_frames": unused, "camera": lab.camera, "strategies": list(strategies), "metrics": list(metrics),
        "success_thresholds": SUCCESS, "strict_thresholds": ACCEPTANCE, "reference_range": REFERENCE_RANGE,
        "reference_depth": reference_depth, "model_scale": float(model_scale),
        "table": cells,
        "failed_registrations": len(failed), "notes": notes, "thesis": THESIS, "camera_frame": camera_frame,
        "wall_s": round(time.perf_counter() - t_start, 1), "euler_order": "ZXY",
        "models": {m: sm.source for m, sm in models.items()}, "exposure_ms": exposure_ms,
    }
    return report, rows


def _check_model_scale(factor: float) -> None:
    if not (isinstance(factor, (int, float)) and np.isfinite(factor) and factor > 0):
        raise ValueError(f"--model-scale: the model scale must be a positive number, got {factor!r}")


def scaled_session_model(smodel: SessionModel, factor: float) -> SessionModel:
    """``smodel`` with its bone ``factor`` times as large about the rotation centre
    (:meth:`fluo_register.render.RenderModel.scaled`); itself for 1."""
    if float(factor) == 1.0:
        return smodel
    return replace(smodel, model=smodel.model.scaled(factor))


#: Depth offsets of ``--depth-scan`` along the viewing ray, mm (the depth profile's).
DEPTH_SCAN_MM = DEPTH_PROFILE_MM


def depth_scan(session_path: str | Path, *, calibration: str | Path | None = None,
               metric: str = RegisterConfig.metric,
               frames: int | None = 10, exposure_ms: float | None = None,
               offsets_mm: tuple[float, ...] = DEPTH_SCAN_MM, progress: bool = True,
               model_scale: float = 1.0) -> dict:
    """Where each frame's image alone puts depth, with every other DoF right: the metric along the viewing
    ray through the rotation centre at the answer key, the other five DoFs re-optimised at each depth
    (:meth:`fluo_register.optimise.Registrar.depth_profile`; no depth prior).

    A diagnostic of the image signal, not a registration: it starts at the truth, so it tells a depth that
    the image does not determine (or determines with a bias: the bone model's error, the motion smear, a
    rendering blur) from one the search fails to find. ``vertex_mm`` is the depth error a free depth would
    end with; frames are split by whether a smear was applied (``smeared``: at least
    :attr:`fluo_register.metrics.MetricConfig.smear_min_px`).

    Parameters
    ----------
    session_path, calibration
        As :func:`evaluate_session`'s.
    metric : str
        One of :data:`fluo_register.metrics.METRICS` but ``sm`` (default ``gc``, the registration's).
    frames : int or None
        The first N frames with an initial pose; None = all.
    exposure_ms : float, optional
        Smear the renderings as :func:`evaluate_session` does.
    offsets_mm : tuple of float
        Depth offsets along the ray (mm; positive away from the source).
    model_scale : float
        Scan with the bone model this many times as large (:func:`evaluate_session`'s); the scan still
        starts at the (unscaled) answer key, so the vertex is the depth the scale error costs.

    Returns
    -------
    dict
        ``frames`` (per frame: ``index``, ``smear_px``, ``smeared``, the profile's ``offsets_mm``,
        ``costs``, ``others``, ``vertex_mm``, ``best_offset_mm``) and ``summary`` per group (``all``,
        ``sharp``, ``smeared``): ``n``, ``vertex_mean_mm``, ``vertex_sd_mm``, ``vertex_median_mm`` (a flat
        profile's vertex lies far out: the median is the robust summary), ``within_3mm`` (vertices
        within the strict band's 3 mm), ``no_minimum`` (profiles without a depth minimum in the range).
    """
    from fluo_common.io.dicom import read_fluoro
    from fluo_init.evaluate import lab_initial_poses

    _check_model_scale(model_scale)
    if "sm" in parse_metric(metric):
        raise ValueError(f"--depth-scan needs an image metric, not {metric!r} (sm needs masks)")
    session = load_session(session_path)
    if session.kind != "walk":
        raise ValueError(f"{session.root / 'session.yaml'}: field 'kind' is {session.kind!r}; "
                         "`fluo eval register --depth-scan` needs a walk session")
    lab = lab_initial_poses(session, calibration=calibration)
    series = read_fluoro(session.fluoro_path)
    pos = {int(k): i for i, k in enumerate(series.acquisition_indices)}
    usable = [int(k) for k, e in zip(lab.acquisition_indices, lab.estimates, strict=True) if e.ok]
    if frames is not None:
        usable = usable[: int(frames)]
    if not usable:
        raise ValueError(f"{session.root}: no frame has an initial pose")
    K, centre, points = _comparison_geometry(session, lab.intrinsics, series.frame(pos[usable[0]]).shape)
    metric_config = frame_metric_config(float(np.mean(session.pixel_spacing_mm)), lab.intrinsics, K)
    answer_key, _ = _truth_for_comparison(session, usable, lab.T_cam_from_mocap, K, points, centre)
    smear = _smear_by_index(lab, K, centre, exposure_ms)
    smodel = scaled_session_model(session_model(session, metric), model_scale)
    reg = Registrar(smodel.model, K, RegisterConfig(metric=metric), metric_config=metric_config)
    rows = []
    for i, k in enumerate(usable):
        fixed = reg.prepare(series.frame(pos[k]), smear_px=smear.get(k))
        prof = reg.depth_profile(fixed, smodel.to_model(answer_key[k]), offsets_mm)
        applied = fixed["fine"].smear_px
        rows.append({"index": k, "smear_px": [round(float(v), 3) for v in applied],
                     "smeared": bool(np.hypot(*applied) > 0)} | prof)
        if progress:
            v = prof["vertex_mm"]
            print(f"\r[{i + 1}/{len(usable)}] frame {k}: vertex {'none' if v is None else f'{v:+.2f} mm'}",
                  end="", file=sys.stderr, flush=True)
    if progress:
        print(file=sys.stderr)

    def group(rs):
        v = np.array([r["vertex_mm"] for r in rs if r["vertex_mm"] is not None], float)
        return {"n": len(rs), "vertex_mean_mm": round(float(v.mean()), 3) if v.size else None,
                "vertex_sd_mm": round(float(v.std()), 3) if v.size else None,
                "vertex_median_mm": round(float(np.median(v)), 3) if v.size else None,
                "within_3mm": int(np.sum(np.abs(v) <= ACCEPTANCE["out_of_plane_mm"])),
                "no_minimum": len(rs) - int(v.size)}

    return {"session": str(session.root), "metric": metric, "exposure_ms": exposure_ms,
            "model_scale": float(model_scale), "offsets_mm": list(offsets_mm), "frames": rows,
            "summary": {"all": group(rows), "sharp": group([r for r in rows if not r["smeared"]]),
                        "smeared": group([r for r in rows if r["smeared"]])}}


def _depth_scan_table(report: dict) -> str:
    lines = [f"depth scan at the answer key, {report['metric']} (vertex: where the image alone puts depth, mm, "
             "positive away from the source)" + _scale_note(report), "frame  smear px  vertex mm  costs at " +
             " ".join(f"{d:+.0f}" for d in report["offsets_mm"])]
    for r in report["frames"]:
        v = "   none" if r["vertex_mm"] is None else f"{r['vertex_mm']:+7.2f}"
        lines.append(f"{r['index']:5d}  {np.hypot(*r['smear_px']):8.2f}  {v:>9s}  "
                     + " ".join(f"{c:.4f}" for c in r["costs"]))
    for name, g in report["summary"].items():
        if g["n"]:
            mean = "-" if g["vertex_mean_mm"] is None else (f"{g['vertex_mean_mm']:+.2f} +- {g['vertex_sd_mm']:.2f} "
                                                            f"(median {g['vertex_median_mm']:+.2f})")
            lines.append(f"{name:8s} n={g['n']:3d}  vertex {mean} mm  within 3 mm {g['within_3mm']} of {g['n']}"
                         + (f"  no minimum {g['no_minimum']}" if g["no_minimum"] else ""))
    return "\n".join(lines)


def evaluate_recording(session_path: str | Path, bag: str | Path, *, calibration: str | Path | None = None
                       ) -> tuple[dict, list[dict]]:
    """Score what the graph published: the ``/register/pose`` (and ``/init/pose``) of a ``fluo run --record``
    bag against the same answer key and bands as :func:`evaluate_session`; nothing is registered here.

    Parameters
    ----------
    session_path : path
        The phantom walk session the graph ran on.
    bag : path
        Its MCAP recording.
    calibration : path, optional
        Instead of the session's ``calibration.file`` (the camera the graph used).

    Returns
    -------
    report : dict
        ``registered`` (frames with a ``/register/pose``), ``success_rate`` / ``strict_rate`` and
        ``mean_abs_error_knee`` of the registered poses, the same of the initial poses they started from
        (``init``), ``not_registered`` (frames with an ``/init/pose`` and no ``/register/pose``) and
        ``misses`` (registered frames outside the success band).
    rows : list of dict
        One per registered frame: ``index``, ``error_knee``, ``success``, ``strict`` and the initial
        pose's ``init_error_knee`` / ``init_success``.
    """
    from fluo_common.io.dicom import read_fluoro
    from fluo_common.io.recorded import poses_from_bag
    from fluo_init.evaluate import lab_initial_poses

    session = load_session(session_path)
    registered = poses_from_bag(bag, "/register/pose")
    inits = poses_from_bag(bag, "/init/pose")
    if not registered:
        raise ValueError(f"--bag {bag}: the bag has no /register/pose message (was the registration node in "
                         "the run, and the bag recorded with --record?)")
    lab = lab_initial_poses(session, calibration=calibration)
    series = read_fluoro(session.fluoro_path)
    K, centre, points = _comparison_geometry(session, lab.intrinsics, (series.rows, series.columns))
    acq = sorted(set(registered) | set(inits))
    answer_key, camera_frame = _truth_for_comparison(session, acq, lab.T_cam_from_mocap, K, points, centre)
    rows = []
    for k in sorted(registered):
        e = _errors(registered[k][1].relabel(to_frame="cam"), answer_key[k], centre)["knee"]
        row = {"index": k, "error_knee": e.round(4).tolist(), "success": _success(e),
               "strict": _success(e, ACCEPTANCE)}
        if k in inits:
            ei = _errors(inits[k][1].relabel(to_frame="cam"), answer_key[k], centre)["knee"]
            row |= {"init_error_knee": ei.round(4).tolist(), "init_success": _success(ei)}
        rows.append(row)

    def cell(errors: list, ok: list, strict: list | None = None) -> dict:
        a = np.abs(np.array(errors))
        out = {"n": len(errors), "success_rate": round(float(np.mean(ok)), 4),
               "mean_abs_error_knee": dict(zip(_DOF, np.round(a.mean(0), 3).tolist(), strict=True))}
        return out | ({"strict_rate": round(float(np.mean(strict)), 4)} if strict is not None else {})

    with_init = [r for r in rows if "init_error_knee" in r]
    report = {
        "session": str(session.root), "bag": str(bag), "camera": lab.camera,
        "success_thresholds": SUCCESS, "strict_thresholds": ACCEPTANCE,
        "registered": len(rows), "initial_poses": len(inits),
        "register": cell([r["error_knee"] for r in rows], [r["success"] for r in rows], [r["strict"] for r in rows]),
        "init": cell([r["init_error_knee"] for r in with_init], [r["init_success"] for r in with_init])
        if with_init else {"n": 0},
        "not_registered": sorted(set(inits) - set(registered)),
        "misses": [r["index"] for r in rows if not r["success"]],
        "camera_frame": camera_frame, "euler_order": "ZXY",
    }
    return report, rows


def _recording_table(report: dict) -> str:
    lines = [f"session {report['session']}, bag {report['bag']}: {report['registered']} /register/pose, "
             f"{report['initial_poses']} /init/pose",
             f"{'poses':<10}{'n':>4}{'x':>7}{'y':>7}{'z':>7}{'rx':>7}{'ry':>7}{'rz':>7}{'succ':>7}{'strict':>7}"
             "   (mean |error| at the knee: mm, deg)"]
    for name in ("register", "init"):
        c = report[name]
        if not c.get("n"):
            continue
        e = c["mean_abs_error_knee"]
        strict = f"{c['strict_rate']:7.2f}" if "strict_rate" in c else f"{'-':>7}"
        lines.append(f"{name:<10}{c['n']:>4}" + "".join(f"{e[k]:7.2f}" for k in _DOF)
                     + f"{c['success_rate']:7.2f}{strict}")
    lines.append(f"outside the success band: {report['misses'] or 'none'}; initial pose but no registered "
                 f"pose: {report['not_registered'] or 'none'}")
    return "\n".join(lines)


def write_plots(report: dict, rows: list[dict], out_dir: str | Path) -> list[Path]:
    """Figure 3.6 analogue (per-frame signed errors per DoF, one panel per DoF, each strategy x metric)
    and Figure 3.7 analogue (mean +- SD of the absolute errors per DoF per condition)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    conds = [(s, m) for s in report["strategies"] for m in report["metrics"]]
    metrics = list(report["metrics"])
    colour = {m: plt.get_cmap("tab10")(i % 10) for i, m in enumerate(metrics)}  # the same in both figures
    band = [SUCCESS["in_plane_mm"], SUCCESS["out_of_plane_mm"], SUCCESS["in_plane_mm"], *[SUCCESS["rotation_deg"]] * 3]
    units = ["mm"] * 3 + ["deg"] * 3
    names = ["x in-plane", "y out-of-plane", "z in-plane", "rot x (bone)", "rot y (bone)", "rot z (bone)"]
    fig, axes = plt.subplots(2, 3, figsize=(15, 8))
    for d, ax in enumerate(axes.ravel()):
        for c, (s, m) in enumerate(conds):
            v = [r["error_knee"][d] for r in rows if r["ok"] and r["strategy"] == s and r["metric"] == m]
            ax.scatter(np.full(len(v), c) + np.random.default_rng(c).uniform(-0.2, 0.2, len(v)), v, s=6,
                       color=colour[m])
        ax.axhspan(-band[d], band[d], color="g", alpha=0.1)
        ax.set_xticks(range(len(conds)), [f"{s}\n{m}" for s, m in conds], fontsize=6, rotation=90)
        ax.set_title(f"{names[d]} ({units[d]})")
        ax.grid(alpha=0.3)
    fig.suptitle("Registration errors per frame (cf. thesis Fig. 3.6); green: success band")
    fig.tight_layout()
    p1 = out / "register_errors.png"
    fig.savefig(p1, dpi=100)
    plt.close(fig)
    # Figure 3.7 analogue: one panel per DoF, the strategies along x, one bar per metric in the metric's
    # colour (the same colour in every panel and in the per-frame figure), the success band dashed.
    strategies = list(report["strategies"])
    width = 0.8 / max(len(metrics), 1)
    t = THESIS["tsai_2010_wems"]
    tsai = [t["in_plane_mm"], t["out_of_plane_mm"], t["in_plane_mm"], *[t["rotation_deg"]] * 3]
    fig, axes = plt.subplots(2, 3, figsize=(16, 8.5))
    for d, ax in enumerate(axes.ravel()):
        for i, m in enumerate(metrics):
            xs, mean, sd = [], [], []
            for j, s in enumerate(strategies):
                cell = report["table"][s][m]
                if cell.get("registrations"):
                    xs.append(j + (i - (len(metrics) - 1) / 2) * width)
                    mean.append(cell["mean_abs_error_knee"][_DOF[d]])
                    sd.append(cell["sd_error_knee"][_DOF[d]])
            ax.bar(xs, mean, width, yerr=sd, capsize=2, color=colour[m], label=m if d == 0 else None)
        ax.axhline(band[d], color="g", ls="--", lw=1, label="success band" if d == 0 else None)
        ax.axhline(tsai[d], color="k", ls=":", lw=1,
                   label="Tsai 2010 (WEMS, cadaver): 0.77 mm, 3.06 mm, 1.13 deg" if d == 0 else None)
        ax.set_xticks(range(len(strategies)), [s.replace("_", "\n") for s in strategies], fontsize=8)
        ax.set_title(f"{names[d]} ({units[d]})")
        ax.set_ylabel("mean |error| +- SD")
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3, axis="y")
    fig.suptitle("Registration errors by condition (cf. thesis Fig. 3.7, whose bars are given only graphically)",
                 y=0.995)
    fig.legend(loc="upper center", bbox_to_anchor=(0.5, 0.965), fontsize=8, ncol=len(metrics) + 2)
    fig.tight_layout(rect=(0, 0, 1, 0.925))
    p2 = out / "register_summary.png"
    fig.savefig(p2, dpi=100)
    plt.close(fig)
    return [p1, p2]


def _scale_note(report: dict) -> str:
    s = float(report.get("model_scale", 1.0))
    return "" if s == 1.0 else f"; the bone model scaled x{s:g} (--model-scale)"


def _table(report: dict) -> str:
    lines = [f"session {report['session']}: {report['frames']} frames, camera from {report['camera']['file']}"
             + _scale_note(report),
             f"{'strategy':<16}{'metric':<7}{'n':>4}{'x':>7}{'y':>7}{'z':>7}{'rx':>7}{'ry':>7}{'rz':>7}"
             f"{'succ':>7}{'strict':>7}{'in box':>8}{'s/reg':>7}{'evals':>7}{'miss:metric/search':>20}"
             f"{'good':>9}{'check':>10}{'poor':>10}   (mean |error| at the knee: mm, deg; in box: succeeded/"
             "starts whose search box holds the truth; per flag: succeeded/flagged)"]
    for s, by in report["table"].items():
        for m, c in by.items():
            if not c.get("registrations"):
                lines.append(f"{s:<16}{m:<7}   0")
                continue
            e = c["mean_abs_error_knee"]
            lines.append(f"{s:<16}{m:<7}{c['registrations']:>4}" + "".join(f"{e[k]:7.2f}" for k in _DOF)
                         + f"{c['success_rate']:7.2f}{c['strict_rate']:7.2f}"
                         + f"{c['success_truth_in_bounds']:>4}/{c['truth_in_bounds']:<3}{c['s_per_registration']:7.2f}"
                         + f"{c['evals_per_registration']:7.0f}"
                         + f"{c['failure_cause']['metric']:>14}/{c['failure_cause']['search']:<5}"
                         + "".join(f"{c['success_by_quality'][q]:>6}/{c['quality'][q]:<3}"
                                   for q in ("good", "check", "poor")))
    t = THESIS["tsai_2010_wems"]
    lines.append(f"Tsai 2010 (WEMS): in-plane {t['in_plane_mm']} mm, out-of-plane {t['out_of_plane_mm']} mm, "
                 f"{t['rotation_deg']} deg")
    cf = report.get("camera_frame")
    if cf:
        f, o = cf["floor_knee"], cf["as_is_knee"]
        lines.append(f"errors in the lab frame; calibrated camera vs true: {cf['error_vs_truth_mm']:.2f} mm, "
                     f"{cf['error_vs_truth_deg']:.3f} deg, focal length {cf['focal_error_percent']:+.2f} %; "
                     "a perfect registration's error (calibration floor): "
                     f"x {f['x']:+.2f}, y {f['y']:+.2f}, z {f['z']:+.2f} mm; the truth read as is in the "
                     f"calibrated camera: x {o['x']:+.2f}, y {o['y']:+.2f}, z {o['z']:+.2f} mm")
    lines += report["notes"]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="fluo eval register", description=__doc__.split("\n\n")[0],
        epilog=__doc__[__doc__.index("Examples::"):].replace("Examples::", "examples:"),
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("session", help="phantom walk session (with truth/ and a calibration)")
    p.add_argument("--calibration", help="calibration file instead of the session's calibration.file")
    p.add_argument("--strategies", default=",".join(STRATEGIES),
                   help=f"comma-separated, of {', '.join(STRATEGIES)} (default all)")
    p.add_argument("--metrics", default=None,
                   help=f"comma-separated, of {', '.join(METRICS)} (default {','.join(DEFAULT_METRICS)}; sm needs "
                        f"--masks; --depth-scan takes the first, default {RegisterConfig.metric}, the registration's)")
    p.add_argument("--frames", type=int, default=10,
                   help="the first N frames with an initial pose (default 10; 0 = all)")
    p.add_argument("--masks", help="segmentation masks for sm: a bag of `fluo run --record` (its /segment/mask) "
                                   "or a folder of <DICOM stem>_mask.png files")
    p.add_argument("--reference-starts", type=int, default=10, help="starts per frame of Reference (default 10)")
    p.add_argument("--seed", type=int, default=0, help="seed of the Reference starts (default 0)")
    p.add_argument("--reference-depth", choices=REFERENCE_DEPTHS, default="start",
                   help="what the depth prior of a Reference registration pulls toward: the perturbed start "
                        "(default, the thesis's protocol) or the frame's MoCap initial pose (the graph has one "
                        "for every frame)")
    p.add_argument("--exposure-ms", type=float, default=None, metavar="MS",
                   help="the fluoroscope's exposure time: smear each rendering by the bone's motion during it, "
                        "from the MoCap initial poses of the neighbouring frames (default: no smear; the "
                        "realistic phantom exposes 6 ms)")
    p.add_argument("--bag", metavar="RUN.mcap",
                   help="score the graph instead: the /register/pose (and /init/pose) a `fluo run --record` "
                        "recorded, against the same truth and bands; registers nothing (--strategies, "
                        "--metrics, --frames, --exposure-ms, --plots do not apply)")
    p.add_argument("--depth-scan", action="store_true",
                   help="a diagnostic instead of registrations: at each frame's answer key, the first metric along "
                        "the viewing ray with the other five DoFs re-optimised (depths -6..+6 mm), and where the "
                        "image alone puts depth (the parabola's vertex), sharp and smeared frames apart "
                        "(--metrics' first, --frames, --exposure-ms apply)")
    p.add_argument("--model-scale", type=float, default=1.0, metavar="S",
                   help="register (or scan) a bone model S times as large about its rotation centre: how far the "
                        "depth follows a segmentation's scale error (default 1: the model as given; 1.005 is "
                        "half a percent larger). The answer key stays the truth")
    p.add_argument("--json", action="store_true", help="print the JSON report instead of the table")
    p.add_argument("--out", help="also write the JSON report (with every registration) to this file")
    p.add_argument("--plots", help="write register_errors.png and register_summary.png to this folder")
    a = p.parse_args(argv)
    if a.bag:
        try:
            report, rows = evaluate_recording(a.session, a.bag, calibration=a.calibration)
        except ValueError as exc:
            print(f"fluo eval register: error: {exc}", file=sys.stderr)
            return 2
        if a.out:
            Path(a.out).write_text(json.dumps(report | {"frames": rows}, indent=2, default=float))
        print(json.dumps(report, indent=2, default=float) if a.json else _recording_table(report))
        return 0
    if a.depth_scan:
        try:
            metric = a.metrics.split(",")[0] if a.metrics else RegisterConfig.metric
            report = depth_scan(a.session, calibration=a.calibration, metric=metric,
                                frames=a.frames or None, exposure_ms=a.exposure_ms, progress=not a.json,
                                model_scale=a.model_scale)
        except ValueError as exc:
            print(f"fluo eval register: error: {exc}", file=sys.stderr)
            return 2
        if a.out:
            Path(a.out).write_text(json.dumps(report, indent=2, default=float))
        print(json.dumps(report, indent=2, default=float) if a.json else _depth_scan_table(report))
        return 0
    try:
        report, rows = evaluate_session(
            a.session, calibration=a.calibration, strategies=tuple(s for s in a.strategies.split(",") if s),
            metrics=tuple(m for m in a.metrics.split(",") if m) if a.metrics else DEFAULT_METRICS,
            frames=a.frames or None, masks=a.masks,
            reference_starts=a.reference_starts, seed=a.seed, progress=not a.json,
            exposure_ms=a.exposure_ms, reference_depth=a.reference_depth, model_scale=a.model_scale)
    except ValueError as exc:
        print(f"fluo eval register: error: {exc}", file=sys.stderr)
        return 2
    if a.plots:
        report["plots"] = [str(x) for x in write_plots(report, rows, a.plots)]
    if a.out:
        Path(a.out).write_text(json.dumps(report | {"registrations": rows}, indent=2, default=float))
    print(json.dumps(report, indent=2, default=float) if a.json else _table(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
