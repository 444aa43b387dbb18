"""``fluo eval init``: error conventions and the whole evaluation on a phantom (the marker interpolation
rule is tested in tests/common/test_markers.py)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fluo_init.evaluate import main, pose_errors

#: Ideal markers with the calibrated camera (0.12 mm / 0.030 deg off the true one): measured up to
#: 0.162 mm and 0.088 deg per frame (seed 5).
MAX_IDEAL_MM = 0.2
MAX_IDEAL_DEG = 0.11


def test_pose_errors_axes_and_wrapping():
    true6 = np.array([[np.radians(179.0), 0.1, np.radians(90.0), 10.0, 1000.0, -5.0]])
    est6 = np.array([[np.radians(-179.0), 0.1, np.radians(93.0), 12.0, 960.0, -4.0]])
    dtr, drot = pose_errors(est6, true6)
    np.testing.assert_allclose(dtr, [[2.0, -40.0, 1.0]])
    # (alpha, beta, gamma) in their own order (ZXY: the thesis's x_rt, y_rt, z_rt), alpha wrapped
    np.testing.assert_allclose(drot, [[2.0, 0.0, 3.0]], atol=1e-9)


def test_help_teaches(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    assert "--construction" in text and "fluo eval init" in text and "Examples" in text


@pytest.fixture(scope="module")
def ideal_session(tmp_path_factory):
    """An easy walk with ideal markers and its calibration trials, calibrated as a lab would
    (`fluo calibrate` on the box); exposure pulses without latency or jitter, so the paired pulse is the
    exposure instant."""
    import contextlib
    import io

    from fluo_calib.cli import main as calibrate_main
    from fluo_mocap_bringup.cli.phantom import main as phantom_main

    root = tmp_path_factory.mktemp("walk_ideal")
    walk = root / "walk"
    assert phantom_main([str(walk), "--kind", "walk", "--difficulty", "easy", "--ideal-markers", "--with-calibration",
                         "--seconds", "1", "--scale", "0.25", "--seed", "5", "--pulse-latency-ms", "0",
                         "--pulse-jitter-ms", "0", "--quiet"]) == 0
    with contextlib.redirect_stdout(io.StringIO()):
        assert calibrate_main([str(root / "walk_box"), "--json"]) == 0
    return walk


def test_without_calibration_it_refuses_naming_the_field(tmp_path, capsys):
    from fluo_mocap_bringup.cli import run_subcommand
    from fluo_mocap_bringup.phantom.config import PhantomConfig
    from fluo_mocap_bringup.phantom.generator import generate

    generate(PhantomConfig(kind="walk", difficulty="easy", seconds=0.5, scale=0.05, seed=2, progress=False),
             tmp_path / "w")
    assert run_subcommand("fluo eval init", "fluo_init.evaluate", [str(tmp_path / "w"), "--json"]) == 2
    assert "calibration.file" in capsys.readouterr().err
    with pytest.raises(ValueError, match=r"--calibration .*no such file"):
        main([str(tmp_path / "w"), "--calibration", str(tmp_path / "none.yaml")])


def test_ideal_markers_with_the_calibrated_camera(ideal_session, tmp_path, capsys):
    # ideal markers sit where the thesis' epicondyle rule (the whole band) puts the epicondyles
    assert main([str(ideal_session), "--json", "--plots", str(tmp_path / "plots"), "--epicondyle-distal-mm", "0"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["camera"]["source"] == "calibration" and r["camera"]["file"].endswith("calibration.yaml")
    assert r["config"]["epicondyle_distal_mm"] is None
    assert r["frames"] >= 10 and r["frames_estimated"] == r["frames"] and r["unused_frames"] == []
    assert r["timing"].startswith("markers at the paired exposure pulse")
    for m in ("AD_AP", "THI"):
        s = r["methods"][m]
        assert s["frames"] == r["frames"] and s["frames_refused"] == 0
        # what is left with ideal markers (the truth carried into the calibrated camera): the chord error of
        # the linear marker rule (fluo_common.markers) at 100 Hz; measured 0.158 mm, 0.086 deg
        assert max(s["max_abs_translation_error_mm"].values()) <= MAX_IDEAL_MM
        assert max(s["max_abs_rotation_error_deg"].values()) <= MAX_IDEAL_DEG
        assert set(s["translation_error_mm"]) == {"x", "y", "z"}
        assert set(s["rotation_error_deg"]) == {"alpha", "beta", "gamma"}
    assert r["method_difference"]["translation_mm"] < 0.01
    assert r["bias_corrected"] is None and "no registered poses" in r["bias_corrected_note"]
    assert (tmp_path / "plots" / "init_errors.png").is_file()


def test_the_calibration_error_stays_out_of_the_table(ideal_session, tmp_path, capsys):
    """The truth is carried into the calibrated camera through the lab frame: a calibration 5 mm off (the
    camera moved along its x axis) is reported as the camera's error, and the table keeps only the MoCap
    estimate's own (ideal markers: as small as with the lab's calibration). Read in the true camera as is,
    every row would carry the 5 mm."""
    import yaml

    cal = yaml.safe_load((ideal_session.parent / "walk_box" / "calibration.yaml").read_text())
    T = np.asarray(cal["T_cam_from_mocap"], float)
    T[0, 3] += 5.0
    cal["T_cam_from_mocap"] = T.tolist()
    cal["T_mocap_from_cam"] = np.linalg.inv(T).tolist()
    moved = tmp_path / "calibration_moved.yaml"
    moved.write_text(yaml.safe_dump(cal))
    assert main([str(ideal_session), "--json", "--calibration", str(moved), "--epicondyle-distal-mm", "0"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert 4.5 < r["camera"]["error_vs_truth_mm"] < 5.5
    assert r["camera"]["truth"].startswith("carried into the calibrated camera")
    s = r["methods"]["AD_AP"]
    assert max(s["max_abs_translation_error_mm"].values()) <= MAX_IDEAL_MM
    assert max(s["max_abs_rotation_error_deg"].values()) <= MAX_IDEAL_DEG


def _registered_from_truth(session, path, n):
    """A stand-in for poses registered by hand on the first ``n`` frames (a lab's input file)."""
    from fluo_common.truth import load_truth

    t = load_truth(session)
    frames = [{"acquisition_index": int(k), "T_cam_from_bone": t.T_cam_from_bone[i].tolist()}
              for i, k in enumerate(t.frame_indices[:n])]
    path.write_text(json.dumps({"frames": frames}))
    return path


def test_thesis_construction_on_the_phantom_is_half_the_width_deep(ideal_session, tmp_path, capsys):
    poses = _registered_from_truth(ideal_session, tmp_path / "registered.json", 3)
    assert main([str(ideal_session), "--json", "--construction", "thesis", "--bone-axis", "ras_superior",
                 "--registered", str(poses)]) == 0
    r = json.loads(capsys.readouterr().out)
    s = r["methods"]["AD_AP"]
    half = r["config"]["epicondylar_width_mm"] / 2
    # lateral view: the epicondylar axis is close to the beam, so the offset is mostly depth (y)
    assert abs(s["signed_translation_error_mm"]["y"]) == pytest.approx(half, rel=0.15)
    # after bias correction against the registered frames the depth offset is gone
    bc = r["bias_corrected"]
    assert bc["registered_pose"].startswith("registered poses from") and bc["frames"] >= r["frames"] - 4
    assert bc["translation_error_mm"]["y"] < 1.0


def test_registered_poses_file_is_checked(tmp_path):
    from fluo_init.evaluate import load_registered_poses

    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"frames": [{"acquisition_index": 0, "T_cam_from_bone": [[1, 0], [0, 1]]}]}))
    with pytest.raises(ValueError, match=r"bad\.json: frames\[0\]\.T_cam_from_bone must be 4x4"):
        load_registered_poses(bad)
    (tmp_path / "empty.json").write_text("{}")
    with pytest.raises(ValueError, match="not a registered-poses file"):
        load_registered_poses(tmp_path / "empty.json")
