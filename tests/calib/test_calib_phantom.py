"""End to end on phantom sessions: `fluo calibrate` on a deep box with a 3 % SID error, then
`fluo eval sync` and `fluo eval projection` on a pendulum after a tube move and an SID change.

The default tests run at detector scale 0.25 (seconds); the acceptance figures at scale 1 are
``@pytest.mark.slow``.
"""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import yaml

from fluo_calib.calibration_file import load_calibration, save_calibration
from fluo_calib.cli import main as calibrate_main
from fluo_calib.evaluate_projection import main as projection_main
from fluo_calib.evaluate_sync import main as sync_main
from fluo_common.session import SessionError, load_session
from fluo_common.truth import load_truth
from fluo_mocap_bringup.phantom import lab
from fluo_mocap_bringup.phantom.config import PhantomConfig
from fluo_mocap_bringup.phantom.generator import default_aim, generate

# Thresholds: a margin just past the figures measured on these seeded sessions (comments: measured values).
POS_TOL_MM = 0.2  # X-ray source position vs truth at scale 1: 0.115 (annotations), 0.104 (auto-detect)
ROT_TOL_DEG = 0.01  # camera rotation vs truth at scale 1: 0.0056 (annotations), 0.0055 (auto-detect)
RAW_POS_TOL_MM = 1.0  # --no-refine on raw clicks, true SID, scale 1: 0.763
RAW_ROT_TOL_DEG = 0.08  # the same: 0.050


def make_sessions(root, *, scale: float, box_depth_mm: float = 300.0, sid_error_pct: float = 3.0,
                  pendulum_sid_mm: float = 1300.0, seconds: float = 4.0):
    """A box and a pendulum session of one lab: the tube (and camera) moved between them and the
    pendulum's nominal SID differs; the pendulum references the box's calibration file."""
    cfg = PhantomConfig(kind="box", difficulty="easy", seed=0, scale=scale, box_depth_mm=box_depth_mm,
                        sid_error_pct=sid_error_pct, seconds=2.0, progress=False)
    aim = default_aim(cfg)
    T_box = lab.camera_pose(cfg.view, leg_side=cfg.side, aim_mocap_mm=aim, source_distance_mm=1100.0,
                            rng=np.random.default_rng([0, 17]))
    generate(cfg, root / "box", T_cam_from_mocap=T_box, aim_mocap_mm=aim)
    T_pend = lab.moved_camera(T_box, rng=np.random.default_rng([0, 29]), shift_mm=60.0, rot_deg=2.0)
    generate(replace(cfg, kind="pendulum", sid_mm=pendulum_sid_mm, seconds=seconds, seed=1), root / "pendulum",
             T_cam_from_mocap=T_pend, aim_mocap_mm=aim)
    y = root / "pendulum" / "session.yaml"
    d = yaml.safe_load(y.read_text())
    d["calibration"].update({"file": "../box/calibration.yaml", "box_session": "../box"})
    y.write_text(yaml.safe_dump(d, sort_keys=False))
    return root / "box", root / "pendulum"


def _json(capsys, fn, argv):
    assert fn(argv) == 0
    return json.loads(capsys.readouterr().out)


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    return make_sessions(tmp_path_factory.mktemp("calib_small"), scale=0.25)


def _source_error_mm(T_est, T_true):
    """X-ray source position error (mm, MoCap frame): total and across the beam (camera y)."""
    d = T_est.inverse().t_mm - T_true.inverse().t_mm
    beam = T_true.R[1]
    return float(np.linalg.norm(d)), float(np.linalg.norm(d - (d @ beam) * beam))


