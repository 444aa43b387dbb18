"""nnU-Net mechanics end to end with a tiny model (synthetic 64x64 frames, 1 epoch x 3 iterations):
export -> nnU-Net planning/preprocessing/training (subprocess) -> standard model folder -> predictor,
predict CLI, segmentation node. Accuracy is tested on phantom frames in test_segment_train.py."""

from __future__ import annotations

import json
import os
import time

import numpy as np
import pytest

from fluo_segment.dataset import Case, export_dataset
from fluo_segment.synthetic import synthetic_frames

SIZE = 64


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    from fluo_segment.train import TrainConfig, train

    root = tmp_path_factory.mktemp("tiny")
    frames = synthetic_frames(8, SIZE, seed=7, markers=True)
    cases = [Case(f"femur_T{i % 2}_t_{i:04d}", f"T{i % 2}", "t", f.image, f.mask, (0.8, 0.8), i)
             for i, f in enumerate(frames)]
    d = export_dataset(cases, root / "nnUNet_raw", dataset_id=981)
    t0 = time.monotonic()
    model = train(TrainConfig(d, fold=0, epochs=1, iterations=3))
    return {"model": model, "dataset": d, "train_s": time.monotonic() - t0, "root": root}


def test_training_writes_nnuners_standard_folders(tiny_model):
    m, root = tiny_model["model"], tiny_model["root"]
    assert m == root / "nnUNet_results" / "Dataset981_Femur" / "nnUNetTrainerFluoCPU__nnUNetPlans__2d"
    for rel in ("plans.json", "dataset.json", "fold_0/checkpoint_final.pth", "fold_0/debug.json"):
        assert (m / rel).is_file(), rel
    pre = root / "nnUNet_preprocessed" / "Dataset981_Femur"
    assert json.loads((pre / "splits_final.json").read_text()) == json.loads(
        (tiny_model["dataset"] / "splits_final.json").read_text())  # our folds, not nnU-Net's own
    debug = json.loads((m / "fold_0" / "debug.json").read_text())
    assert int(debug["num_epochs"]) == 1 and int(debug["num_iterations_per_epoch"]) == 3


