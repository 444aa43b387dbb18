"""Calibration from a box trial (thesis 2.1.3): box markers from the C3D, their image positions from
an annotation file or found automatically, PnP, effective focal length, tube cluster.

The box is static during its trial, so every 3D marker is the per-axis median of its trajectory and
the image is the mean of the first frames (less quantum noise for the detector). The markers used
are those of the annotation file (auto-detection: ``box_markers`` of session.yaml, else every visible
marker that is not a tube marker).
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from fluo_calib.calibration_file import Calibration
from fluo_calib.detect import Discs, detect_discs, match_to_markers
from fluo_calib.intrinsics import FocalEstimate, estimate_focal_length
from fluo_calib.pnp import PnPResult, solve_pnp
from fluo_calib.tube import cluster_positions
from fluo_common.camera import Intrinsics

__all__ = ["BoxCalibration", "calibrate_box", "find_annotations", "read_annotations"]

_ANNOTATION_NAMES = ("annotations.yaml", "annotations.json", "annotations.csv", "box_annotations.yaml",
                     "box_annotations.json", "box_annotations.csv", "annotations_2d.csv", "annotations_2d.yaml",
                     "annotations_2d.json")


def read_annotations(path: str | Path) -> dict[str, np.ndarray]:
    """2D marker annotations ``{label: (u, v)}`` in px (column, row).

    Accepted: CSV with a header containing ``label``, ``u_px``, ``v_px`` (or ``u``/``x``/``col``,
    ``v``/``y``/``row``);
    YAML/JSON either ``{label: [u, v]}``, ``{markers: {label: [u, v]}}`` or a list of
    ``{label, u, v}``. Errors name the file and the entry.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such annotation file")
    out: dict[str, np.ndarray] = {}
    if path.suffix.lower() == ".csv":
        rows = list(csv.DictReader(path.read_text().splitlines()))
        for i, row in enumerate(rows):
            row = {k.strip().lower(): v for k, v in row.items() if k}
            lab = row.get("label") or row.get("marker") or row.get("name")
            u = next((row[k] for k in ("u_px", "u", "x", "col", "column") if row.get(k) not in (None, "")), None)
            v = next((row[k] for k in ("v_px", "v", "y", "row") if row.get(k) not in (None, "")), None)
            if lab is None or u is None or v is None:
                raise ValueError(f"{path}: row {i + 2}: needs columns label, u, v; got {sorted(row)}")
            out[lab.strip()] = np.array([float(u), float(v)])
        return out
    raw = json.loads(path.read_text()) if path.suffix.lower() == ".json" else yaml.safe_load(path.read_text())
    if isinstance(raw, dict):
        for key in ("markers", "annotations", "points", "points_px"):
            if isinstance(raw.get(key), (dict, list)):
                raw = raw[key]
                break
    items = raw.items() if isinstance(raw, dict) else None
    if items is None and isinstance(raw, list):
        items = []
        for i, e in enumerate(raw):
            if not isinstance(e, dict) or "label" not in e:
                raise ValueError(f"{path}: entry {i}: needs label, u, v")
            items.append((e["label"], [e.get("u", e.get("x")), e.get("v", e.get("y"))]))
    if items is None:
        raise ValueError(f"{path}: annotations must be a mapping label -> [u, v] or a list of {{label, u, v}}")
    for lab, uv in items:
        try:
            a = np.asarray(uv, float).reshape(2)
        except (TypeError, ValueError):
            raise ValueError(f"{path}: marker {lab!r}: expected [u, v], got {uv!r}") from None
        out[str(lab)] = a
    return out


def find_annotations(session) -> Path | None:
    """The annotation file of a box session: ``files.annotations`` in session.yaml, else a file with
    a conventional name in the session folder or ``annotations/``."""
    files = session.raw.get("files") or {}
    for key in ("annotations", "annotations_2d", "box_annotations"):
        if files.get(key):
            return (session.root / files[key]).resolve()
    for d in (session.root, session.root / "annotations"):
        for name in _ANNOTATION_NAMES:
            if (d / name).is_file():
                return d / name
    return None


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


def _box_image(series, n: int = 8) -> np.ndarray:
    k = min(n, int(series.n_frames))
    acc = np.zeros((series.rows, series.columns))
    for i in range(k):
        acc += np.asarray(series.frame(i), float)
    return acc / max(k, 1)


def calibrate_box(session, *, auto_detect: bool = False, robust: bool = True, estimate_focal: bool = True,
                  annotations: str | Path | None = None, max_focal_std: float = 0.003,
                  bead_diameter_mm: float = 7.0, refine_annotations: bool = True) -> BoxCalibration:
    """Calibrate the X-ray camera from a box session.

    Parameters
    ----------
    session : fluo_common.session.Session
        A ``kind: box`` session.
    auto_detect : bool
        Find the marker discs in the image and match them to the 3D markers instead of reading the
        annotation file.
    robust : bool
        RANSAC PnP (survives a wrong correspondence).
    estimate_focal : bool
        Estimate the effective focal length (true SID) when the box depth allows.
    annotations : path, optional
        Annotation file (default: :func:`find_annotations`).
    refine_annotations : bool
        Snap every click to the sub-pixel centre of the disc detected next to it (the click keeps
        the correspondence; ``method`` becomes ``annotations+refined``).

    Raises
    ------
    ValueError
        Missing annotations, too few markers, a degenerate box, a failed PnP (message says which).
    """
    from fluo_common.io.c3d import read_c3d
    from fluo_common.io.dicom import read_fluoro

    notes: list[str] = []
    trial = read_c3d(session.c3d_path)
    series = read_fluoro(session.fluoro_path)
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
    image = _box_image(series)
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
        ann = Path(annotations) if annotations is not None else find_annotations(session)
        if ann is None:
            raise ValueError(f"{session.root}: no annotation file (files.annotations in session.yaml, or "
                             f"annotations.csv/yaml/json); use --auto-detect to find the markers instead")
        pts2 = read_annotations(ann)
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
                    "tool": "fluo calibrate", "frames_averaged": min(8, int(series.n_frames)), "notes": notes},
    )
    return BoxCalibration(cal, res, focal, nominal, {k: pts3[k] for k in common}, {k: pts2[k] for k in common},
                          method, image, discs, notes)