def test_calibrate_sync_projection_small(small, capsys, tmp_path):
    box, pend = small
    rep = _json(capsys, calibrate_main, [str(box), "--json"])
    assert rep["reprojection_px_mean"] < 0.6 and rep["reprojection_px_max"] < 1.0  # measured 0.392, 0.626
    assert rep["camera_rotation_error_deg"] < 0.012  # measured 0.0073
    cal = load_calibration(box / "calibration.yaml")
    assert set(cal.tube_labels) == {"XR_TUBE1", "XR_TUBE2", "XR_TUBE3", "XR_TUBE4"}
    # the source position against the truth: at scale 0.25 the focal length is not estimable (relative SD
    # 0.65 %), so the nominal SID (3 % short) leaves the source 29.35 mm off along the beam; across the
    # beam the error is 0.166 mm (measured)
    T_true = load_truth(box).T_cam_from_mocap
    pos, across = _source_error_mm(cal.T_cam_from_mocap, T_true)
    assert not rep["focal_estimated"] and rep["camera_position_error_mm"] == pytest.approx(pos, abs=1e-6)
    assert pos < 33.0 and across < 0.3
    assert cal.T_cam_from_mocap.distance_to(T_true)[1] == pytest.approx(rep["camera_rotation_error_deg"], abs=1e-9)
    # automatic detection: the same pose as the annotations (measured 2.6e-5 mm, 1.7e-6 deg apart)
    auto = _json(capsys, calibrate_main, [str(box), "--json", "--auto-detect", "--out", str(tmp_path / "a.yaml")])
    T_ann, T_auto = cal.T_cam_from_mocap, load_calibration(tmp_path / "a.yaml").T_cam_from_mocap
    assert np.linalg.norm(T_ann.inverse().t_mm - T_auto.inverse().t_mm) < 1e-3
    assert T_ann.distance_to(T_auto)[1] < 1e-4 and auto["method"] == "auto-detect"

    sync = _json(capsys, sync_main, [str(pend), "--json", "--plots", str(tmp_path / "plots")])
    # measured: 60 frames, all paired; timing mean 0.372, SD 0.184, max 0.802 ms; lag -0.089 ms, r 0.99904;
    # exposure time error 0.153 ms
    assert sync["frames"] == 60 and sync["pairs"] == 60 and sync["unpaired_pulses"] == 0
    assert sync["timing_mean_ms"] < 0.6 and 0.1 < sync["timing_sd_ms"] < 0.3 and sync["timing_max_ms"] < 1.2
    assert abs(sync["xcorr_peak_lag_ms"]) < 0.2 and sync["xcorr_peak_r"] > 0.998
    assert sync["exposure_time_error_ms_mean"] < 0.25
    assert (tmp_path / "plots" / "fig3_1_sync.png").stat().st_size > 1000
    proj = _json(capsys, projection_main, [str(pend), "--json", "--plots", str(tmp_path / "plots")])
    # measured: error 0.350 px mean (min 0.070, max 0.687), 0.447 mm mean; 59 frames (one without a match);
    # tube moved 35.8 mm, cluster RMS 0.021 mm
    assert proj["error_px_mean"] < 0.5 and proj["error_px_max"] < 1.0 and proj["error_mm_mean"] < 0.6
    assert proj["error_px_min"] <= proj["error_px_mean"] and proj["frames"] >= 59
    assert proj["tube_moved_mm"] == pytest.approx(35.8, abs=0.5) and proj["tube_rms_mm"] < 0.04
    # the updated camera keeps the box's errors (measured 29.37 mm, 0.0085 deg: the SID as above)
    assert proj["camera_position_error_mm"] < 33.0 and proj["camera_rotation_error_deg"] < 0.014
    assert (tmp_path / "plots" / "fig3_4_overlay.png").is_file()


