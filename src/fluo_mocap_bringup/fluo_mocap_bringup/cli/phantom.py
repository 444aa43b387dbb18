"""``fluo phantom OUT --kind walk|box|pendulum [options]``: generate a session with ground truth."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from fluo_common.transforms import RigidTransform
from fluo_mocap_bringup.phantom.config import DIFFICULTIES, PRESETS, PhantomConfig

__all__ = ["build_parser", "main"]

EPILOG = """\
what it writes (a session folder, as a lab hands it over):
  session.yaml          format fluo-session/1 (see bags/README.md); sid_mm is the NOMINAL SID
  trial.c3d             100 Hz CGM2.5 markers "P123:LKNE" (+ XRayTube:XR_TUBE1..4), analog 2000 Hz:
                        XRAY_SYNC (one pulse per exposure), Force.Fz1/Fz2, EMG.VL, AUX1
  fluoro/IM_00001.dcm   15 Hz X-ray frames, mono16 (12 bits), one file per frame, InstanceNumber =
                        acquisition index + 1, AcquisitionDateTime on the fluoroscope's own clock
  bone/femur.nii.gz     (walk) segmented distal femur, RAS, 0.8 mm, partial-volume edges, with model error
  bone/femur_ct.nii.gz  (walk, mesh femur) CT-like volume of it (int16 HU: cortical shell, cancellous core)
  bone/femur.stl        (walk, mesh femur) its surface (marching cubes of the segmentation), same coordinates
  annotations.csv       (box) clicked 2D marker centres with human noise
  truth/                ground truth for evaluation tools only (never read by a node)
  preview.png           with --preview: one frame, true femur outline (green), true markers (red)

difficulty presets (--difficulty; an option given explicitly wins):
  easy       procedural femur, per-marker STA only, one leg, one instant per frame, no clutter
  realistic  (default) the real TLEM2 femur (../shared/data/bone; procedural where absent, said in
             truth.json), 0.5 mm model error, femur tilted ~3 deg in the scanner, thigh cluster moving
             rigidly (STA 15 mm), KNE/KNM palpation error and thicker medial skin, 6 ms exposure blur,
             both legs, cables, image-intensifier field, automatic exposure, principal point offset
  thesis     as realistic, harder: STA 25 mm (rigid 20 mm / 10 deg), 1 mm model error, 5 deg tilt,
             6 mm palpation error, 14 mm medial skin, 8 ms exposure

image convention: MONOCHROME2, brighter = more transmitted X-rays: air brightest, bone darker than
soft tissue, metal marker beads darkest (as a fluoroscopy monitor shows it).

examples:
  fluo phantom runs/ph/walk01 --kind walk --seconds 4 --scale 0.25 --preview
  fluo phantom runs/ph/easy --kind walk --difficulty easy --scale 0.25       # the analytic femur, kind
  fluo phantom runs/ph/thesis --kind walk --difficulty thesis --scale 0.25   # initial poses as bad as the thesis
  fluo phantom runs/ph/walk01 --kind walk --with-calibration       # also walk01_box, walk01_pendulum
  fluo phantom runs/ph/box --kind box --box-depth-mm 150           # deep calibration box
  fluo phantom runs/ph/walk02 --kind walk --calibration-box runs/ph/box --sid-error-pct 3
  fluo phantom runs/ph/hard --kind walk --drop-pulses 2 --extra-pulses 1 --drop-frames 3 \\
      --clock-drift-ppm 200 --pulse-jitter-ms 1 --sta-mm 25
