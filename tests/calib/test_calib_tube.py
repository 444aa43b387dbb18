"""Tube-cluster camera update (thesis 2.1.4), the calibration file and the frame-by-frame tracker."""

from __future__ import annotations

import numpy as np
import pytest

from fluo_calib.calibration_file import Calibration, CalibrationFileError, load_calibration, save_calibration
from fluo_calib.session_camera import CameraTracker, TrackerConfig, intrinsics_for_trial
from fluo_calib.synthetic import camera, tube_cluster
from fluo_calib.tube import cluster_positions, tube_update, update_camera
from fluo_common.transforms import RigidTransform, matrix_from_euler_zyx

RIGID_TOL_MM = 1e-9  # exact clusters and camera updates: measured <= 5.8e-13 mm


MOVE_EULER = (0.03, -0.02, 0.01)


def _moved(T_cam_from_mocap, shift=(60.0, -25.0, 10.0), euler=MOVE_EULER):
    """Move the C-arm: T_cam_from_mocap of the same source after a rigid move in the MoCap frame."""
    M = RigidTransform(matrix_from_euler_zyx(*euler), shift, "mocap", "mocap")
    return (M @ T_cam_from_mocap.inverse()).inverse()


def test_update_moves_the_camera_with_the_cluster():
    _intr, T0 = camera()
    T1 = _moved(T0)
    upd = tube_update(tube_cluster(T0), tube_cluster(T1))
    assert upd.ok and upd.rms_mm < RIGID_TOL_MM
    # the cluster moved by the C-arm move itself (measured 2.148 deg)
    R = matrix_from_euler_zyx(*MOVE_EULER)
    assert upd.moved_deg == pytest.approx(np.degrees(np.arccos((np.trace(R) - 1) / 2)), abs=1e-6)
    T_new = update_camera(T0, upd.T_cc)
    dt, dr = T_new.distance_to(T1)
    assert dt < RIGID_TOL_MM and dr < 1e-6  # measured 5e-13 mm, 0 deg (arccos resolves ~1e-6 deg)
    # thesis formula written out: T_mc_new = (T_cc @ T_mc^-1)^-1
    M = np.linalg.inv(upd.T_cc.as_matrix() @ np.linalg.inv(T0.as_matrix()))
    assert np.allclose(M, T_new.as_matrix())


def test_noisy_cluster_reports_residual():
    _, T0 = camera()
    T1 = _moved(T0)
    rng = np.random.default_rng(0)
    trial = {k: v + rng.normal(0, 0.3, 3) for k, v in tube_cluster(T1).items()}
    upd = tube_update(tube_cluster(T0), trial)
    assert upd.ok and 0.2 < upd.rms_mm < 0.5 and set(upd.residuals_mm) == set(trial)  # measured 0.334 mm


def test_missing_marker_and_poor_fit_are_refused():
    _, T0 = camera()
    cal, trial = tube_cluster(T0), tube_cluster(_moved(T0))
    del trial["XR_TUBE3"]
    upd = tube_update(cal, trial)
    assert not upd.ok and upd.missing == ["XR_TUBE3"] and "XR_TUBE3" in upd.reason
    ok3 = tube_update(cal, trial, min_markers=3)
    assert ok3.ok
    knocked = tube_cluster(_moved(T0))
    knocked["XR_TUBE2"] = knocked["XR_TUBE2"] + [8.0, 0.0, 0.0]
    bad = tube_update(cal, knocked)
    assert not bad.ok and "poor" in bad.reason and "XR_TUBE" in bad.reason
    nan = tube_cluster(_moved(T0))
    nan["XR_TUBE1"] = np.full(3, np.nan)
    assert not tube_update(cal, nan).ok


def test_cluster_positions_median_ignores_occluded_frames():
    traj = np.tile([1.0, 2.0, 3.0], (10, 1))
    traj[3] = np.nan
    traj[5] = [100.0, 100.0, 100.0]
    pos = cluster_positions({"A": traj, "B": np.full((4, 3), np.nan)}, ["A", "B", "C"])
    assert set(pos) == {"A"} and np.allclose(pos["A"], [1, 2, 3])


def _calibration(T0, tube):
    intr, _ = camera()
    return Calibration(intr, T0, 1300.0, 1339.0, (0.3, 0.3), tuple(tube), tube,
                       {"mean_px": 0.4, "max_px": 0.9, "per_marker_px": {"BOX01": 0.4}, "rejected": []},
                       {"estimated": True, "f_px": 4463.3}, {"method": "annotations"})


def test_calibration_file_round_trip(tmp_path):
    _, T0 = camera()
    cal = _calibration(T0, tube_cluster(T0))
    path = save_calibration(cal, tmp_path / "cal" / "calibration.yaml")
    back = load_calibration(path)
    assert back.intrinsics == cal.intrinsics
    assert np.allclose(back.T_cam_from_mocap.as_matrix(), T0.as_matrix(), atol=1e-12)
    assert back.sid_estimated_mm == 1339.0 and back.sid_used_mm == 1339.0
    assert back.tube_labels == cal.tube_labels
    assert all(np.allclose(back.tube_positions_mm[k], v) for k, v in cal.tube_positions_mm.items())
    assert back.reprojection["per_marker_px"] == {"BOX01": 0.4}


def test_calibration_file_errors_name_file_and_field(tmp_path):
    _, T0 = camera()
    path = save_calibration(_calibration(T0, tube_cluster(T0)), tmp_path / "c.yaml")
    text = path.read_text()
    with pytest.raises(CalibrationFileError, match="no such calibration file"):
        load_calibration(tmp_path / "none.yaml")
    (tmp_path / "bad.yaml").write_text(text.replace("fluo-calibration/1", "other/2"))
    with pytest.raises(CalibrationFileError, match=r"bad\.yaml: field 'format'"):
        load_calibration(tmp_path / "bad.yaml")
    (tmp_path / "bad2.yaml").write_text(text.replace("fx_px:", "fx_typo:"))
    with pytest.raises(CalibrationFileError, match=r"intrinsics\.fx_px"):
        load_calibration(tmp_path / "bad2.yaml")


def test_intrinsics_for_a_trial_with_another_sid():
    _, T0 = camera()
    cal = _calibration(T0, tube_cluster(T0))
    intr, sid = intrinsics_for_trial(cal, sid_mm=1200.0, pixel_spacing_mm=(0.3, 0.3))
    assert sid == pytest.approx(1200.0 * 1339.0 / 1300.0)
    assert intr.fx_px == pytest.approx(sid / 0.3) and intr.cx_px == cal.intrinsics.cx_px


def test_tracker_publishes_on_move_and_keeps_last_good():
    _, T0 = camera()
    cal = _calibration(T0, tube_cluster(T0))
    tr = CameraTracker(cal, config=TrackerConfig(window=1, move_threshold_mm=0.5))
    ev = tr.update(tube_cluster(T0))
    assert ev.publish and ev.T_cam_from_mocap.distance_to(T0)[0] < RIGID_TOL_MM
    assert not tr.update(tube_cluster(T0)).publish  # did not move: nothing new
    T1 = _moved(T0)
    ev = tr.update(tube_cluster(T1))
    assert ev.publish and ev.T_cam_from_mocap.distance_to(T1)[0] < RIGID_TOL_MM
    partial = tube_cluster(_moved(T0, shift=(0.0, 90.0, 0.0)))
    del partial["XR_TUBE4"]
    ev = tr.update(partial)
    assert not ev.publish and "XR_TUBE4" in ev.refused and "last good" in ev.refused
    assert tr.current.distance_to(T1)[0] < RIGID_TOL_MM and tr.refusals == 1