def test_bad_inputs_are_clear_errors(small, capsys, tmp_path):
    box, pend = small
    _json(capsys, calibrate_main, [str(box), "--json"])
    ann = tmp_path / "three.csv"
    ann.write_text("\n".join((box / "annotations.csv").read_text().splitlines()[:4]) + "\n")
    with pytest.raises(ValueError, match="at least 4 box correspondences"):
        calibrate_main([str(box), "--annotations", str(ann)])
    # a missing tube marker in the trial: the camera update is refused and says which
    cal = load_calibration(box / "calibration.yaml")
    extra = dict(cal.tube_positions_mm, XR_TUBE5=np.array([0.0, 0.0, 0.0]))
    bad = replace(cal, tube_labels=(*cal.tube_labels, "XR_TUBE5"), tube_positions_mm=extra)
    save_calibration(bad, tmp_path / "bad.yaml")
    with pytest.raises(ValueError, match="XR_TUBE5"):
        projection_main([str(pend), "--calibration", str(tmp_path / "bad.yaml")])
    # an unknown SID is a session error naming the field
    d = yaml.safe_load((pend / "session.yaml").read_text())
    del d["sid_mm"]
    (tmp_path / "s").mkdir()
    (tmp_path / "s" / "session.yaml").write_text(yaml.safe_dump(d))
    with pytest.raises(SessionError, match="sid_mm"):
        load_session(tmp_path / "s")


def test_collinear_box_markers_are_refused(small):
    from fluo_calib.pnp import solve_pnp
    from fluo_common.camera import Intrinsics

    P = np.outer(np.linspace(0, 1, 6), [100.0, 20.0, 0.0])
    res = solve_pnp(P, np.zeros((6, 2)), Intrinsics.from_sid(sid_mm=1400, pixel_spacing_mm=0.32, width_px=100,
                                                              height_px=100))
    assert not res.ok and "collinear" in res.reason


@pytest.mark.slow
def test_acceptance_figures_scale_1(tmp_path, capsys):
    """Acceptance of issue 5 at full resolution (about a minute)."""
    box, pend = make_sessions(tmp_path / "a", scale=1.0)
    rep = _json(capsys, calibrate_main, [str(box), "--json"])
    # SID error measured -0.0093 % (annotations), -0.0069 % (auto-detect)
    assert abs(rep["sid_error_percent"]) < 0.02 and rep["focal_estimated"]
    pos, _across = _source_error_mm(load_calibration(box / "calibration.yaml").T_cam_from_mocap,
                                    load_truth(box).T_cam_from_mocap)
    assert rep["camera_position_error_mm"] == pytest.approx(pos, abs=1e-6)
    assert rep["camera_position_error_mm"] < POS_TOL_MM and rep["camera_rotation_error_deg"] < ROT_TOL_DEG
    auto = _json(capsys, calibrate_main, [str(box), "--json", "--auto-detect", "--out", str(tmp_path / "auto.yaml")])
    assert auto["camera_position_error_mm"] < POS_TOL_MM and abs(auto["sid_error_percent"]) < 0.02
    assert auto["camera_rotation_error_deg"] < ROT_TOL_DEG
    proj = _json(capsys, projection_main, [str(pend), "--json"])
    assert proj["error_px_mean"] < 1.6 and proj["error_mm_mean"] < 0.5  # measured 1.169 px, 0.374 mm
    # after the tube update: measured 0.102 mm, 0.0061 deg
    assert proj["camera_position_error_mm"] < POS_TOL_MM and proj["camera_rotation_error_deg"] < ROT_TOL_DEG
    sync = _json(capsys, sync_main, [str(pend), "--json"])
    # measured 0.157 ms and -0.110 ms
    assert sync["exposure_time_error_ms_mean"] < 0.25 and abs(sync["xcorr_peak_lag_ms"]) < 0.2
    # raw clicks (1 px noise) on a deep box with the true SID: within 1 mm and 0.08 deg
    box0, _ = make_sessions(tmp_path / "b", scale=1.0, sid_error_pct=0.0, seconds=1.0)
    raw = _json(capsys, calibrate_main, [str(box0), "--json", "--no-refine"])
    assert raw["camera_position_error_mm"] < RAW_POS_TOL_MM and raw["camera_rotation_error_deg"] < RAW_ROT_TOL_DEG
