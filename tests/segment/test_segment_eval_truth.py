"""`fluo eval segment` estimates from what a lab has, and reads truth only to compare (issue 13).

The camera is the session's calibration, the knee is taken at each frame's paired exposure pulse, the
phantom's truth is read in ``_truth_for_comparison`` alone (checked on the module's source), the
estimates do not change when truth/ is gone, and every frame counts (unpaired ones listed, empty true
masks scored). One small calibrated phantom (easy, 1.5 s at scale 0.1, two pulses dropped), about
30 s to write; the evaluation is the classical baseline's (no model needed).
"""

from __future__ import annotations

import ast
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml
from _segment_helpers import make_calibrated_phantoms

import fluo_segment.evaluate as ev


def truth_reads_outside_comparison(source: str) -> list[str]:
    """``"function:line what"`` for every truth read outside ``_truth_for_comparison``.

    A read is ``load_truth`` (called, imported or passed on), ``truth.<anything>`` (the loaded
    :class:`fluo_common.truth.Truth`) or an import of :mod:`fluo_common.truth`. A parameter named
    ``truth`` holding a mask (``dice(pred, truth)``) is not one.
    """
    bad: list[str] = []

    def visit(node, func):
        for child in ast.iter_child_nodes(node):
            f = child.name if isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef) else func
            what = None
            if isinstance(child, ast.Name) and child.id == "load_truth":
                what = "load_truth"
            elif isinstance(child, ast.Attribute) and isinstance(child.value, ast.Name) and child.value.id == "truth":
                what = f"truth.{child.attr}"
            elif isinstance(child, ast.Attribute) and child.attr == "load_truth":
                what = "load_truth"
            elif isinstance(child, ast.ImportFrom) and child.module == "fluo_common.truth":
                what = "import fluo_common.truth"
            elif isinstance(child, ast.Import) and any(a.name == "fluo_common.truth" for a in child.names):
                what = "import fluo_common.truth"
            if what and f != "_truth_for_comparison":
                bad.append(f"{f}:{child.lineno} {what}")
            visit(child, f)

    visit(ast.parse(source), "<module>")
    return bad


def test_truth_is_read_only_in_truth_for_comparison():
    src = Path(ev.__file__).read_text()
    assert "def _truth_for_comparison" in src
    bad = truth_reads_outside_comparison(src)
    assert not bad, f"{ev.__file__} reads truth outside _truth_for_comparison: {bad}"
    doc = ev.__doc__
    assert "_truth_for_comparison" in doc and "masks" in doc and "only" in doc


def test_the_check_catches_a_truth_read_in_an_estimate():
    leak = ("def _estimates(session):\n    from fluo_common.truth import load_truth\n"
            "    truth = load_truth(session.root)\n    return truth.intrinsics\n")
    assert [b.split(" ", 1)[1] for b in truth_reads_outside_comparison(leak)] == [
        "import fluo_common.truth", "load_truth", "truth.intrinsics"]
    ok = ("def _truth_for_comparison(session):\n    from fluo_common.truth import load_truth\n"
          "    truth = load_truth(session.root)\n    return truth.mask(0)\n"
          "def estimate(session):\n    return session.has_truth\n")
    assert truth_reads_outside_comparison(ok) == []


def test_every_frame_scores_empty_truth_included():
    empty, blob = np.zeros((8, 8), bool), np.zeros((8, 8), bool)
    blob[2:5, 2:5] = True
    fp = ev.compare_masks(blob, empty)
    assert fp["dice"] == 0.0 and fp["case"] == "false_positive" and fp["hd95_px"] == float("inf")
    both = ev.compare_masks(empty, empty)
    assert both["dice"] == 1.0 and both["case"] == "both_empty" and both["hd95_px"] == 0.0
    assert ev.compare_masks(empty, blob)["case"] == "missed" and ev.compare_masks(empty, blob)["dice"] == 0.0
    assert ev.compare_masks(blob, blob) == {"dice": 1.0, "hd95_px": 0.0, "case": "overlap"}


