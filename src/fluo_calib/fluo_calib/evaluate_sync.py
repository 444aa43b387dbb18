"""``fluo eval sync PENDULUM_SESSION``: temporal-synchronisation assessment (thesis 2.1.2, 3.1.1).

Finds the pendulum marker in every fluoroscopy frame (Hough circles), pairs frames with the exposure
pulses of the C3D analog channel, reports pulse-vs-frame timing statistics, cross-correlates the
normalised vertical trajectories within +-50 ms, and estimates the exposure instant of every frame
(pulse time + a fitted common offset). With phantom truth it also reports the error of those
exposure instants: the true exposure instants are read in ``_truth_for_comparison`` only, after every
estimate is made, and only compared with.

Examples::

    fluo eval sync bags/sessions/pendulum --json
    fluo eval sync bags/sessions/pendulum --plots runs/sync      # fig3_1_sync.png, fig3_2_xcorr.png
    fluo eval sync pendulum --marker PEND --max-lag-ms 50

JSON keys (stable): ``timing_mean_ms``, ``timing_sd_ms``, ``timing_max_ms``, ``xcorr_peak_lag_ms``,
``xcorr_peak_r``, ``frames``; also ``exposure_offset_ms`` (applied to the exposure estimate only when
the fit explains the image height: ``exposure_offset_applied``, ``exposure_fit_r2``), ``pairs``,
``frames_without_pulse``, ``frames_without_marker``, ``signal`` / ``xcorr_signal`` (the MoCap signal
the image height was compared with: ``projected``, the marker's height projected with the session's
calibrated camera, when there is one, else ``mocap_z`` as in the thesis), ``xcorr_z_peak_lag_ms`` /
``xcorr_z_peak_r`` (always against MoCap Z); with truth ``exposure_time_error_ms_mean``,
``exposure_time_error_ms_max``, ``pulse_only_error_ms_mean`` (the error when the pulse time is taken
as the exposure instant).

Why the projected signal: the camera is never perfectly level, so the pendulum's horizontal swing
leaks into the image's vertical coordinate through the camera roll; against MoCap Z alone the
correlation drops (r ~ 0.7 on phantoms with a 3 deg roll) and its peak moves by 9-15 ms.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from fluo_common.constants import BEAD_DIAMETER_MM, NS_PER_MS

__all__ = ["assess_session", "main", "pendulum_marker"]


def pendulum_marker(session, trial, explicit: str | None = None) -> str:
    """The pendulum marker's label: ``explicit``, ``pendulum.marker`` in session.yaml, or the only
    non-tube marker of the C3D."""
    if explicit:
        if explicit not in trial.labels:
            raise KeyError(f"{trial.path}: no marker {explicit!r}; markers: {', '.join(trial.labels)}")
        return explicit
    pend = session.raw.get("pendulum") or {}
    if isinstance(pend, dict) and pend.get("marker"):
        return str(pend["marker"])
    cands = [lab for lab in trial.marker_labels if lab not in set(session.tube_markers)]
    if len(cands) != 1:
        raise ValueError(f"{trial.path}: cannot tell the pendulum marker among {', '.join(cands) or 'no markers'}; "
                         "use --marker LABEL")
    return cands[0]


def assess_session(session, *, marker: str | None = None, max_lag_ms: float = 50.0, use_calibration: bool = True,
                   bead_diameter_mm: float = BEAD_DIAMETER_MM, min_fit_r2: float = 0.98):
    """Run the whole assessment; returns (report dict, SyncAssessment, extras for plots)."""
    from fluo_calib.temporal import (
        SyncAssessment,
        cross_correlate,
        fit_exposure_offset,
        fit_r2,
        pair_frames_to_pulses,
        timing_statistics,
        track_marker,
    )
    from fluo_common.io.c3d import read_c3d
    from fluo_common.io.dicom import read_fluoro
    from fluo_common.io.pulses import session_pulse_times

    trial = read_c3d(session.c3d_path)
    label = pendulum_marker(session, trial, marker)
    pulses = session_pulse_times(session, trial)
    series = read_fluoro(session.fluoro_path)
    ftimes = np.asarray(series.frame_times_ns, np.int64)
    pf = pair_frames_to_pulses(ftimes, pulses)
    # bead radius range from the geometry: the marker between 0.4 and 0.95 of the SID from the source
    f_px = session.sid_mm / session.pixel_spacing_mm[1]
    r_lo = 0.5 * bead_diameter_mm * f_px / (0.95 * session.sid_mm)
    r_hi = 0.5 * bead_diameter_mm * f_px / (0.4 * session.sid_mm)
    track = track_marker((series.frame(i) for i in range(series.n_frames)),
                         min_radius_px=max(1.5, 0.7 * r_lo), max_radius_px=1.3 * r_hi + 1)
    timing = timing_statistics(ftimes, pulses, pf)
    paired = pf >= 0
    ts = np.where(paired, pulses[np.clip(pf, 0, None)], 0)
    h = np.where(paired, track.heights_px, np.nan)
    mt = trial.frame_times_ns()
    z = trial.marker(label)[:, 2]
    signal, sig_name = z, "mocap_z"
    notes = []
    if use_calibration and session.calibration_file is not None:
        try:
            from fluo_calib.calibration_file import load_calibration
            from fluo_calib.session_camera import camera_for_session
            from fluo_common.camera import project_points

            cam = camera_for_session(session, trial, calibration=load_calibration(session.calibration_file))
            traj = trial.marker(label)
            uv = np.full((traj.shape[0], 2), np.nan)
            ok = np.all(np.isfinite(traj), axis=1)
            uv[ok] = project_points(traj[ok], cam.intrinsics, cam.T_cam_from_mocap)
            signal, sig_name = -uv[:, 1], "projected"
        except (ValueError, OSError, KeyError) as exc:
            notes.append(f"calibration not used: {exc}")
    # Thesis: MoCap Z against the image height. With a calibration the MoCap trajectory is also
    # seen through the camera (its projected height), which removes the leak of the horizontal swing
    # into the image vertical through the camera's roll; both are reported.
    xc_z = cross_correlate(ts[paired], h[paired], mt, z, max_lag_ms=max_lag_ms)
    xc = xc_z if sig_name == "mocap_z" else cross_correlate(ts[paired], h[paired], mt, signal, max_lag_ms=max_lag_ms)
    tau_ms, fit_rms = fit_exposure_offset(ts[paired], h[paired], mt, signal, max_offset_ms=max_lag_ms)
    r2 = fit_r2(h[paired], fit_rms)
    applied = r2 >= min_fit_r2
    if not applied:
        notes.append(f"exposure offset {tau_ms:.2f} ms not applied: the image height follows the MoCap "
                     f"signal ({sig_name}) poorly (R^2 {r2:.3f} < {min_fit_r2}); exposure = pulse. Reference "
                     "a calibration (calibration.file) so the projected trajectory can be used")
    exposure = np.where(paired, ts + (round(tau_ms * NS_PER_MS) if applied else 0), -1).astype(np.int64)
    rep = {
        "timing_mean_ms": timing["timing_mean_ms"], "timing_sd_ms": timing["timing_sd_ms"],
        "timing_max_ms": timing["timing_max_ms"], "timing_signed_mean_ms": timing["timing_signed_mean_ms"],
        "xcorr_peak_lag_ms": xc.peak_lag_ms, "xcorr_peak_r": xc.peak_r,
        "xcorr_lag0_r": float(xc.r[int(np.argmin(np.abs(xc.lags_ms)))]), "xcorr_signal": sig_name,
        "xcorr_z_peak_lag_ms": xc_z.peak_lag_ms, "xcorr_z_peak_r": xc_z.peak_r,
        "frames": int(series.n_frames), "pairs": int(paired.sum()),
        "frames_without_pulse": [int(series.acquisition_indices[i]) for i in np.flatnonzero(~paired)],
        "frames_without_marker": [int(series.acquisition_indices[i]) for i in np.flatnonzero(~track.found)],
        "unpaired_pulses": int(pulses.size - paired.sum()),
        "exposure_offset_ms": tau_ms, "exposure_offset_applied": bool(applied), "exposure_fit_r2": r2,
        "exposure_fit_rms_px": fit_rms, "signal": sig_name, "marker": label,
        "notes": notes,
    }
    if session.has_truth:
        rep.update(_truth_for_comparison(session, paired, exposure, ts))
    sa = SyncAssessment(timing, xc, tau_ms, exposure, pf, track,
                        {"pulses": pulses, "sample_times_ns": ts, "heights": h})
    return rep, sa


def _truth_for_comparison(session, paired: np.ndarray, exposure: np.ndarray, ts: np.ndarray) -> dict:
    """The answer key: errors of the estimated exposure instants (and of the bare pulse times) against
    the phantom's true exposure instants, frame by frame. The only function that reads truth."""
    from fluo_common.truth import load_truth

    truth = load_truth(session.root)
    ok = paired & (np.arange(paired.size) < truth.exposure_times_ns.size)
    te = truth.exposure_times_ns[np.flatnonzero(ok)]
    err = (exposure[ok] - te) / NS_PER_MS
    err0 = (ts[ok] - te) / NS_PER_MS
    return {
        "exposure_time_error_ms_mean": float(np.mean(np.abs(err))),
        "exposure_time_error_ms_max": float(np.max(np.abs(err))),
        "exposure_time_error_ms_signed_mean": float(np.mean(err)),
        "pulse_only_error_ms_mean": float(np.mean(np.abs(err0))),
        "truth_pulse_latency_ms": truth.info.get("pulse_latency_ms"),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="fluo eval sync", description=__doc__.split("\n\n")[0],
                                epilog=__doc__.split("\n\n", 1)[1],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("session", help="pendulum session folder")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.add_argument("--plots", help="folder for fig3_1_sync.png and fig3_2_xcorr.png")
    p.add_argument("--marker", help="pendulum marker label (default: the only non-tube marker)")
    p.add_argument("--max-lag-ms", type=float, default=50.0, help="cross-correlation lag range, +- ms (default 50)")
    p.add_argument("--bead-diameter-mm", type=float, default=BEAD_DIAMETER_MM,
                   help=f"diameter of the radio-opaque bead seen in the image (default {BEAD_DIAMETER_MM:g} mm)")
    p.add_argument("--no-calibration", action="store_true",
                   help="fit the exposure offset against MoCap Z even when the session has a calibration")
    args = p.parse_args(argv)
    from fluo_common.session import load_session

    session = load_session(args.session)
    rep, sa = assess_session(session, marker=args.marker, max_lag_ms=args.max_lag_ms,
                             use_calibration=not args.no_calibration, bead_diameter_mm=args.bead_diameter_mm)
    if args.plots:
        from fluo_calib.plots import plot_sync_series, plot_xcorr

        d = Path(args.plots)
        pr = sa.pulse_for_frame >= 0
        plot_sync_series(sa.xcorr, sa.extras["sample_times_ns"][pr], sa.extras["heights"][pr], sa.extras["pulses"],
                         d / "fig3_1_sync.png")
        plot_xcorr(sa.xcorr, d / "fig3_2_xcorr.png")
        rep["plots"] = [str(d / "fig3_1_sync.png"), str(d / "fig3_2_xcorr.png")]
    if args.json:
        print(json.dumps(rep, indent=2, default=float))
    else:
        print(f"{rep['frames']} frames, {rep['pairs']} paired with pulses; marker {rep['marker']}")
        print(f"pulse-vs-frame timing: mean {rep['timing_mean_ms']:.3f} ms, SD {rep['timing_sd_ms']:.3f} ms, "
              f"max {rep['timing_max_ms']:.3f} ms")
        print(f"cross-correlation peak: lag {rep['xcorr_peak_lag_ms']:.2f} ms, r = {rep['xcorr_peak_r']:.4f}")
        print(f"exposure offset (image after pulse): {rep['exposure_offset_ms']:.3f} ms ({rep['signal']})")
        if "exposure_time_error_ms_mean" in rep:
            print(f"vs truth: exposure time error mean {rep['exposure_time_error_ms_mean']:.3f} ms "
                  f"(pulse only: {rep['pulse_only_error_ms_mean']:.3f} ms)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
