"""nnU-Net dataset export: layout, naming, splits, refusals (no training here)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from _segment_helpers import make_phantoms

from fluo_segment.cli import cases_from_session, dataset_main, masks_in_folder, read_mask_file
from fluo_segment.dataset import (
    Case,
    DatasetError,
    cases_from_series,
    dataset_folder_name,
    export_dataset,
    image_level_splits,
    subject_level_splits,
)
from fluo_segment.synthetic import synthetic_frames


def _cases(n=6, subjects=3, size=48):
    fr = synthetic_frames(n, size, seed=3)
    return [Case(f"femur_S{i % subjects}_t_{i:04d}", f"S{i % subjects}", "t", f.image, f.mask, (0.4, 0.5), i)
            for i, f in enumerate(fr)]


def test_layout_naming_and_pixels_unchanged(tmp_path):
    import SimpleITK as sitk  # noqa: N813

    cases = _cases()
    d = export_dataset(cases, tmp_path, dataset_id=7)
    assert d.name == "Dataset007_Femur"
    dj = json.loads((d / "dataset.json").read_text())
    assert dj["channel_names"] == {"0": "fluoroscopy"}
    assert dj["labels"] == {"background": 0, "femur": 1}
    assert dj["numTraining"] == 6 and dj["file_ending"] == ".nii.gz"
    c = cases[2]
    img = sitk.ReadImage(str(d / "imagesTr" / f"{c.case_id}_0000.nii.gz"))
    lab = sitk.ReadImage(str(d / "labelsTr" / f"{c.case_id}.nii.gz"))
    a = sitk.GetArrayFromImage(img)
    assert a.dtype == c.image.dtype and np.array_equal(a, c.image)  # no intensity change, no crop
    assert np.array_equal(sitk.GetArrayFromImage(lab).astype(bool), c.mask)
    assert img.GetSpacing() == pytest.approx((0.5, 0.4))  # SimpleITK (x = column, y = row)
    meta = json.loads((d / "cases.json").read_text())
    assert meta["cases"][c.case_id]["subject"] == c.subject


def test_image_level_five_folds_like_the_thesis(tmp_path):
    cases = _cases()
    d = export_dataset(cases, tmp_path, dataset_id=8)
    splits = json.loads((d / "splits_final.json").read_text())
    assert len(splits) == 5
    ids = {c.case_id for c in cases}
    vals = [v for s in splits for v in s["val"]]
    assert sorted(vals) == sorted(ids)  # every image validated exactly once
    for s in splits:
        assert set(s["train"]) | set(s["val"]) == ids and not set(s["train"]) & set(s["val"])
    # nnU-Net's own generator: same folds as nnU-Net would make
    from nnunetv2.utilities.crossval_split import generate_crossval_split

    ref = generate_crossval_split(sorted(ids), seed=12345, n_splits=5)
    assert [sorted(s["val"]) for s in splits] == [sorted(r["val"]) for r in ref]
    assert len(image_level_splits(["a", "b", "c"])) == 3  # fewer images than folds: leave-one-out


def test_subject_level_split_never_mixes_subjects(tmp_path):
    cases = _cases(n=9, subjects=3)
    d = export_dataset(cases, tmp_path, dataset_id=9, split="subject")
    splits = json.loads((d / "splits_final.json").read_text())
    subj = {c.case_id: c.subject for c in cases}
    assert len(splits) == 3
    for s in splits:
        assert not {subj[c] for c in s["train"]} & {subj[c] for c in s["val"]}
    with pytest.raises(DatasetError, match="at least 2 subjects"):
        subject_level_splits({"a": "S0", "b": "S0"})


def test_refuses_size_mismatch_empty_mask_and_duplicates(tmp_path):
    c = _cases(n=3)
    bad = Case("femur_x_t_0001", "x", "t", c[0].image, c[0].mask[:-1], (1.0, 1.0), 1, source="lab/frame1.png")
    with pytest.raises(DatasetError, match=r"does not match the image size"):
        export_dataset([*c, bad], tmp_path, dataset_id=10)
    empty = Case("femur_x_t_0002", "x", "t", c[0].image, np.zeros_like(c[0].mask), (1.0, 1.0), 2)
    with pytest.raises(DatasetError, match="empty"):
        export_dataset([*c, empty], tmp_path, dataset_id=10)
    with pytest.raises(DatasetError, match="twice"):
        export_dataset([*c, c[0]], tmp_path, dataset_id=10)
    export_dataset(c, tmp_path, dataset_id=10)
    with pytest.raises(DatasetError, match="already exists"):
        export_dataset(c, tmp_path, dataset_id=10)
    export_dataset(c, tmp_path, dataset_id=10, overwrite=True)
    with pytest.raises(DatasetError, match=r"1\.\.999"):
        dataset_folder_name(1000)


def test_lab_mask_files_png_and_nifti(tmp_path):
    import cv2
    import SimpleITK as sitk  # noqa: N813

    m = np.zeros((20, 30), bool)
    m[5:10, 8:20] = True
    cv2.imwrite(str(tmp_path / "0017.png"), m.astype(np.uint8) * 255)
    sitk.WriteImage(sitk.GetImageFromArray(m.astype(np.uint8)), str(tmp_path / "frame_3.nii.gz"))
    (tmp_path / "notes.txt").write_text("ignored")
    found = masks_in_folder(tmp_path)
    assert sorted(found) == [3, 17]
    assert np.array_equal(read_mask_file(found[17]), m)
    assert np.array_equal(read_mask_file(found[3]), m)
    with pytest.raises(DatasetError, match="must be"):
        read_mask_file(tmp_path / "notes.txt")


@pytest.fixture(scope="module")
def small_session(tmp_path_factory):
    out = tmp_path_factory.mktemp("ph") / "walk"
    return make_phantoms([(out, {"seed": 4, "scale": 0.08, "seconds": 2.0})])[0]


def test_session_export_with_truth_and_with_lab_masks(small_session, tmp_path, capsys):
    import cv2

    from fluo_common.io.dicom import read_fluoro
    from fluo_common.truth import load_truth

    cases = cases_from_session(small_session, every=2, skip_empty=True)
    series, truth = read_fluoro(small_session / "fluoro"), load_truth(small_session)
    assert cases and all(c.image.shape == (series.rows, series.columns) for c in cases)
    pos = truth.frame_position(cases[0].frame_index)
    assert np.array_equal(cases[0].mask, truth.mask(pos))
    assert np.array_equal(cases[0].image, series.frame(pos))

    masks = tmp_path / "masks"
    masks.mkdir()
    for a in (2, 5):
        p = truth.frame_position(a)
        cv2.imwrite(str(masks / f"{a:04d}.png"), truth.mask(p).astype(np.uint8) * 255)
    lab = cases_from_session(small_session, masks=masks)
    assert [c.frame_index for c in lab] == [2, 5]

    assert dataset_main([str(small_session), "--masks", str(masks), "--out", str(tmp_path / "raw"), "--id", "11"]) == 0
    assert "2 cases" in capsys.readouterr().out
    assert sorted(p.name for p in (tmp_path / "raw" / "Dataset011_Femur" / "labelsTr").iterdir()) == [
        "femur_" + c.case_id.split("_", 1)[1] + ".nii.gz" for c in lab]
    with pytest.raises(DatasetError, match="appears twice"):  # the same session given twice
        dataset_main([str(small_session), str(small_session), "--out", str(tmp_path / "raw2"), "--id", "12",
              "--skip-empty"])
    with pytest.raises(DatasetError, match="once per session"):
        dataset_main([str(small_session), str(small_session), "--masks", str(masks), "--out", str(tmp_path),
                      "--id", "13"])


def test_session_export_refuses_mask_of_wrong_size(small_session, tmp_path):
    import cv2

    masks = tmp_path / "m"
    masks.mkdir()
    cv2.imwrite(str(masks / "0001.png"), np.full((7, 9), 255, np.uint8))
    with pytest.raises(DatasetError, match="does not match"):
        cases_from_session(small_session, masks=masks)
    cv2.imwrite(str(masks / "0001.png"), np.zeros((10, 10), np.uint8))
    (masks / "0001.png").unlink()
    cv2.imwrite(str(masks / "0999.png"), np.zeros((10, 10), np.uint8))
    with pytest.raises(DatasetError, match="does not have"):
        cases_from_session(small_session, masks=masks)


def test_cases_from_series_takes_arrays_not_files():
    from types import SimpleNamespace

    fr = synthetic_frames(4, 32, seed=5)
    series = SimpleNamespace(acquisition_indices=[0, 1, 3, 4], n_frames=4, frame=lambda p: fr[p].image)
    session = SimpleNamespace(subject="S9", trial="t1", pixel_spacing_mm=(0.4, 0.5), root="mem", fluoro_path="mem/f",
                              truth_dir="mem/truth")
    cases = cases_from_series(session, series, masks={3: fr[2].mask, 0: fr[0].mask}, mask_sources={3: "m3.png"})
    assert [c.frame_index for c in cases] == [0, 3] and np.array_equal(cases[1].image, fr[2].image)
    with pytest.raises(DatasetError, match=r"m2\.png: masks for frames \[2\]"):
        cases_from_series(session, series, masks={2: fr[0].mask}, mask_sources={2: "m2.png"})
    with pytest.raises(DatasetError, match="no truth"):
        cases_from_series(session, series)
    with pytest.raises(DatasetError, match=r"m3\.png"):  # an empty mask names its file
        cases_from_series(session, series, masks={3: np.zeros((32, 32), bool)}, mask_sources={3: "m3.png"})
