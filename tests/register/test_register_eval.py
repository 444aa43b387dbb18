"""``fluo eval register`` (issue 14): the strategy x metric table from a phantom session's calibration, and
each miss attributed to the metric or to the search by scoring the result and the truth the same way."""

from __future__ import annotations

import json

import numpy as np
import pytest
from _segment_helpers import make_calibrated_phantoms


@pytest.fixture(scope="module")
def walk(tmp_path_factory):
    root = tmp_path_factory.mktemp("reg_eval")
    (s,) = make_calibrated_phantoms([(root / "walk", ["--seed", "5", "--scale", "0.125", "--seconds", "0.8"])])
    return s


@pytest.fixture(scope="module")
def evaluated(walk, tmp_path_factory):
    from fluo_register.evaluate import main

    out = tmp_path_factory.mktemp("reg_eval_out")
    rc = main([str(walk), "--frames", "2", "--strategies", "reference,mocap_normal", "--metrics", "ncc",
               "--reference-starts", "2", "--json", "--out", str(out / "report.json"), "--plots", str(out)])
    assert rc == 0
    return json.loads((out / "report.json").read_text()), out


@pytest.mark.timeout(400)
def test_the_table_has_every_cell_with_its_counts(evaluated):
    report, out = evaluated
    assert report["strategies"] == ["reference", "mocap_normal"] and report["metrics"] == ["ncc"]
    assert report["frames"] == 2 and report["camera"]["file"].endswith("calibration.yaml")
    ref, moc = report["table"]["reference"]["ncc"], report["table"]["mocap_normal"]["ncc"]
    assert ref["registrations"] == 4 and moc["registrations"] == 2
    rows = report["registrations"]
    assert len(rows) == 6 and all(r["ok"] for r in rows)
    for cell, strategy in ((ref, "reference"), (moc, "mocap_normal")):
        mine = [r for r in rows if r["strategy"] == strategy]
        misses = [r for r in mine if not r["success"]]
        assert cell["success_rate"] == pytest.approx(1 - len(misses) / len(mine), abs=1e-4)
        assert sum(cell["failure_cause"].values()) == len(misses)
    assert (out / "register_errors.png").stat().st_size > 0 and (out / "register_summary.png").stat().st_size > 0


@pytest.mark.timeout(400)
def test_every_miss_names_its_cause_from_the_two_scores(evaluated):
    report, _ = evaluated
    for r in report["registrations"]:
        if r["success"]:
            assert "failure_cause" not in r
            continue
        assert np.isfinite(r["result_score_fine"]) and np.isfinite(r["truth_score_fine"])
        expected = "metric" if r["result_score_fine"] <= r["truth_score_fine"] else "search"
        assert r["failure_cause"] == expected
        # the search's own fine score and the re-scored result are the same cost of the same pose
        assert r["result_score_fine"] == pytest.approx(r["score"], abs=0.02)
