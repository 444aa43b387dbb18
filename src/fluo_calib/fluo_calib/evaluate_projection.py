"""``fluo eval projection SESSION``: projection check of the camera calibration (thesis 2.1.4, 3.1.2).

The session's camera is its calibration file moved with the tube cluster (T_cc) and with the focal
length of the session's SID; MoCap markers (every marker except the tube cluster), interpolated to
each frame's exposure pulse, are projected into the frames and compared with the marker discs found
there.

Examples::

    fluo eval projection bags/sessions/pendulum --json
    fluo eval projection pendulum --plots runs/proj        # fig3_3_trajectories.png, fig3_4_overlay.png
    fluo eval projection walk --calibration box/calibration.yaml --offset-ms 0

JSON keys (stable): ``error_px_mean``, ``error_px_min``, ``error_px_max``, ``error_mm_mean``
(detector mm = px x pixel spacing, as the thesis reports), ``frames``; also ``error_px_sd``,
``error_mm_object_mean`` (at the marker's depth), ``matches``, ``tube_rms_mm``, ``tube_moved_mm``,
``sid_used_mm``, ``per_frame``. With phantom truth also the camera's errors against the true camera
(``camera_position_error_mm``, ``camera_rotation_error_deg``, ``sid_error_percent``): read in
``_truth_for_comparison`` only, after the check is made; nothing else here reads truth/.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from fluo_common.constants import BEAD_DIAMETER_MM, NS_PER_MS

__all__ = ["main", "run_check"]


def run_check(session, *, calibration: str | None = None, offset_ms: float = 0.0, labels: list[str] | None = None,
              bead_diameter_mm: float = BEAD_DIAMETER_MM, search_px: float = 60.0, max_frames: int | None = None,
              sid_model: str = "ratio"):
    """Returns (report dict, ProjectionReport, series)."""
    from fluo_calib.calibration_file import find_calibration_file, load_calibration
    from fluo_calib.projection import projection_check
    from fluo_calib.session_camera import camera_for_session
    from fluo_calib.temporal import pair_frames_to_pulses
    from fluo_common.io.c3d import read_c3d
    from fluo_common.io.dicom import read_fluoro
    from fluo_common.io.pulses import session_pulse_times

    trial = read_c3d(session.c3d_path)
    cal_path, notes = (Path(calibration), []) if calibration else find_calibration_file(session)
    cam = camera_for_session(session, trial, calibration=load_calibration(cal_path), sid_model=sid_model,
                             notes=notes)
    series = read_fluoro(session.fluoro_path)
    pulses = session_pulse_times(session, trial)
    pf = pair_frames_to_pulses(np.asarray(series.frame_times_ns, np.int64), pulses)
    pos = [i for i in range(series.n_frames) if pf[i] >= 0]
    if max_frames is not None:
        pos = pos[: int(max_frames)]
    tube = set(session.tube_markers) | set(cam.calibration.tube_labels)
    use = labels or [lab for lab in trial.marker_labels if lab not in tube]
    markers = {lab: trial.marker(lab) for lab in use}
    t = np.array([pulses[pf[i]] for i in pos], np.int64) + round(offset_ms * NS_PER_MS)
    intr = cam.intrinsics
    if (intr.width_px, intr.height_px) != (series.columns, series.rows):
        intr = intr.scaled(series.columns / intr.width_px)
    rep = projection_check(series.frame, pos, [int(series.acquisition_indices[i]) for i in pos], t,
                           trial.frame_times_ns(), markers, intr, cam.T_cam_from_mocap,
                           marker_diameter_mm=bead_diameter_mm, search_px=search_px,
                           pixel_spacing_mm=float(session.pixel_spacing_mm[1]), sid_mm=cam.sid_mm)
    out = rep.summary()
    out.update({
        "sid_used_mm": cam.sid_mm, "sid_nominal_mm": session.sid_mm, "markers": use,
        "tube_rms_mm": None if cam.tube is None else cam.tube.rms_mm,
        "tube_moved_mm": None if cam.tube is None else cam.tube.moved_mm,
        "tube_moved_deg": None if cam.tube is None else cam.tube.moved_deg,
        "notes": cam.notes,
    })
    if session.has_truth:
        out.update(_truth_for_comparison(session, cam))
    return out, rep, series


def _truth_for_comparison(session, cam) -> dict:
    """The answer key: the calibrated camera's position / rotation / SID errors against the phantom's
    true camera. The only function that reads truth."""
    from fluo_calib.cli import truth_errors

    return truth_errors(session.root, cam.T_cam_from_mocap, sid_mm=cam.sid_mm)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="fluo eval projection", description=__doc__.split("\n\n")[0],
                                epilog=__doc__.split("\n\n", 1)[1],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("session", help="session folder (pendulum, box or walk) with calibration.file in session.yaml")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.add_argument("--plots", help="folder for fig3_3_trajectories.png and fig3_4_overlay.png")
    p.add_argument("--calibration", help="calibration file to use instead of the session's")
    p.add_argument("--offset-ms", type=float, default=0.0,
                   help="exposure instant = pulse + this (ms), e.g. the offset `fluo eval sync` found (default 0)")
    p.add_argument("--marker", action="append", help="marker label to check (repeatable; default all but the tube)")
    p.add_argument("--bead-diameter-mm", type=float, default=BEAD_DIAMETER_MM,
                   help=f"radio-opaque bead diameter (default {BEAD_DIAMETER_MM:g} mm)")
    p.add_argument("--search-px", type=float, default=60.0, help="search half-window around each projection (px)")
    p.add_argument("--max-frames", type=int, help="check only the first N paired frames")
    p.add_argument("--sid-model", choices=("offset", "ratio"), default="ratio",
                   help="how the calibration's SID error carries over to another SID (default ratio)")
    args = p.parse_args(argv)
    from fluo_common.session import load_session

    session = load_session(args.session)
    out, rep, series = run_check(session, calibration=args.calibration, offset_ms=args.offset_ms, labels=args.marker,
                                 bead_diameter_mm=args.bead_diameter_mm, search_px=args.search_px,
                                 max_frames=args.max_frames, sid_model=args.sid_model)
    if args.plots:
        from fluo_calib.plots import plot_overlay, plot_trajectories

        d = Path(args.plots)
        plot_trajectories(rep, d / "fig3_3_trajectories.png")
        best = max(rep.frames, key=lambda f: len(f.errors_px), default=None)
        if best is not None:
            pos = int(np.flatnonzero(np.asarray(series.acquisition_indices) == best.index)[0])
            plot_overlay(series.frame(pos), best, d / "fig3_4_overlay.png")
        out["plots"] = [str(d / "fig3_3_trajectories.png"), str(d / "fig3_4_overlay.png")]
    if args.json:
        print(json.dumps(out, indent=2, default=float))
    else:
        print(f"{out['frames']} frames, {out['matches']} marker matches; SID used {out['sid_used_mm']:.1f} mm")
        print(f"projection error: mean {out['error_px_mean']:.2f} px ({out['error_mm_mean']:.2f} mm on the detector), "
              f"min {out['error_px_min']:.2f} px, max {out['error_px_max']:.2f} px")
        if out.get("tube_rms_mm") is not None:
            print(f"tube cluster: moved {out['tube_moved_mm']:.1f} mm / {out['tube_moved_deg']:.2f} deg, "
                  f"fit RMS {out['tube_rms_mm']:.3f} mm")
    return 0


if __name__ == "__main__":
    sys.exit(main())
