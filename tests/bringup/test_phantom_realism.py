"""The realistic phantom (issue 12): exact mesh path lengths, the real femur, model error, STA rigid
mode, placement errors, motion blur, presets, and a phantom that imports no stage package."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import shared_file

from fluo_common.camera import Intrinsics
from fluo_common.session import load_session
from fluo_common.truth import load_truth
from fluo_mocap_bringup.phantom import generator as gen
from fluo_mocap_bringup.phantom.config import PRESETS, PhantomConfig
from fluo_mocap_bringup.phantom.meshray import mesh_path_lengths, voxelize
from fluo_mocap_bringup.phantom.verify import verify_session

trimesh = pytest.importorskip("trimesh")

INTR = Intrinsics.from_sid(sid_mm=1400.0, pixel_spacing_mm=(1.28, 1.28), width_px=324, height_px=332)
STAGES = ("fluo_init", "fluo_calib", "fluo_register", "fluo_segment")


def _sphere(radius=30.0, centre=(5.0, 1100.0, -3.0)):
    s = trimesh.creation.icosphere(subdivisions=5, radius=radius)
    return s.vertices + np.asarray(centre), np.asarray(s.faces)


def test_mesh_path_lengths_of_a_sphere_are_its_chords():
    V, F = _sphere()
    L, cover, unpaired = mesh_path_lengths(INTR, V, F)
    assert unpaired == 0
    # analytic chord of the inscribed sphere through each pixel centre (the icosphere is within 0.1 mm of it)
    rows, cols = np.nonzero(cover > 0)
    u = cols.astype(float)
    v = rows.astype(float)
    d = np.stack([(u - INTR.cx_px) / INTR.fx_px, np.ones_like(u), -(v - INTR.cy_px) / INTR.fy_px], axis=1)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    c = np.array([5.0, 1100.0, -3.0])
    b = d @ c
    disc = b * b - (c @ c - 30.0 ** 2)
    chord = 2 * np.sqrt(np.maximum(disc, 0))
    inner = disc > 30.0 ** 2 * 0.1  # away from the grazing rim, where facets matter
    err = np.abs(L[rows, cols] - chord)[inner]
    assert err.max() < 0.06  # measured 0.042 mm (facets of a subdivision-5 icosphere)
    assert L.max() == pytest.approx(60.0, abs=0.1)


def test_mesh_path_lengths_are_watertight_with_supersampling():
    V, F = _sphere(radius=12.0)
    for ss in (1, 2, 3):
        L, _, unpaired = mesh_path_lengths(INTR, V, F, supersample=ss)
        assert unpaired == 0
        assert np.all(L >= 0) and L.max() <= 24.0 + 1e-6


def test_voxelize_is_exact_in_volume():
    s = trimesh.creation.icosphere(subdivisions=4, radius=20.0)
    f = voxelize(s.vertices, s.faces, origin_mm=np.full(3, -22.0), voxel_mm=0.8, shape=(56, 56, 56))
    assert f.min() >= 0 and f.max() <= 1
    assert f.sum() * 0.8 ** 3 == pytest.approx(s.volume, rel=2e-4)  # measured 1.4e-4 (2 x 2 columns per voxel)


def test_the_phantom_imports_no_stage_package():
    code = ("import sys; import fluo_mocap_bringup.phantom.generator, fluo_mocap_bringup.phantom.verify, "
            f"fluo_mocap_bringup.cli.phantom; print([m for m in sys.modules if m.split('.')[0] in {STAGES!r}])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
    src = Path(gen.__file__).parent
    for f in [*src.glob("*.py"), src.parent / "cli" / "phantom.py"]:
        text = f.read_text()
        for stage in STAGES:
            assert f"import {stage}" not in text and f"from {stage}" not in text, f"{f.name} imports {stage}"


def test_presets_fill_unset_options_and_explicit_options_win():
    easy = PhantomConfig(difficulty="easy")
    assert easy.femur == "procedural" and easy.both_legs is False and easy.exposure_ms == 0
    real = PhantomConfig()
    assert real.difficulty == "realistic" and real.both_legs is True and real.sta_rigid is True
    assert PhantomConfig(difficulty="thesis", sta_mm=5.0).sta_mm == 5.0
    assert set(PRESETS) == {"easy", "realistic", "thesis"}
    with pytest.raises(ValueError, match="--difficulty"):
        PhantomConfig(difficulty="hard")
    with pytest.raises(ValueError, match="--model-error-mm"):
        PhantomConfig(model_error_mm=-1)


def test_without_the_shared_femur_it_falls_back_and_says_so(tmp_path, monkeypatch):
    monkeypatch.setattr(gen, "default_femur_mesh", lambda: None)
    gen.generate(PhantomConfig(kind="walk", seconds=0.5, scale=0.05, seed=2, progress=False), tmp_path / "w")
    t = load_truth(tmp_path / "w")
    src = t.extras["bone_source"]
    assert src["kind"] == "procedural" and "shared data absent" in src["why"]
    assert t.T_cam_from_mesh is None


@pytest.fixture(scope="module")
def realistic(tmp_path_factory, shared_data):
    mesh = shared_file(shared_data, "bone/femur_r_TLEM2.stl")
    import contextlib
    import io

    from fluo_calib.cli import main as calibrate_main
    from fluo_mocap_bringup.cli.phantom import main as phantom_main

    root = tmp_path_factory.mktemp("real")
    out = root / "walk"
    assert phantom_main([str(out), "--kind", "walk", "--seconds", "1", "--scale", "0.25", "--seed", "4",
                         "--femur-mesh", str(mesh), "--with-calibration", "--preview", "--quiet"]) == 0
    with contextlib.redirect_stdout(io.StringIO()):
        assert calibrate_main([str(root / "walk_box"), "--json"]) == 0
    return out, mesh


def test_realistic_walk_renders_the_real_femur(realistic):
    out, mesh = realistic
    t = load_truth(out)
    src = t.extras["bone_source"]
    assert src["kind"] == "mesh" and src["file"] == mesh.name
    assert src["sha256"] == hashlib.sha256(mesh.read_bytes()).hexdigest()
    assert src["mirrored"] is True  # left leg from a right femur
    assert t.T_cam_from_mesh.shape == (t.frame_indices.size, 4, 4)
    # the mesh transform holds the subject scale (and the mirror: negative determinant)
    det = np.linalg.det(t.T_cam_from_mesh[0][:3, :3])
    assert det == pytest.approx(-src["scale"] ** 3, rel=1e-6)
    checks = {c.name: c for c in verify_session(out)}
    assert all(c.ok for c in checks.values()), [c.detail for c in checks.values()]
    assert checks["mesh_mask"].values["dice"].min() >= 0.98  # measured 0.993 at scale 0.25


def test_realistic_bone_model_is_not_the_rendered_bone(realistic):
    out, _ = realistic
    t = load_truth(out)
    bm = t.extras["bone_model"]
    assert bm["source"] == "mesh" and 0.4 <= bm["model_error_rms_mm"] <= 0.6
    assert 0 < bm["tilt_deg"] < 15
    s = load_session(out)
    raw = s.raw["files"]
    assert raw["bone"] == "bone/femur.nii.gz" and raw["bone_ct"] == "bone/femur_ct.nii.gz"
    assert raw["bone_mesh"] == "bone/femur.stl"
    import nibabel as nib

    ct = np.asarray(nib.load(str(out / "bone" / "femur_ct.nii.gz")).dataobj)
    assert ct.dtype == np.int16 and ct.max() > 1200 and np.median(ct) < 100
    m = trimesh.load(str(out / "bone" / "femur.stl"), force="mesh")
    assert m.is_watertight and m.volume > 0


@pytest.fixture(scope="module")
def realistic_procedural(tmp_path_factory):
    """The realistic preset without the shared femur (what a fresh clone makes)."""
    out = tmp_path_factory.mktemp("realproc") / "walk"
    gen.generate(PhantomConfig(kind="walk", seconds=1.0, scale=0.15, seed=4, progress=False, femur="procedural"), out)
    return out


def test_realistic_markers_carry_rigid_sta_and_placement_errors(realistic_procedural):
    out = realistic_procedural
    t = load_truth(out)
    ex = t.extras
    assert ex["sta_rigid"] is True
    err = ex["marker_placement_error_mm"]
    assert {"LKNE", "LKNM", "LTHI", "LTHAP", "LTHAD"} <= set(err)
    assert abs(err["LKNE"][0]) > 0 or abs(err["LKNM"][0]) > 0  # along the epicondylar axis too
    labels = t.marker_labels
    idx = [labels.index(k) for k in ("LTHI", "LTHAP", "LTHAD")]
    d = t.markers_skin[:, idx] - t.markers_true[:, idx]
    # the cluster moves together: its mean displacement dominates each marker's own part
    common = d.mean(axis=1)
    own = d - common[:, None]
    assert np.ptp(np.linalg.norm(common, axis=1)) > 4.0
    assert np.abs(own).mean() < np.abs(common).mean()


def test_realistic_frames_integrate_the_exposure_window(realistic_procedural):
    out = realistic_procedural
    with np.load(out / "truth" / "frames.npz") as z:
        blur = z["blur_samples"]
    assert blur.max() > 1 and np.all(blur % 2 == 1)
    info = json.loads((out / "truth" / "truth.json").read_text())
    assert info["exposure_ms"] == PRESETS["realistic"]["exposure_ms"]
    assert info["config"]["both_legs"] is True
    checks = {c.name: c for c in verify_session(out)}
    assert all(c.ok for c in checks.values()), [c.detail for c in checks.values()]


def test_eval_init_takes_the_sessions_bone_mesh(realistic, tmp_path, capsys):
    """files.bone pointed at the phantom's marching-cubes STL gives about the initial-pose errors of its
    NIfTI (the mesh's bone frame is its bounding-box centre; the truth says where that is)."""
    import shutil

    import yaml

    from fluo_init.evaluate import main

    out, _ = realistic
    copy = tmp_path / "walk_mesh"
    shutil.copytree(out, copy)
    shutil.copytree(out.parent / "walk_box", tmp_path / "walk_box")  # its calibration.yaml
    raw = yaml.safe_load((copy / "session.yaml").read_text())
    raw["files"]["bone"] = raw["files"]["bone_mesh"]
    (copy / "session.yaml").write_text(yaml.safe_dump(raw, sort_keys=False))
    res = {}
    for name, s in (("nifti", out), ("mesh", copy)):
        assert main([str(s), "--json"]) == 0
        res[name] = json.loads(capsys.readouterr().out)["methods"]["AD_AP"]
    # the same frames (those refused for occluded markers are refused by both)
    assert res["mesh"]["frames"] == res["nifti"]["frames"] > 0
    assert res["mesh"]["frames_refused"] == res["nifti"]["frames_refused"]
    # the re-voxelised marching-cubes surface ends half a voxel differently at the cut, which moves the
    # shaft-axis estimate a little: measured up to 2.6 deg and 3.0 mm apart (seed 4)
    for k, a in zip("xyz", ("alpha", "beta", "gamma"), strict=True):
        assert res["mesh"]["translation_error_mm"][k] == pytest.approx(res["nifti"]["translation_error_mm"][k], abs=3.5)
        assert res["mesh"]["rotation_error_deg"][a] == pytest.approx(res["nifti"]["rotation_error_deg"][a], abs=3.0)
