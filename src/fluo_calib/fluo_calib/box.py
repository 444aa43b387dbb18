"""Calibration from a box trial (thesis 2.1.3): box markers from the C3D trial, their image positions
from the annotations or found automatically, PnP, effective focal length, tube cluster.

The box is static during its trial, so every 3D marker is the per-axis median of its trajectory and
the image is the mean of the first frames (less quantum noise for the detector). The markers used
are those annotated (auto-detection: ``box_markers`` of session.yaml, else every visible marker that
is not a tube marker).

This core takes data: the caller (``fluo calibrate``, :mod:`fluo_calib.cli`) reads the C3D, the
fluoroscopy series and the annotation file.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fluo_calib.calibration_file import Calibration
from fluo_calib.detect import Discs, detect_discs, match_to_markers
from fluo_calib.intrinsics import FocalEstimate, estimate_focal_length
from fluo_calib.pnp import PnPResult, solve_pnp
from fluo_calib.tube import cluster_positions
from fluo_common.camera import Intrinsics
from fluo_common.constants import BEAD_DIAMETER_MM

__all__ = ["FRAMES_AVERAGED", "BoxCalibration", "box_image", "calibrate_box"]

#: Frames of the box trial averaged into the calibration image.
FRAMES_AVERAGED = 8

@dataclass(frozen=True)
class BoxCalibration:
    """Everything :func:`calibrate_box` found (the calibration plus the evidence)."""

    calibration: Calibration
    pnp: PnPResult
    focal: FocalEstimate | None
    nominal: Intrinsics
    points_mocap_mm: dict[str, np.ndarray]
    points_px: dict[str, np.ndarray]
    method: str
    image: np.ndarray = field(repr=False)
    discs: Discs | None = None
    notes: list[str] = field(default_factory=list)


def _snap_to_discs(image, clicks: dict[str, np.ndarray], intr: Intrinsics, sid_mm: float,
                   bead_diameter_mm: float, gate_px: float | None = None) -> tuple[dict[str, np.ndarray], int]:
    """Replace each click by the sub-pixel centre of the disc detected next to it (a human click is
    good for the correspondence, not for the centre: ~1 px). Clicks with no disc within ``gate_px``
    (default: the largest expected bead radius) stay as they are."""
    r_lo = 0.5 * bead_diameter_mm * intr.fx_px / (0.95 * sid_mm)
    r_hi = 0.5 * bead_diameter_mm * intr.fx_px / (0.4 * sid_mm)
    gate = float(gate_px if gate_px is not None else max(3.0, r_hi))
    out, n = {}, 0
    for lab, uv in clicks.items():
        w = int(np.ceil(gate + 3 * r_hi))
        roi = (int(uv[0]) - w, int(uv[1]) - w, int(uv[0]) + w + 1, int(uv[1]) + w + 1)
        d = detect_discs(image, min_radius_px=max(1.5, 0.7 * r_lo), max_radius_px=1.3 * r_hi + 1, max_discs=6, roi=roi)
        j = None
        if len(d):
            dist = np.linalg.norm(d.centres_px - uv, axis=1)
            j = int(np.argmin(dist)) if dist.min() <= gate else None
        out[lab] = d.centres_px[j].copy() if j is not None else np.asarray(uv, float)
        n += j is not None
    return out, n


def box_image(series, n: int = FRAMES_AVERAGED) -> np.ndarray:
    """Mean of the first ``n`` frames of a static box trial, shape (rows, columns).

    Parameters
    ----------
    series : FluoroSeries
        Anything with ``n_frames``, ``rows``, ``columns`` and ``frame(i)``.
    n : int
    """
    k = min(n, int(series.n_frames))
    acc = np.zeros((series.rows, series.columns))
    for i in range(k):
        acc += np.asarray(series.frame(i), float)
    return acc / max(k, 1)


def calibrate_box(session, trial, series, *, annotations_px: dict[str, np.ndarray] | None = None,
                  auto_detect: bool = False, robust: bool = True, estimate_focal: bool = True,
                  max_focal_std: float = 0.003, bead_diameter_mm: float = BEAD_DIAMETER_MM,
                  refine_annotations: bool = True) -> BoxCalibration:
    """Calibrate the X-ray camera from a box trial (thesis 2.1.3).

    Parameters
    ----------
    session : fluo_common.session.Session
        A ``kind: box`` session (SID, pixel spacing, tube and box marker labels; its paths name the
        files in messages).
    trial : fluo_common.io.c3d.C3DTrial
        The box trial's markers (mm).
    series : fluo_common.io.dicom.FluoroSeries
        The box trial's fluoroscopy; the mean of its first :data:`FRAMES_AVERAGED` frames is used.
    annotations_px : dict label -> ndarray (2,), optional
        Clicked 2D marker positions (column, row) in px (``fluo calibrate`` reads them from the
        session's annotation file). Needed unless ``auto_detect``.
    auto_detect : bool
        Find the marker discs in the image and match them to the 3D markers instead of using
        ``annotations_px``.
    robust : bool
        RANSAC PnP (survives a wrong correspondence).
    estimate_focal : bool
        Estimate the effective focal length (true SID) when the box depth allows.
    max_focal_std : float
        Refuse the focal estimate above this relative standard error.
    bead_diameter_mm : float
        Diameter of the radio-opaque bead seen in the image (sets the disc radii searched).
    refine_annotations : bool
        Snap every click to the sub-pixel centre of the disc detected next to it (the click keeps
        the correspondence; ``method`` becomes ``annotations+refined``).

    Returns
    -------
    BoxCalibration

    Raises
    ------
    ValueError
        No annotations, too few markers, a degenerate box, a failed PnP (message says which).
    """
    notes: list[str] = []
    nominal = Intrinsics.from_sid(sid_mm=session.sid_mm, pixel_spacing_mm=session.pixel_spacing_mm,
                                  width_px=int(series.columns), height_px=int(series.rows))
    if series.sid_mm is not None and abs(float(series.sid_mm) - session.sid_mm) > 0.5:
        notes.append(f"DICOM SID {series.sid_mm} mm differs from session sid_mm {session.sid_mm} mm; using the session")
    tube = set(session.tube_markers)
    declared = session.raw.get("box_markers")
    if declared:
        absent = [lab for lab in declared if lab not in trial.labels]
        if absent:
            notes.append(f"box markers declared in session.yaml but absent from the C3D: {', '.join(absent)}")
        labels = [lab for lab in declared if lab in trial.labels]
    else:
        labels = [lab for lab in trial.marker_labels if lab not in tube]
    pts3 = cluster_positions({lab: trial.marker(lab) for lab in labels}, labels)
    image = box_image(series)
    discs = None
    if auto_detect:
        method = "auto-detect"
        f = nominal.fx_px
        # rough radius range: beads between 0.4 and 0.95 of the SID from the source
        r_lo = 0.5 * bead_diameter_mm * f / (0.95 * session.sid_mm)
        r_hi = 0.5 * bead_diameter_mm * f / (0.4 * session.sid_mm)
        discs = detect_discs(image, min_radius_px=max(1.5, 0.7 * r_lo), max_radius_px=1.3 * r_hi + 1,
                             max_discs=3 * max(len(pts3), 4))
        if len(discs) < 4:
            raise ValueError(f"{session.fluoro_path}: found only {len(discs)} marker discs in the box image")
        m = match_to_markers(pts3, discs, nominal, gate_px=max(8.0, r_hi))
        if not m.ok:
            raise ValueError(f"{session.fluoro_path}: could not match detected discs to the box markers: {m.reason}")
        if m.ambiguous:
            notes.append("marker matching is ambiguous (symmetric box layout?): check the result")
        pts2 = m.pairs
    else:
        method = "annotations"
        if annotations_px is None:
            raise ValueError(f"{session.root}: no annotations given (files.annotations in session.yaml, or "
                             f"annotations.csv/yaml/json); use --auto-detect to find the markers instead")
        pts2 = {str(k): np.asarray(v, float).reshape(2) for k, v in annotations_px.items()}
        unknown = [lab for lab in pts2 if lab not in pts3]
        if unknown:
            notes.append(f"annotated markers not visible in the C3D, ignored: {', '.join(unknown)}")
        if refine_annotations:
            pts2, n_ref = _snap_to_discs(image, pts2, nominal, session.sid_mm, bead_diameter_mm)
            method = "annotations+refined"
            notes.append(f"{n_ref} of {len(pts2)} clicks refined to the detected disc centre")
    common = [lab for lab in pts2 if lab in pts3]
    P = np.array([pts3[lab] for lab in common], float).reshape(-1, 3)
    p = np.array([pts2[lab] for lab in common], float).reshape(-1, 2)
    res = solve_pnp(P, p, nominal, labels=common, robust=robust)
    if not res.ok:
        raise ValueError(f"{session.root}: PnP failed: {res.reason}")
    if res.rejected:
        notes.append(f"robust PnP rejected {', '.join(res.rejected)} as wrong correspondences")
    intr = nominal
    focal = None
    sid_est = None
    if estimate_focal:
        inl = res.inliers
        focal = estimate_focal_length(P[inl], p[inl], nominal, res.T_cam_from_mocap, max_relative_std=max_focal_std)
        if focal.ok:
            sid_est = focal.sid_mm(session.pixel_spacing_mm[1])
            intr = nominal.with_sid(sid_mm=sid_est, pixel_spacing_mm=session.pixel_spacing_mm)
            res2 = solve_pnp(P, p, intr, labels=common, robust=robust)
            if res2.ok:
                res = res2
        else:
            notes.append(f"focal length not estimated: {focal.reason}")
    tube_labels = list(session.tube_markers)
    tube_pos = cluster_positions({lab: trial.marker(lab) for lab in tube_labels if lab in trial.labels}, tube_labels)
    missing = [lab for lab in tube_labels if lab not in tube_pos]
    if missing:
        notes.append(f"tube markers not seen in the box trial: {', '.join(missing)} (camera updates will be refused)")
    reproj = {"mean_px": res.mean_px, "max_px": res.max_px, "per_marker_px": res.per_marker(),
              "rejected": res.rejected, "n_markers": len(common)}
    focal_d = {"estimated": bool(focal is not None and focal.ok)}
    if focal is not None:
        focal_d.update({"f_px": focal.f_px, "f_std_px": focal.f_std_px, "f_nominal_px": focal.f_nominal_px,
                        "relative_error": focal.relative_error, "reason": focal.reason})
    cal = Calibration(
        intrinsics=intr, T_cam_from_mocap=res.T_cam_from_mocap, sid_nominal_mm=float(session.sid_mm),
        sid_estimated_mm=sid_est, pixel_spacing_mm=tuple(session.pixel_spacing_mm), tube_labels=tuple(tube_labels),
        tube_positions_mm={k: v for k, v in tube_pos.items()}, reprojection=reproj, focal=focal_d,
        provenance={"box_session": str(session.root), "trial": session.trial, "method": method,
                    "tool": "fluo calibrate", "frames_averaged": min(FRAMES_AVERAGED, int(series.n_frames)),
                    "notes": notes},
    )
    return BoxCalibration(cal, res, focal, nominal, {k: pts3[k] for k in common}, {k: pts2[k] for k in common},
                          method, image, discs, notes)