def test_a_lighter_plan_trains_on_the_same_data_with_a_quarter_of_the_weights(tiny_model):
    """``--features-base 16`` (issue 15): nnU-Net's network with half the features per stage, trained by
    nnU-Net from the same preprocessed data, loaded and run by the predictor."""
    from fluo_segment.predict import FemurSegmenter, PredictorConfig
    from fluo_segment.train import TrainConfig, train

    # its own results folder (the other tests find the one model of the default folder); the same preprocessed one
    light = train(TrainConfig(tiny_model["dataset"], fold=0, epochs=1, iterations=3, features_base=16,
                              results=tiny_model["root"] / "nnUNet_results_light"))
    assert light.name == "nnUNetTrainerFluoCPU__nnUNetPlans_f16__2d"
    plans = json.loads((light / "plans.json").read_text())
    full = json.loads((tiny_model["model"] / "plans.json").read_text())
    feats = plans["configurations"]["2d"]["architecture"]["arch_kwargs"]["features_per_stage"]
    assert feats == [f // 2 for f in full["configurations"]["2d"]["architecture"]["arch_kwargs"]["features_per_stage"]]
    # the same preprocessed data (nnU-Net did not preprocess again)
    assert plans["configurations"]["2d"]["data_identifier"] == full["configurations"]["2d"]["data_identifier"]
    segs = [FemurSegmenter(m, PredictorConfig(threads=2)) for m in (tiny_model["model"], light)]
    n_weights = [sum(p.numel() for p in s._predictor.network.parameters()) for s in segs]
    assert 0.2 < n_weights[1] / n_weights[0] < 0.3, n_weights  # ~1/4: weights go with in x out features
    img = synthetic_frames(1, SIZE, seed=5)[0].image
    assert segs[1].predict(img).shape == (SIZE, SIZE)


def test_predictor_loads_once_and_predicts_any_size(tiny_model):
    from fluo_segment.predict import FemurSegmenter, PredictorConfig, find_model_folder

    assert find_model_folder(tiny_model["model"].parent) == tiny_model["model"]
    seg = FemurSegmenter(tiny_model["model"], PredictorConfig(threads=2))
    assert seg.model_spacing_mm == pytest.approx((0.8, 0.8))
    img = synthetic_frames(1, (70, 90), seed=99)[0].image
    m = seg.predict(img)
    assert m.shape == (70, 90) and m.dtype == bool and seg.last_ms > 0
    m2 = seg.predict(img, spacing_mm=(0.4, 0.4))  # finer pixels: nnU-Net resamples in and back out
    assert m2.shape == (70, 90)
    with pytest.raises(ValueError, match="2-D"):
        seg.predict(img[None])


def test_single_model_keeps_weights_and_threads_and_matches_nnunets_predictor(tiny_model, monkeypatch):
    import torch
    from nnunetv2.inference.predict_from_raw_data import nnUNetPredictor

    from fluo_segment.predict import FemurSegmenter, PredictorConfig

    seg = FemurSegmenter(tiny_model["model"], PredictorConfig(threads=2))
    stock = nnUNetPredictor(tile_step_size=0.5, use_gaussian=True, use_mirroring=False,
                            perform_everything_on_device=False, device=torch.device("cpu"), verbose=False,
                            verbose_preprocessing=False, allow_tqdm=False)
    stock.initialize_from_trained_model_folder(str(tiny_model["model"]), use_folds=None,
                                               checkpoint_name="checkpoint_final.pth")
    net = type(seg._predictor.network)
    loads, threads = [], []
    real_load, real_forward = net.load_state_dict, net.forward
    monkeypatch.setattr(net, "load_state_dict", lambda self, *a, **k: loads.append(1) or real_load(self, *a, **k))
    monkeypatch.setattr(net, "forward",
                        lambda self, x: threads.append(torch.get_num_threads()) or real_forward(self, x))
    for i, sp in enumerate([None, (0.4, 0.4), None]):
        img = synthetic_frames(1, (70, 90), seed=200 + i)[0].image
        ours = seg.predict(img, spacing_mm=sp)
        n_ours = len(loads)
        assert threads and set(threads) == {2}  # every forward pass of every tile
        threads.clear()
        props = {"spacing": [999.0, *(seg.model_spacing_mm if sp is None else sp)]}
        ref = np.asarray(stock.predict_single_npy_array(img.astype(np.float32)[None, None], props, None, None,
                                                        False))[0] > 0
        assert len(loads) == n_ours + 1  # nnU-Net's own predictor copies the weights in for every frame
        assert threads and set(threads) == {1}  # and caps torch at nnUNet_def_n_proc = 1 meanwhile
        threads.clear()
        assert ref.shape == ours.shape and np.mean(ref != ours) < 1e-3
    assert len(loads) == 3 + 1  # ours: once, at the first frame


def test_predict_cli_writes_masks_overlays_and_nifti(tiny_model, tmp_path):
    import cv2
    import SimpleITK as sitk  # noqa: N813

    from fluo_segment.cli import main

    imgs = sorted((tiny_model["dataset"] / "imagesTr").glob("*_0000.nii.gz"))[:2]
    png = tmp_path / "frame_png.png"
    cv2.imwrite(str(png), (np.asarray(synthetic_frames(1, SIZE, seed=3)[0].image) >> 4).astype(np.uint8))
    out = tmp_path / "out"
    assert main(["predict", str(tiny_model["model"]), *map(str, imgs), str(png), "--out", str(out),
                 "--rotate", "1", "--figure", str(tmp_path / "fig.jpg")]) == 0
    fig = cv2.imread(str(tmp_path / "fig.jpg"))
    assert fig is not None and fig.shape[1] > fig.shape[0]  # three panels side by side
    for p in imgs:
        stem = p.name.split(".")[0]
        assert (out / f"{stem}_overlay.png").is_file() and (out / f"{stem}_mask.png").is_file()
        ref, m = sitk.ReadImage(str(p)), sitk.ReadImage(str(out / f"{stem}_mask.nii.gz"))
        assert m.GetSize() == ref.GetSize() and m.GetSpacing() == ref.GetSpacing()
    assert cv2.imread(str(out / "frame_png_mask.png"), cv2.IMREAD_UNCHANGED).shape == (SIZE, SIZE)


@pytest.mark.ros
def test_node_with_the_nnunet_model(tiny_model, tmp_path):
    from fluo_common.domains import TEST_DOMAINS, pick_domain_id

    os.environ.setdefault("ROS_DOMAIN_ID", str(pick_domain_id(TEST_DOMAINS, 93)))
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    import fluo_common.ros  # noqa: F401

    rclpy = pytest.importorskip("rclpy")
    from rclpy.parameter import Parameter

    from fluo_common.frames import XRAY_DETECTOR
    from fluo_common.ros.messages import image_to_msg
    from fluo_segment.nodes.segmentation_node import SegmentationNode

    ctx = rclpy.context.Context()
    rclpy.init(context=ctx)
    try:
        node = SegmentationNode(context=ctx, parameter_overrides=[
            Parameter("model", value=str(tiny_model["model"])), Parameter("leg", value="left")])
        published = []
        node._mask_pub.publish = published.append  # observe the worker's output directly
        try:
            assert node.method == "nnunet"
            image = synthetic_frames(1, SIZE, seed=5)[0].image
            node._on_image(image_to_msg(image, 5_000_000, frame=XRAY_DETECTOR, index=3))
            t_end = time.monotonic() + 30
            while not published and time.monotonic() < t_end:
                time.sleep(0.05)
            assert published and published[0].header.frame_id == "xray_detector#3"
            assert published[0].encoding == "mono8" and published[0].height == SIZE
            s = node.summary()
            assert s["segmented"] == 1 and s["not_isolated"] == 1 and s["ms_per_frame"] > 0  # no markers
        finally:
            node.close()
            node.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)
