"""Segmentation cores without training: metrics, target-leg isolation, classical baseline, nnU-Net env."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fluo_common.camera import Intrinsics, project_points
from fluo_common.transforms import RigidTransform
from fluo_segment.baseline import classical_baseline_segment
from fluo_segment.env import TRAINER_DIR, NnunetFolders, nnunet_env
from fluo_segment.evaluate import dice, hd95_px
from fluo_segment.isolate import IsolationConfig, isolate_target, knee_and_thigh_uv
from fluo_segment.synthetic import synthetic_frame
from fluo_segment.train import TrainConfig, model_folder


def _disc(shape, c, r):
    v, u = np.mgrid[0:shape[0], 0:shape[1]]
    return (u - c[0]) ** 2 + (v - c[1]) ** 2 <= r * r


# ---------------------------------------------------------------- metrics
def test_dice_and_hd95_golden_values():
    a = np.zeros((50, 50), bool)
    a[10:20, 10:20] = True
    b = np.zeros_like(a)
    b[10:20, 15:25] = True
    assert dice(a, a) == 1.0 and dice(a, b) == pytest.approx(2 * 50 / 200)
    assert dice(np.zeros_like(a), np.zeros_like(a)) == 1.0
    assert hd95_px(a, a) == 0.0
    shifted = np.roll(a, 3, axis=1)
    assert hd95_px(a, shifted) == pytest.approx(3.0, abs=0.01)
    assert hd95_px(a, np.zeros_like(a)) == float("inf")


# ---------------------------------------------------------------- isolation
def test_isolation_keeps_the_component_at_the_knee():
    shape = (120, 160)
    left, right = _disc(shape, (40, 60), 15), _disc(shape, (120, 60), 15)
    both = left | right
    r = isolate_target(both, np.array([118.0, 50.0]))
    assert r.ok and r.n_components == 2 and np.array_equal(r.mask, right)
    # knee point beside the bone (marker off the skin): nearest component within the distance
    r = isolate_target(both, np.array([40.0, 80.0]))
    assert r.ok and np.array_equal(r.mask, left) and 4 < r.distance_px < 6
    far = isolate_target(both, np.array([80.0, 5.0]), config=IsolationConfig(max_distance_frac=0.05))
    assert not far.ok and not far.mask.any() and "projected knee" in far.reason
    same = isolate_target(both, None)
    assert same.ok and np.array_equal(same.mask, both)


def test_isolation_ignores_fragments_nearer_the_knee():
    """Knee just outside the image (condyles out of view): a few edge pixels lie nearer to it than the
    shaft; the shaft is the femur (phantom frames where this gave Dice 0.01)."""
    shape = (120, 160)
    shaft = np.zeros(shape, bool)
    shaft[10:105, 2:18] = True
    crumb = np.zeros(shape, bool)
    crumb[108:111, 0:3] = True
    knee = np.array([-8.0, 112.0])
    r = isolate_target(shaft | crumb, knee)
    assert r.ok and np.array_equal(r.mask, shaft) and r.n_components == 2
    # fragments are fragments only beside a femur: a small mask alone is still kept
    assert np.array_equal(isolate_target(crumb, knee).mask, crumb)
    keep_all = isolate_target(shaft | crumb, knee, config=IsolationConfig(min_fragment_frac=0.0))
    assert np.array_equal(keep_all.mask, crumb)  # the old choice, for comparison
    with pytest.raises(ValueError, match="min_fragment_frac"):
        IsolationConfig(min_fragment_frac=1.0)


def test_isolation_corridor_separates_touching_femurs():
    shape = (128, 128)
    target = np.zeros(shape, bool)
    target[10:100, 40:56] = True
    target |= _disc(shape, (47, 100), 12)
    other = np.zeros(shape, bool)
    other[5:110, 56:72] = True  # the other femur touches the target: one connected blob
    blob = target | other
    knee, thigh = np.array([47.0, 100.0]), np.array([47.0, 30.0])
    assert isolate_target(blob, knee).n_components == 1
    r = isolate_target(blob, knee, thigh_uv=thigh, config=IsolationConfig(corridor_frac=0.06))
    assert r.ok
    assert dice(r.mask, target) > 0.9 > dice(blob, target) + 0.15


def test_knee_projection_from_markers():
    intr = Intrinsics.from_sid(sid_mm=1000.0, pixel_spacing_mm=0.5, width_px=200, height_px=200)
    T = RigidTransform(np.eye(3), [0.0, 0.0, 0.0], "cam", "mocap")
    markers = {"LKNE": np.array([10.0, 800.0, -20.0]), "LKNM": np.array([-10.0, 800.0, -20.0]),
               "LTHI": np.array([0.0, 800.0, 100.0]), "RKNE": np.array([300.0, 800.0, 0.0]),
               "LTHAP": np.array([np.nan, np.nan, np.nan])}
    knee, thigh = knee_and_thigh_uv(markers, "L", intr, T)
    expect = project_points(np.array([[0.0, 800.0, -20.0]]), intr, T)[0]
    assert np.allclose(knee, expect)
    assert thigh[1] < knee[1]  # the thigh is up in the image (z up = rows decreasing)
    assert knee_and_thigh_uv({}, "R", intr, T) == (None, None)
    with pytest.raises(ValueError, match="'L' or 'R'"):
        knee_and_thigh_uv(markers, "left", intr, T)


# ---------------------------------------------------------------- classical baseline
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_classical_baseline_on_synthetic_frames(seed):
    f = synthetic_frame(128, seed=seed)
    m = classical_baseline_segment(f.image)
    assert m.shape == f.image.shape and m.dtype == bool
    assert dice(m, f.mask) > 0.8
    # white-bone display works as well (polarity from the image border)
    m2 = classical_baseline_segment(4095 - f.image)
    assert dice(m2, f.mask) > 0.8


def test_classical_baseline_uses_the_knee_with_two_legs():
    f = synthetic_frame(128, seed=5, contralateral=True)
    m = classical_baseline_segment(f.image, knee_uv=np.array(f.knee_uv))
    assert dice(m, f.mask) > 0.7
    assert not np.any(m & f.other_mask & ~f.mask)


def test_classical_baseline_flat_image():
    assert not classical_baseline_segment(np.full((32, 32), 7, np.uint16)).any()


# ---------------------------------------------------------------- nnU-Net environment and configuration
def test_nnunet_env_cpu_defaults(tmp_path):
    folders = NnunetFolders.beside(tmp_path / "nnUNet_raw" / "Dataset501_Femur")
    assert folders.raw == tmp_path / "nnUNet_raw"
    assert folders.preprocessed == tmp_path / "nnUNet_preprocessed"
    assert folders.results == tmp_path / "nnUNet_results"
    env = nnunet_env(folders, device="cpu", training=False, base={"nnUNet_n_proc_DA": "4"})
    assert env["nnUNet_raw"] == str(folders.raw)
    assert env["OMP_NUM_THREADS"] == "2" and env["nnUNet_def_n_proc"] == "1" and env["nnUNet_compile"] == "f"
    assert "nnUNet_n_proc_DA" not in env  # never during planning (it crashes planning)
    assert nnunet_env(folders, training=True, base={})["nnUNet_n_proc_DA"] == "0"
    assert str(TRAINER_DIR) in env["nnUNet_extTrainer"].split(os.pathsep)
    other = NnunetFolders.beside(tmp_path / "x" / "Dataset001_A")
    assert other.preprocessed == tmp_path / "x" / "nnUNet_preprocessed"
    with pytest.raises(ValueError, match="'cpu' or 'cuda'"):
        nnunet_env(folders, device="gpu")


def test_train_config_validation_and_model_folder(tmp_path):
    d = tmp_path / "nnUNet_raw" / "Dataset501_Femur"
    with pytest.raises(ValueError, match=r"dataset\.json"):
        TrainConfig(d)
    d.mkdir(parents=True)
    (d / "dataset.json").write_text("{}")
    with pytest.raises(ValueError, match="DatasetNNN_Name"):
        TrainConfig(tmp_path)
    with pytest.raises(ValueError, match="fold"):
        TrainConfig(d, fold=-1)
    cfg = TrainConfig(d, fold=0)
    assert cfg.dataset_id == 501 and cfg.trainer_name == "nnUNetTrainerFluoCPU"
    assert model_folder(cfg) == tmp_path / "nnUNet_results" / "Dataset501_Femur" / (
        "nnUNetTrainerFluoCPU__nnUNetPlans__2d")
    gpu = TrainConfig(d, device="cuda")
    assert gpu.trainer_name == "nnUNetTrainer"
    assert TrainConfig(d, device="cuda", epochs=50).trainer_name == "nnUNetTrainerFluoEpochs"
    assert TrainConfig(d, target_spacing_mm=(1.0, 1.0)).plans_name == "nnUNetPlans_sp1x1"
    light = TrainConfig(d, target_spacing_mm=(1.0, 1.0), features_base=16)
    assert light.plans_name == "nnUNetPlans_sp1x1_f16" and light.base_plans_name == "nnUNetPlans_sp1x1"
    with pytest.raises(ValueError, match="features_base"):
        TrainConfig(d, features_base=0)


def test_lighter_plans_scale_every_stage_and_keep_the_data():
    from fluo_segment.train import lighter_plans

    plans = {"plans_name": "nnUNetPlans", "configurations": {"2d": {
        "data_identifier": "nnUNetPlans_2d",
        "architecture": {"arch_kwargs": {"features_per_stage": [32, 64, 128, 256, 512, 512], "n_stages": 6}}}}}
    out = lighter_plans(plans, 16, "nnUNetPlans_f16")
    kw = out["configurations"]["2d"]["architecture"]["arch_kwargs"]
    assert kw["features_per_stage"] == [16, 32, 64, 128, 256, 256] and kw["n_stages"] == 6
    assert out["plans_name"] == "nnUNetPlans_f16"
    assert out["configurations"]["2d"]["data_identifier"] == "nnUNetPlans_2d"
    assert plans["configurations"]["2d"]["architecture"]["arch_kwargs"]["features_per_stage"][0] == 32  # a copy
    with pytest.raises(ValueError, match="features_per_stage"):
        lighter_plans({"configurations": {}}, 16, "x")


def test_nnunet_finds_our_trainers_by_name():
    """nnU-Net's own lookup (used by nnUNetv2_train and nnUNetPredictor) finds the Fluo trainers."""
    code = (
        "from nnunetv2.utilities.find_objects import recursive_find_trainer_class_by_name as f\n"
        "import os; os.environ['FLUO_NNUNET_EPOCHS'] = '3'\n"
        "c = f('nnUNetTrainerFluoCPU'); print(c.__name__, c.__mro__[1].__name__)\n"
        "print(f('nnUNetTrainerFluoEpochs').__name__)\n"
    )
    env = nnunet_env(device="cpu")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "nnUNetTrainerFluoCPU nnUNetTrainer" in r.stdout and "nnUNetTrainerFluoEpochs" in r.stdout


def test_trainer_module_imports_nothing_of_ours():
    text = (TRAINER_DIR / "fluo_trainers.py").read_text()
    imports = [ln for ln in text.splitlines() if ln.lstrip().startswith(("import ", "from "))]
    assert imports and not any("fluo" in ln for ln in imports)
    assert Path(TRAINER_DIR / "__init__.py").is_file()