@pytest.fixture(scope="module")
def walk(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("segment_eval_truth")
    (w,) = make_calibrated_phantoms([(root / "walk", ["--seed", "3", "--seconds", "1.5", "--scale", "0.1",
                                                      "--drop-pulses", "2"])])
    return w


@pytest.fixture(scope="module")
def with_truth(walk) -> dict:
    return ev.evaluate_session(walk, None)


def test_the_camera_is_the_sessions_calibration(walk, with_truth):
    assert Path(with_truth["calibration_file"]) == (walk.parent / "walk_box" / "calibration.yaml").resolve()
    assert with_truth["truth"] is True


def test_every_frame_counts_and_unpaired_frames_are_listed(walk, with_truth):
    from fluo_common.truth import load_truth  # the test may read truth: it checks the report

    truth = load_truth(walk)
    dropped = {int(a) for a, pf in zip(truth.frame_indices, truth.pulse_for_frame, strict=True) if pf < 0}
    assert len(dropped) == 2
    res = with_truth
    assert res["frames"] == len(truth.frame_indices) == res["scored_frames"]
    assert {u["frame_index"] for u in res["unpaired_frames"]} == dropped
    assert all(u["reason"] == ev.NO_PULSE_REASON for u in res["unpaired_frames"])
    for row in res["per_frame"]:
        assert "baseline_dice" in row  # scored, unpaired or not
        assert (row["pulse_index"] is None) == (row["frame_index"] in dropped)
    assert res["truth_empty_frames"] == sum(1 for r in res["per_frame"] if r["truth_empty"])
    assert res["baseline_false_positive_frames"] + res["baseline_both_empty_frames"] == res["truth_empty_frames"]


def test_estimates_are_made_without_truth(walk, with_truth, tmp_path):
    lab = tmp_path / "walk"
    shutil.copytree(walk, lab, ignore=shutil.ignore_patterns("truth"))
    (tmp_path / "walk_box").mkdir()
    shutil.copy(walk.parent / "walk_box" / "calibration.yaml", tmp_path / "walk_box" / "calibration.yaml")
    with pytest.raises(ValueError, match="no truth/ folder"):
        ev.evaluate_session(lab, None)
    res = ev.evaluate_session(lab, None, require_truth=False)
    assert res["truth"] is False and res["frames"] == with_truth["frames"]
    assert res["unpaired_frames"] == with_truth["unpaired_frames"]
    assert not {k for k in res if "dice" in k or "hd95" in k}  # only the errors are missing
    for a, b in zip(res["per_frame"], with_truth["per_frame"], strict=True):
        assert not {k for k in a if "dice" in k or "hd95" in k or k.endswith("case") or k.startswith("truth")}
        assert {k: b[k] for k in a} == a  # the same estimates: knee, pulse, baseline mask size


def test_no_calibration_is_refused_naming_the_field(walk, tmp_path):
    from fluo_mocap_bringup.cli import run_subcommand

    lab = tmp_path / "walk"
    shutil.copytree(walk, lab)  # ../walk_box/calibration.yaml is not beside the copy
    with pytest.raises(ValueError, match=r"calibration\.file"):
        ev.evaluate_session(lab, None)
    with pytest.raises(ValueError, match=r"calibration\.file"):
        ev.evaluate_session(walk, None, calibration=tmp_path / "none.yaml")
    meta = yaml.safe_load((lab / "session.yaml").read_text())
    del meta["calibration"]["file"]
    (lab / "session.yaml").write_text(yaml.safe_dump(meta))
    with pytest.raises(ValueError, match=r"'calibration\.file' is missing"):
        ev.evaluate_session(lab, None)
    assert run_subcommand("fluo eval segment", "fluo_segment.evaluate", [str(lab), "--baseline-only"]) == 2
    # --calibration stands in for the field
    res = ev.evaluate_session(lab, None, calibration=walk.parent / "walk_box" / "calibration.yaml", max_frames=3)
    assert res["frames"] == 3 and "baseline_dice_mean" in res


def test_baseline_only_plots_draw_the_baseline_masks(walk, tmp_path, monkeypatch):
    """Without a model the overlay figure shows the classical baseline's mask (it drew an empty one)."""
    import fluo_segment.predict as predict

    drawn = []
    real = predict.overlay

    def spy(image, mask, **kw):
        drawn.append(int(np.count_nonzero(mask)))
        return real(image, mask, **kw)

    monkeypatch.setattr(predict, "overlay", spy)
    res = ev.evaluate_session(walk, None, plots_dir=tmp_path, max_frames=4)
    assert (tmp_path / "segment_overlays.png").is_file()
    assert len(res["per_frame"]) == 4
    assert len(drawn) == 4 and all(drawn), drawn  # the baseline finds something on every frame shown
