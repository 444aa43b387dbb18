"""``fluo calibrate BOX_SESSION``: camera calibration from a box trial (thesis 2.1.3).

Reads the box session (C3D box and tube markers, fluoroscopy image, nominal SID and pixel spacing),
takes the 2D marker positions from the session's annotation file, each click snapped to the centre
of the disc detected next to it (``--no-refine`` keeps the clicks; ``--auto-detect`` finds and
matches the discs with no annotation file at all), solves PnP (robust to a wrong correspondence),
estimates the effective focal length (true SID) when the box is deep enough, records the
tube-cluster positions, and writes the calibration file other sessions reference
(``calibration.file`` in their session.yaml).

Examples::

    fluo calibrate bags/sessions/box                       # writes bags/sessions/box/calibration.yaml
    fluo calibrate bags/sessions/box --auto-detect --json  # no annotation file needed
    fluo calibrate box --out calib/lab1.yaml --no-focal    # keep the nominal SID
    fluo calibrate --mayacam xr_calib_cam01.txt --json     # read an Autoscoper/XMALab camera file

JSON keys (stable): ``reprojection_px_mean``, ``reprojection_px_max``, ``calibration_file``,
``method``, ``rejected``, ``sid_nominal_mm``, ``sid_estimated_mm`` (null when the box is too shallow),
``focal_estimated``, ``focal_relative_std``, ``focal_candidate_sid_mm`` (the estimate even when
refused); with phantom truth also ``camera_position_error_mm`` (X-ray source position),
``camera_rotation_error_deg``, ``sid_true_mm`` and ``sid_error_percent``.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np
import yaml

from fluo_common.constants import BEAD_DIAMETER_MM

__all__ = ["find_annotations", "main", "read_annotations", "truth_errors"]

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


def truth_errors(session_root: Path, T_cam_from_mocap, *, sid_mm: float | None = None) -> dict:
    """Camera errors against phantom truth (only evaluation tools read ``truth/``)."""
    from fluo_common.truth import load_truth

    truth = load_truth(session_root)
    T_true = truth.T_cam_from_mocap
    pos_err = float(np.linalg.norm(T_true.inverse().t_mm - T_cam_from_mocap.inverse().t_mm))
    _, rot_err = T_true.distance_to(T_cam_from_mocap)
    out = {"camera_position_error_mm": pos_err, "camera_rotation_error_deg": rot_err}
    sid_true = getattr(truth, "sid_true_mm", None)
    if sid_true is not None:
        out["sid_true_mm"] = float(sid_true)
        if sid_mm is not None:
            out["sid_error_percent"] = 100.0 * (float(sid_mm) - float(sid_true)) / float(sid_true)
    return out


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="fluo calibrate", description=__doc__.split("\n\n")[0],
                                epilog=__doc__.split("\n\n", 1)[1],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("session", nargs="?", help="box session folder (or its session.yaml)")
    p.add_argument("--auto-detect", action="store_true", help="find the marker discs in the image (no annotation file)")
    p.add_argument("--annotations", help="2D annotation file (default: from session.yaml or the session folder)")
    p.add_argument("--out", help="calibration file to write (default: SESSION/calibration.yaml)")
    p.add_argument("--json", action="store_true", help="print the results as JSON")
    p.add_argument("--no-refine", action="store_true",
                   help="use the clicked annotation positions as they are (default: snap each to its disc centre)")
    p.add_argument("--no-robust", action="store_true", help="plain PnP on all correspondences (no RANSAC)")
    p.add_argument("--no-focal", action="store_true", help="do not estimate the focal length; keep the nominal SID")
    p.add_argument("--max-focal-std", type=float, default=0.003,
                   help="refuse the focal estimate above this relative standard error (default 0.003 = 0.3 %%)")
    p.add_argument("--bead-diameter-mm", type=float, default=BEAD_DIAMETER_MM,
                   help=f"diameter of the radio-opaque marker bead seen in the image (default {BEAD_DIAMETER_MM:g} mm)")
    p.add_argument("--plots", help="folder for a reprojection overlay PNG")
    p.add_argument("--mayacam", help="instead of a box: read an Autoscoper MayaCam 2.0 file and report it")
    return p


def _mayacam_report(path: str) -> dict:
    from fluo_calib.autoscoper import format_mayacam, parse_mayacam, read_mayacam

    cam = read_mayacam(path)
    text = Path(path).read_text()
    back = parse_mayacam(format_mayacam(cam))
    exact = bool(np.array_equal(back.T_cam_from_world.as_matrix(), cam.T_cam_from_world.as_matrix())
                 and np.array_equal(back.intrinsics.K, cam.intrinsics.K))
    i = cam.intrinsics
    return {"file": str(path), "width_px": i.width_px, "height_px": i.height_px, "fx_px": i.fx_px, "fy_px": i.fy_px,
            "cx_px": i.cx_px, "cy_px": i.cy_px, "source_position_mm": cam.source_position_mm.tolist(),
            "T_cam_from_world": cam.T_cam_from_world.as_matrix().tolist(), "round_trip_exact": exact,
            "round_trip_text_identical": format_mayacam(cam) == text}


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.mayacam:
        rep = _mayacam_report(args.mayacam)
        print(json.dumps(rep, indent=2) if args.json else
              f"{rep['file']}: {rep['width_px']}x{rep['height_px']} px, f = {rep['fx_px']:.2f}/{rep['fy_px']:.2f} px, "
              f"source at {np.round(rep['source_position_mm'], 2).tolist()} mm, "
              f"round trip exact: {rep['round_trip_exact']}")
        return 0
    if not args.session:
        raise ValueError("give a box session folder (or --mayacam FILE)")
    from fluo_calib.box import calibrate_box
    from fluo_calib.calibration_file import save_calibration
    from fluo_common.io.c3d import read_c3d
    from fluo_common.io.dicom import read_fluoro
    from fluo_common.session import load_session

    session = load_session(args.session)
    if session.kind != "box":
        print(f"fluo calibrate: warning: session kind is {session.kind!r}, not 'box'", file=sys.stderr)
    annotations_px = None
    if not args.auto_detect:
        ann = Path(args.annotations) if args.annotations is not None else find_annotations(session)
        if ann is None:
            raise ValueError(f"{session.root}: no annotation file (files.annotations in session.yaml, or "
                             f"annotations.csv/yaml/json); use --auto-detect to find the markers instead")
        annotations_px = read_annotations(ann)
    bc = calibrate_box(session, read_c3d(session.c3d_path), read_fluoro(session.fluoro_path),
                       annotations_px=annotations_px, auto_detect=args.auto_detect, robust=not args.no_robust,
                       estimate_focal=not args.no_focal, max_focal_std=args.max_focal_std,
                       bead_diameter_mm=args.bead_diameter_mm, refine_annotations=not args.no_refine)
    out = Path(args.out) if args.out else session.root / "calibration.yaml"
    save_calibration(bc.calibration, out)
    cal = bc.calibration
    rep = {
        "calibration_file": str(out), "method": bc.method, "markers": len(bc.points_px),
        "reprojection_px_mean": bc.pnp.mean_px, "reprojection_px_max": bc.pnp.max_px,
        "rejected": bc.pnp.rejected, "sid_nominal_mm": cal.sid_nominal_mm, "sid_estimated_mm": cal.sid_estimated_mm,
        "focal_estimated": cal.sid_estimated_mm is not None,
        "focal_relative_std": (bc.focal.f_std_px / bc.focal.f_px) if bc.focal is not None and bc.focal.f_px else None,
        "focal_candidate_sid_mm": (bc.focal.sid_mm(session.pixel_spacing_mm[1])
                                   if bc.focal is not None and np.isfinite(bc.focal.f_px) else None),
        "camera_position_mm": cal.T_mocap_from_cam.t_mm.tolist(), "notes": bc.notes,
    }
    if session.has_truth:
        rep.update(truth_errors(session.root, cal.T_cam_from_mocap, sid_mm=cal.sid_used_mm))
    if args.plots:
        from fluo_calib.plots import plot_box_reprojection

        plot_box_reprojection(bc, Path(args.plots) / "box_reprojection.png")
    if args.json:
        print(json.dumps(rep, indent=2, default=float))
    else:
        print(f"calibration written to {out} ({bc.method}, {rep['markers']} markers)")
        print(f"reprojection error: mean {rep['reprojection_px_mean']:.3f} px, max {rep['reprojection_px_max']:.3f} px"
              + (f"; rejected {', '.join(rep['rejected'])}" if rep["rejected"] else ""))
        if cal.sid_estimated_mm is not None:
            print(f"SID: nominal {cal.sid_nominal_mm:.1f} mm, estimated {cal.sid_estimated_mm:.1f} mm "
                  f"({100 * (cal.sid_nominal_mm / cal.sid_estimated_mm - 1):+.2f} % nominal error)")
        if "camera_position_error_mm" in rep:
            print(f"vs truth: source position {rep['camera_position_error_mm']:.3f} mm, "
                  f"rotation {rep['camera_rotation_error_deg']:.4f} deg")
        for n in bc.notes:
            print(f"note: {n}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