"""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="fluo phantom", description="Generate a physically consistent phantom session (MoCap C3D, DICOM "
        "fluoroscopy, bone model) with its ground truth in truth/. Deterministic for a given --seed.",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    d = PhantomConfig()
    p.add_argument("out", type=Path, help="session folder to write")
    p.add_argument("--kind", choices=("walk", "box", "pendulum"), default="walk", help="session kind (default walk)")
    p.add_argument("--seconds", type=float, default=d.seconds,
                   help=f"fluoroscopy duration in s (MoCap records 0.4 s more each side; default {d.seconds}; "
                   "box: MoCap duration, one exposure)")
    p.add_argument("--difficulty", choices=DIFFICULTIES, default=d.difficulty,
                   help="preset of the realism options below (default realistic; see the list after the options)")
    p.add_argument("--seed", type=int, default=d.seed, help="random seed: subject, gait, noise (default 0)")
    p.add_argument("--view", choices=("lateral", "ap"), default=d.view, help="default lateral")
    p.add_argument("--sid-mm", type=float, default=None,
                   help="NOMINAL source-to-image distance written to DICOM/session (default 1400 lateral, 2000 ap)")
    p.add_argument("--sid-error-pct", type=float, default=d.sid_error_pct,
                   help="true SID = nominal * (1 + pct/100), used for rendering only (default 0)")
    p.add_argument("--source-distance-mm", type=float, default=None,
                   help="source to aim point (default 1100 lateral, 1750 ap)")
    p.add_argument("--scale", type=float, default=d.scale,
                   help="detector downscale: 1 = 1296x1328 px at 0.32 mm (default 1; tests use 0.1-0.25)")
    p.add_argument("--leg", choices=("left", "right"), default=d.leg, help="target leg (default left)")
    r = PRESETS["realistic"]
    p.add_argument("--sta-mm", type=float, default=None,
                   help=f"soft-tissue artefact: peak-to-peak of LTHI in mm, others scaled; with the rigid mode the "
                   f"thigh cluster moves 0.8 x and 0.4 deg/mm x this (preset; realistic {r['sta_mm']})")
    p.add_argument("--no-sta-rigid", dest="sta_rigid", action="store_const", const=False, default=None,
                   help="no rigid thigh-cluster mode, only the per-marker STA")
    p.add_argument("--ideal-markers", action="store_true",
                   help="target femur markers exactly where the thesis cubes are exact; no STA, noise or gaps "
                   "(forces the procedural femur without model error)")
    p.add_argument("--femur", choices=("mesh", "procedural"), default=None,
                   help="the rendered femur: the real mesh (default of realistic / thesis) or the analytic one")
    p.add_argument("--femur-mesh", type=Path, default=None,
                   help="a whole right femur mesh (STL/PLY/OBJ, mm) to use instead of the shared TLEM2 one")
    p.add_argument("--model-error-mm", type=float, default=None,
                   help=f"RMS surface error of the bone model handed over (preset; realistic {r['model_error_mm']})")
    p.add_argument("--exposure-ms", type=float, default=None,
                   help=f"exposure window (motion blur) and pulse width, 0 = one instant (preset; realistic "
                   f"{r['exposure_ms']})")
    p.add_argument("--both-legs", dest="both_legs", action="store_const", const=True, default=None,
                   help="render the contralateral leg too (default of realistic / thesis walks)")
    p.add_argument("--one-leg", dest="both_legs", action="store_const", const=False,
                   help="render the target leg only")
    p.add_argument("--drop-pulses", type=float, default=0, metavar="P",
                   help="remove exposure pulses from the C3D: P < 1 is a fraction of the exposures (0.05 = 5 %%), "
                   "P >= 1 a count")
    p.add_argument("--extra-pulses", type=float, default=0, metavar="P",
                   help="add spurious pulses (fraction of the exposures if < 1, else a count)")
    p.add_argument("--drop-frames", type=float, default=0, metavar="P",
                   help="remove frames from the DICOM series (fraction if < 1, else a count; acquisition "
                   "indices keep the gaps)")
    p.add_argument("--clock-offset-ms", type=float, default=d.clock_offset_ms,
                   help=f"fluoroscope clock offset vs MoCap (default {d.clock_offset_ms})")
    p.add_argument("--clock-drift-ppm", type=float, default=d.clock_drift_ppm,
                   help=f"fluoroscope clock drift vs MoCap (default {d.clock_drift_ppm})")
    p.add_argument("--pulse-jitter-ms", type=float, default=d.pulse_jitter_ms,
                   help=f"SD of the pulse edge around exposure + latency (default {d.pulse_jitter_ms})")
    p.add_argument("--pulse-latency-ms", type=float, default=d.pulse_latency_ms,
                   help=f"pulse edge delay after the exposure instant (default {d.pulse_latency_ms})")
    p.add_argument("--box-depth-mm", type=float, default=d.box_depth_mm,
                   help="calibration box depth along the beam: 50 (thesis, shallow) or e.g. 150 (deep)")
    p.add_argument("--supersample", type=int, default=d.supersample, help="rays per pixel per axis (default 1)")
    p.add_argument("--with-calibration", action="store_true",
                   help="walk: also write OUT_box and OUT_pendulum sibling sessions (the tube moved between "
                   "trials, the pendulum's SID 100 mm shorter); walk and pendulum reference OUT_box and its "
                   "calibration.yaml (written by `fluo calibrate OUT_box`)")
    p.add_argument("--calibration-box", type=Path, default=None,
                   help="walk: reference an existing box session (its camera is the start; the tube moves)")
    p.add_argument("--preview", action="store_true", help="write preview.png (one frame with true outline, markers)")
    p.add_argument("--verify", action="store_true", help="run the self-checks after writing and print them")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


#: --with-calibration: the pendulum trial's nominal SID is this much shorter than the box trial's.
PENDULUM_SID_CHANGE_MM = 100.0


def _config(args, kind: str, **over) -> PhantomConfig:
    kw = dict(
        kind=kind, difficulty=args.difficulty, seconds=args.seconds, seed=args.seed, view=args.view, sid_mm=args.sid_mm,
        source_distance_mm=args.source_distance_mm, scale=args.scale, leg=args.leg, sta_mm=args.sta_mm,
        ideal_markers=args.ideal_markers, both_legs=args.both_legs, sta_rigid=args.sta_rigid, femur=args.femur,
        femur_mesh=str(args.femur_mesh) if args.femur_mesh else None, model_error_mm=args.model_error_mm,
        exposure_ms=args.exposure_ms, drop_pulses=args.drop_pulses,
        extra_pulses=args.extra_pulses, drop_frames=args.drop_frames, clock_offset_ms=args.clock_offset_ms,
        clock_drift_ppm=args.clock_drift_ppm, pulse_jitter_ms=args.pulse_jitter_ms,
        pulse_latency_ms=args.pulse_latency_ms, sid_error_pct=args.sid_error_pct, box_depth_mm=args.box_depth_mm,
        supersample=args.supersample, progress=not args.quiet,
    )
    kw.update(over)
    return PhantomConfig(**kw)


def _print_report(r, verify: bool) -> bool:
    print(f"wrote {r.out}: {r.n_frames} frames, {r.n_pulses} pulses in {r.seconds_elapsed:.1f} s"
          + (f"; preview {r.preview}" if r.preview else ""))
    if not verify:
        return True
    from fluo_mocap_bringup.phantom.verify import verify_session

    ok = True
    for c in verify_session(r.out):
        print(f"  [{'ok' if c.ok else 'FAIL'}] {c.name}: {c.detail}")
        ok &= c.ok
    return ok


def main(argv: list[str] | None = None) -> int:
    from fluo_mocap_bringup.phantom.generator import generate, walk_aim
    from fluo_mocap_bringup.phantom.lab import moved_camera

    args = build_parser().parse_args(argv)
    if args.kind != "walk" and (args.with_calibration or args.calibration_box):
        raise ValueError("--with-calibration and --calibration-box apply to --kind walk only")
    t0 = time.perf_counter()
    ok = True
    out = args.out
    if args.kind != "walk":
        r = generate(_config(args, args.kind), out, preview=args.preview)
        ok &= _print_report(r, args.verify)
        return 0 if ok else 1
    cfg = _config(args, "walk")
    calib = None
    T_walk = None
    if args.calibration_box is not None:
        from fluo_common.truth import load_truth

        box_truth = load_truth(args.calibration_box)
        T_walk = moved_camera(box_truth.T_cam_from_mocap, rng=np.random.default_rng([args.seed, 23]))
        rel = Path(_relpath(args.calibration_box, out))
        calib = {"box_session": str(rel), "file": str(rel / "calibration.yaml")}
    elif args.with_calibration:
        aim = walk_aim(cfg)
        from fluo_mocap_bringup.phantom import lab

        src = cfg.source_distance_mm or lab.DEFAULT_SOURCE_DISTANCE_MM[cfg.view]
        T_box = lab.camera_pose(cfg.view, leg_side=cfg.side, aim_mocap_mm=aim, source_distance_mm=src,
                                rng=np.random.default_rng([args.seed, 17]))
        box_dir = out.parent / f"{out.name}_box"
        pend_dir = out.parent / f"{out.name}_pendulum"
        rb = generate(_config(args, "box", seconds=2.0, drop_pulses=0, extra_pulses=0, drop_frames=0), box_dir,
                      T_cam_from_mocap=T_box, aim_mocap_mm=aim, preview=args.preview)
        ok &= _print_report(rb, args.verify)
        calib = {"box_session": f"../{box_dir.name}", "file": f"../{box_dir.name}/calibration.yaml"}
        # the pendulum trial: the tube moved and the SID changed since the box trial (thesis 2.1.4, 3.1.2)
        T_pend = moved_camera(T_box, rng=np.random.default_rng([args.seed, 29]), shift_mm=20.0, rot_deg=0.5)
        box_sid = args.sid_mm or lab.DEFAULT_SID_MM[cfg.view]
        rp = generate(_config(args, "pendulum", seconds=min(args.seconds, 6.0), drop_pulses=0, extra_pulses=0,
                              drop_frames=0, sid_mm=box_sid - PENDULUM_SID_CHANGE_MM), pend_dir,
                      T_cam_from_mocap=T_pend, aim_mocap_mm=aim, calibration=calib, preview=args.preview)
        ok &= _print_report(rp, args.verify)
        T_walk = moved_camera(T_box, rng=np.random.default_rng([args.seed, 23]))
        _ = RigidTransform  # the camera poses are RigidTransform T_cam_from_mocap
    r = generate(cfg, out, T_cam_from_mocap=T_walk, calibration=calib, preview=args.preview)
    ok &= _print_report(r, args.verify)
    if args.with_calibration:
        print(f"total {time.perf_counter() - t0:.1f} s")
    return 0 if ok else 1


def _relpath(target: Path, session: Path) -> str:
    import os

    return os.path.relpath(Path(target).resolve(), Path(session).resolve())


if __name__ == "__main__":
    sys.exit(main())
