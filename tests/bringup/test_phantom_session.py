"""Phantom sessions end to end: files, self-checks, truth API, determinism, the project's readers, the CLI."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest

from fluo_common.session import load_session
from fluo_common.transforms import Pose6, RigidTransform
from fluo_common.truth import load_truth
from fluo_mocap_bringup.cli.phantom import main as phantom_main
from fluo_mocap_bringup.phantom.config import PhantomConfig
from fluo_mocap_bringup.phantom.generator import generate
from fluo_mocap_bringup.phantom.verify import check_files, check_marker_discs, check_mask, check_pulses

WALK = dict(kind="walk", seconds=2.0, scale=0.1, seed=5, drop_pulses=2, extra_pulses=1, drop_frames=3,
            sid_error_pct=3.0, clock_drift_ppm=150.0, progress=False, voxel_mm=1.0)


@pytest.fixture(scope="module")
def walk(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ph") / "walk"
    generate(PhantomConfig(**WALK), out)
    return out


@pytest.fixture(scope="module")
def box(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ph") / "box"
    generate(PhantomConfig(kind="box", seconds=1.0, scale=1.0, seed=2, progress=False), out, preview=True)
    return out


@pytest.fixture(scope="module")
def pendulum(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ph") / "pend"
    generate(PhantomConfig(kind="pendulum", seconds=1.0, scale=0.25, seed=4, progress=False), out)
    return out


def test_walk_session_loads_and_files_open(walk):
    s = load_session(walk)
    assert s.kind == "walk" and s.leg == "left" and s.view == "lateral"
    assert s.sid_mm == 1400.0  # nominal, although the truth SID is 3 % longer
    assert s.tube_markers == ("XR_TUBE1", "XR_TUBE2", "XR_TUBE3", "XR_TUBE4")
    assert s.bone_path is not None and s.bone_path.is_file()
    assert check_files(walk).ok


def test_walk_pulse_logic_and_drops(walk):
    r = check_pulses(walk)
    assert r.ok, r.detail
    t = load_truth(walk)
    n_exp = int(t.info["n_exposures"])
    assert t.pulse_times_ns.size == n_exp - 2 + 1
    assert t.frame_indices.size == n_exp - 3
    assert np.all(np.diff(t.frame_indices) >= 1) and np.any(np.diff(t.frame_indices) > 1)
    assert np.sum(t.pulse_for_frame < 0) <= 2 and t.spurious_pulses.size == 1


def test_walk_truth_api(walk):
    t = load_truth(walk)
    F = t.frame_indices.size
    assert t.exposure_times_ns.shape == (F,) and t.T_cam_from_bone.shape == (F, 4, 4) and t.pose6.shape == (F, 6)
    col_mm = load_session(walk).pixel_spacing_mm[1]
    assert t.intrinsics.fx_px == pytest.approx(1400.0 * 1.03 / col_mm, rel=1e-9)
    for i in (0, F - 1):
        T = t.T_cam_from_bone_at(i)
        back = Pose6.from_array(t.pose6[i]).T_cam_from_bone()
        dt, dr = T.distance_to(back)
        assert dt < 1e-6 and dr < 1e-5  # deg: the z-y-x Euler round trip loses digits near beta = 90
    # markers: ideal=False -> skin differs from rigid by the STA (mm scale), rigid markers are rigid on the femur
    kne_true = t.markers_true_mm["LKNE"]
    kne_skin = t.markers_skin_mm["LKNE"]
    sta = np.linalg.norm(kne_skin - kne_true, axis=1)
    assert 1.0 < sta.max() < 20.0
    assert t.mask(0).shape == (t.intrinsics.height_px, t.intrinsics.width_px)
    assert sum(t.mask(i).sum() for i in range(F)) > 0
    # exposures lie inside the MoCap recording
    assert t.mocap_times_ns[0] < t.exposure_times_ns[0] and t.exposure_times_ns[-1] < t.mocap_times_ns[-1]


def test_walk_rigid_markers_fixed_in_bone_frame(walk):
    t = load_truth(walk)
    T_cam_from_mocap = t.T_cam_from_mocap
    # interpolate the true LKNE to the exposure instants, express it in the bone frame: constant
    kne = t.markers_true_mm["LKNE"]
    pos = np.stack([np.interp(t.exposure_times_ns, t.mocap_times_ns, kne[:, a]) for a in range(3)], axis=1)
    in_bone = np.stack([
        (t.T_cam_from_bone_at(i).inverse() @ T_cam_from_mocap).apply(pos[i]) for i in range(len(pos))])
    assert np.ptp(in_bone, axis=0).max() < 3.0  # linear interpolation of a 100 Hz trajectory


def test_walk_mask_covers_rendered_femur(walk):
    r = check_mask(walk)
    assert r.ok, r.detail


def test_box_discs_at_full_resolution(box):
    r = check_marker_discs(box)
    assert r.ok, r.detail
    assert np.max(r.values["errors_px"]) < 0.5
    assert r.values["errors_px"].size >= 8
    assert (box / "preview.png").is_file()
    rows = (box / "annotations.csv").read_text().splitlines()
    assert rows[0] == "label,u_px,v_px" and len(rows) >= 9
    t = load_truth(box)
    assert len(t.extras["box_marker_labels"]) == 12
    s = load_session(box)
    assert s.raw["files"]["annotations"] == "annotations.csv"


def test_pendulum_session(pendulum):
    t = load_truth(pendulum)
    assert t.extras["pendulum_label"] == "PEND"
    assert check_pulses(pendulum).ok
    r = check_marker_discs(pendulum)
    assert r.ok, r.detail


def test_deterministic_for_a_seed(tmp_path):
    cfg = PhantomConfig(kind="pendulum", seconds=0.6, scale=0.1, seed=11, progress=False)
    a, b = tmp_path / "a", tmp_path / "b"
    generate(cfg, a)
    generate(cfg, b)

    def digest(p: Path) -> str:
        h = hashlib.sha256()
        for f in sorted((p / "fluoro").glob("*.dcm")):
            h.update(f.read_bytes())
        h.update((p / "trial.c3d").read_bytes())
        return h.hexdigest()

    assert digest(a) == digest(b)


# ------------------------------------------------------------------ the project's readers (issue 2)
def test_project_c3d_reader_and_pulses(walk):
    from fluo_common.io import c3d, pulses
    s = load_session(walk)
    t = load_truth(walk)
    trial = c3d.read_c3d(s.c3d_path)
    assert "LKNE" in trial.labels and "XR_TUBE1" in trial.labels
    assert trial.first_frame == t.info["mocap_first_frame"]
    np.testing.assert_array_equal(trial.frame_times_ns(), t.mocap_times_ns)
    j = trial.labels.index("LKNE")
    vis = trial.visible[:, j]
    err = np.linalg.norm(trial.points_mm[vis, j] - t.markers_skin_mm["LKNE"][vis], axis=1)
    assert err.max() < 2.0
    detected = pulses.pulse_times_from_c3d(trial, s.pulse_channel)
    assert detected.size == t.pulse_times_ns.size
    assert np.abs(detected - t.pulse_times_ns).max() < 0.2e6


def test_project_dicom_reader(walk):
    from fluo_common.io import dicom
    t = load_truth(walk)
    series = dicom.read_fluoro(load_session(walk).fluoro_path)
    assert series.n_frames == t.frame_indices.size
    np.testing.assert_array_equal(series.acquisition_indices, t.frame_indices)
    np.testing.assert_array_equal(series.frame_times_ns, t.fluoro_times_ns)
    assert series.sid_mm == pytest.approx(1400.0)
    assert series.frame(0).shape == (t.intrinsics.height_px, t.intrinsics.width_px)


def test_project_volume_reader(walk):
    from fluo_common.io import volume
    from fluo_mocap_bringup.phantom.bone import epicondyle_landmarks

    t = load_truth(walk)
    vol = volume.read_volume(load_session(walk).bone_path)
    p_med, p_lat = epicondyle_landmarks(np.asarray(vol.data), float(np.mean(vol.spacing_mm)), side=-1)
    np.testing.assert_allclose(p_med, t.extras["landmarks_bone_mm"]["p_medial"], atol=1e-6)
    np.testing.assert_allclose(p_lat, t.extras["landmarks_bone_mm"]["p_lateral"], atol=1e-6)


# ------------------------------------------------------------------ CLI
def test_cli_help_teaches(capsys):
    with pytest.raises(SystemExit) as e:
        phantom_main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert "--sid-error-pct" in out and "examples" in out and "bone darker" in out


def test_cli_with_calibration_and_ideal_markers(tmp_path):
    out = tmp_path / "walk01"
    rc = phantom_main([str(out), "--kind", "walk", "--seconds", "0.8", "--scale", "0.1", "--with-calibration",
                       "--ideal-markers", "--quiet", "--seed", "7"])
    assert rc == 0
    s = load_session(out)
    assert s.box_session == (tmp_path / "walk01_box").resolve()
    assert load_session(tmp_path / "walk01_box").kind == "box"
    assert load_session(tmp_path / "walk01_pendulum").kind == "pendulum"
    t = load_truth(out)
    tb = load_truth(tmp_path / "walk01_box")
    dt, dr = t.T_cam_from_mocap.distance_to(tb.T_cam_from_mocap)
    assert dt > 1.0 or dr > 0.1  # the tube moved between trials
    assert t.info["extras"]["ideal_markers"] is True
    skin = t.markers_skin_mm["LKNE"]
    assert np.allclose(skin, t.markers_true_mm["LKNE"])  # no STA
    # ideal KNE/KNM midpoint = landmark midpoint, in the bone frame, at every exposure (the markers'
    # positions at the exposure instants themselves, no interpolation)
    lm = t.extras["landmarks_bone_mm"]
    expected = 0.5 * (np.array(lm["p_medial"]) + np.array(lm["p_lateral"]))
    kne, knm = t.marker_labels.index("LKNE"), t.marker_labels.index("LKNM")
    for i in range(t.frame_indices.size):
        T_bone_from_mocap = t.T_cam_from_bone_at(i).inverse() @ t.T_cam_from_mocap
        mid = 0.5 * (T_bone_from_mocap.apply(t.exposure_skin_mm[i, kne]) + T_bone_from_mocap.apply(
            t.exposure_skin_mm[i, knm]))
        np.testing.assert_allclose(mid.reshape(3), expected, atol=1e-6)
    assert isinstance(t.T_cam_from_mocap, RigidTransform)


def test_cli_rejects_bad_options(tmp_path):
    with pytest.raises(ValueError, match="--scale"):
        phantom_main([str(tmp_path / "x"), "--scale", "3"])
    with pytest.raises(ValueError, match="walk only"):
        phantom_main([str(tmp_path / "x"), "--kind", "box", "--with-calibration"])
