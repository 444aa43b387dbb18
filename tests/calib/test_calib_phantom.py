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

pytest.importorskip("fluo_mocap_bringup.phantom.generator")

from fluo_calib.calibration_file import load_calibration, save_calibration
from fluo_calib.cli import main as calibrate_main
from fluo_calib.evaluate_projection import main as projection_main
from fluo_calib.evaluate_sync import main as sync_main
from fluo_common.session import SessionError, load_session

POS_TOL_MM = 1.0
ROT_TOL_DEG = 0.2


def make_sessions(root, *, scale: float, box_depth_mm: float = 300.0, sid_error_pct: float = 3.0,
                  pendulum_sid_mm: float = 1300.0, seconds: float = 4.0):
    """A box and a pendulum session of one lab: the tube (and camera) moved between them and the
    pendulum's nominal SID differs; the pendulum references the box's calibration file."""
    from fluo_mocap_bringup.phantom import lab
    from fluo_mocap_bringup.phantom.config import PhantomConfig
    from fluo_mocap_bringup.phantom.generator import default_aim, generate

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


def test_calibrate_sync_projection_small(small, capsys, tmp_path):
    box, pend = small
    rep = _json(capsys, calibrate_main, [str(box), "--json"])
    for k in ("reprojection_px_mean", "reprojection_px_max", "camera_position_error_mm", "camera_rotation_error_deg"):
        assert np.isfinite(rep[k])
    assert rep["reprojection_px_mean"] < 1.0 and rep["camera_rotation_error_deg"] < ROT_TOL_DEG
    cal = load_calibration(box / "calibration.yaml")
    assert set(cal.tube_labels) == {"XR_TUBE1", "XR_TUBE2", "XR_TUBE3", "XR_TUBE4"}
    # automatic detection: the same pose as the annotations
    auto = _json(capsys, calibrate_main, [str(box), "--json", "--auto-detect", "--out", str(tmp_path / "a.yaml")])
    T_ann, T_auto = cal.T_cam_from_mocap, load_calibration(tmp_path / "a.yaml").T_cam_from_mocap
    assert np.linalg.norm(T_ann.inverse().t_mm - T_auto.inverse().t_mm) < POS_TOL_MM
    assert T_ann.distance_to(T_auto)[1] < ROT_TOL_DEG and auto["method"] == "auto-detect"

    sync = _json(capsys, sync_main, [str(pend), "--json", "--plots", str(tmp_path / "plots")])
    for k in ("timing_mean_ms", "timing_sd_ms", "timing_max_ms", "xcorr_peak_lag_ms", "xcorr_peak_r", "frames"):
        assert k in sync
    assert sync["pairs"] == sync["frames"] and sync["timing_max_ms"] < 2.0
    assert abs(sync["xcorr_peak_lag_ms"]) < 5.0 and sync["xcorr_peak_r"] > 0.95
    assert sync["exposure_time_error_ms_mean"] < 1.0
    assert (tmp_path / "plots" / "fig3_1_sync.png").stat().st_size > 1000
    proj = _json(capsys, projection_main, [str(pend), "--json", "--plots", str(tmp_path / "plots")])
    for k in ("error_px_mean", "error_px_min", "error_px_max", "error_mm_mean", "frames"):
        assert k in proj
    assert proj["error_px_mean"] <= 2.0 and proj["frames"] >= 50
    assert proj["tube_moved_mm"] > 10 and proj["tube_rms_mm"] < 0.5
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
    assert abs(rep["sid_error_percent"]) < 0.5 and rep["focal_estimated"]
    assert rep["camera_position_error_mm"] < POS_TOL_MM and rep["camera_rotation_error_deg"] < ROT_TOL_DEG
    auto = _json(capsys, calibrate_main, [str(box), "--json", "--auto-detect", "--out", str(tmp_path / "auto.yaml")])
    assert auto["camera_position_error_mm"] < POS_TOL_MM and abs(auto["sid_error_percent"]) < 0.5
    proj = _json(capsys, projection_main, [str(pend), "--json"])
    assert proj["error_px_mean"] <= 2.0
    sync = _json(capsys, sync_main, [str(pend), "--json"])
    assert sync["exposure_time_error_ms_mean"] < 1.0
    # raw clicks (1 px noise) on a deep box with the true SID: within 1 mm and 0.2 deg
    box0, _ = make_sessions(tmp_path / "b", scale=1.0, sid_error_pct=0.0, seconds=1.0)
    raw = _json(capsys, calibrate_main, [str(box0), "--json", "--no-refine"])
    assert raw["camera_position_error_mm"] < POS_TOL_MM and raw["camera_rotation_error_deg"] < ROT_TOL_DEG
