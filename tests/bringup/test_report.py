"""The report of ``fluo demo`` (``make run``): summary rows from hand-made step JSON, the files it writes,
the demo's progress lines, and the HTML in a headless Chromium (every figure loaded, the summary there).

The Chromium tests skip with the reason when ``chromium`` is not installed and fail under ``CI=true``
(``.ci/run`` installs it).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fluo_mocap_bringup.report import build_report, render_html, summary_rows, terminal_table, write_report
from fluo_mocap_bringup.report.build import Goal, gap_text, pair_gaps, segment_extremes
from fluo_mocap_bringup.report.thesis import THESIS_PROJECTION, THESIS_SEGMENT, THESIS_SYNC

REPORT_SRC = Path(__file__).resolve().parents[2] / "src/fluo_mocap_bringup/fluo_mocap_bringup/report"


def _absent(reason: str) -> None:
    """Skip with ``reason``; under ``CI=true`` fail with it (as tests/conftest.py does for shared data)."""
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail(f"CI=true: {reason}")
    pytest.skip(reason)


def _step(stage: str, js=None, *, rc: int = 0, tail: str = "", plots=()) -> dict:
    return {"name": f"eval {stage}", "stage": stage, "command": f"fluo eval {stage} S --json", "returncode": rc,
            "seconds": 1.5, "json": js, "tail": tail, "plots": list(plots)}


SYNC_OK = {"frames": 60, "timing_mean_ms": 1.0, "timing_sd_ms": 0.2, "timing_max_ms": 1.5,
           "xcorr_peak_lag_ms": 0.4, "xcorr_peak_r": 0.5, "exposure_time_error_ms_mean": 0.3,
           "xcorr_signal": "projected"}


def _rows(rows, stage):
    return {r["key"]: r for r in rows if r["stage"] == stage}


def test_summary_rows_pass_fail_and_thesis_from_its_constant():
    rows = _rows(summary_rows([_step("sync", SYNC_OK)]), "sync")
    assert rows["timing_mean_ms"]["status"] == "pass" and rows["timing_mean_ms"]["pass"] is True
    assert rows["timing_mean_ms"]["thesis"] == THESIS_SYNC["timing_mean_ms"]
    assert rows["xcorr_peak_r"]["status"] == "fail" and rows["xcorr_peak_r"]["pass"] is False  # 0.5 < 0.93
    assert rows["xcorr_peak_lag_ms"]["status"] == "pass"
    assert rows["exposure_time_error_ms_mean"]["thesis"] is None  # the thesis has no number: shown "—"
    worse = _rows(summary_rows([_step("sync", SYNC_OK | {"timing_mean_ms": 2.5, "xcorr_peak_lag_ms": -6.0})]),
                  "sync")
    assert worse["timing_mean_ms"]["status"] == "fail" and worse["xcorr_peak_lag_ms"]["status"] == "fail"


def test_a_missing_stage_and_a_failed_step_are_rows_and_the_others_still_score():
    tail = "Traceback (most recent call last):\n  ...\nValueError: box/session.yaml: no field 'sid_mm'"
    steps = [_step("sync", SYNC_OK), _step("calibrate", None, rc=1, tail=tail),
             _step("projection", {"error_px_mean": 20.0, "error_mm_mean": 4.0, "tube_rms_mm": 0.1})]
    rows = summary_rows(steps)
    cal = [r for r in rows if r["stage"] == "calibrate"]
    assert len(cal) == 1 and cal[0]["status"] == "failed" and cal[0]["pass"] is False
    assert cal[0]["note"] == "ValueError: box/session.yaml: no field 'sid_mm'"
    for stage in ("init", "segment", "register", "run"):
        miss = [r for r in rows if r["stage"] == stage]
        assert len(miss) == 1 and miss[0]["status"] == "missing" and miss[0]["pass"] is None
    proj = _rows(rows, "projection")
    assert proj["error_px_mean"]["status"] == "fail" and proj["error_px_mean"]["thesis"] == THESIS_PROJECTION[
        "error_px_mean"]
    assert proj["error_mm_mean"]["status"] == "pass"
    # a non-zero exit with JSON still counts as failed (its numbers are not trusted)
    bad = summary_rows([_step("sync", SYNC_OK, rc=2, tail="error: --marker: no such marker")])
    assert [r["status"] for r in bad if r["stage"] == "sync"] == ["failed"]
    rep = build_report(steps)
    sec = {s["id"]: s for s in rep["sections"]}
    assert sec["calibrate"]["status"] == "failed" and "no field 'sid_mm'" in sec["calibrate"]["error_tail"]
    assert sec["register"]["status"] == "missing" and rep["counts"]["failed"] == 1
    page = render_html(rep)
    assert "STEP FAILED" in page and "no field &#x27;sid_mm&#x27;" in page and "not run" in page


def test_init_rows_take_the_thesis_tables_from_the_stage_json():
    from fluo_init.evaluate import THESIS_TABLE_3_1, THESIS_TABLE_3_2

    ad = {"signed_translation_error_mm": {"x": 1.0, "y": -40.0, "z": 2.0},
          "signed_rotation_error_deg": {"alpha": 3.0, "beta": 1.0, "gamma": -1.0}}
    js = {"methods": {"AD_AP": ad, "THI": ad}, "method_difference": {"translation_mm": 0.2},
          "thesis": {"table_3_2_signed_mean": THESIS_TABLE_3_2, "table_3_1_difference": THESIS_TABLE_3_1}}
    rows = _rows(summary_rows([_step("init", js)]), "init")
    assert rows["y"]["thesis"] == THESIS_TABLE_3_2["translation_mm"]["y"]
    assert rows["y"]["status"] == "fail"  # |-40| > |-36.4|: worse than the thesis
    assert rows["x"]["status"] == "pass" and rows["gamma"]["status"] == "pass"
    assert rows["method_difference_mm"]["thesis"] == THESIS_TABLE_3_1["translation_mm"]
    # without the thesis tables in the JSON: "—" and no goal to judge, never a retyped number
    bare = _rows(summary_rows([_step("init", {k: v for k, v in js.items() if k != "thesis"})]), "init")
    assert bare["y"]["thesis"] is None and bare["y"]["status"] == "info"


def test_no_thesis_number_of_a_stage_constant_is_retyped_in_the_report_package():
    from fluo_init.evaluate import THESIS_TABLE_3_1, THESIS_TABLE_3_2
    from fluo_register.evaluate import THESIS

    def numbers(d):
        for v in d.values():
            if isinstance(v, dict):
                yield from numbers(v)
            elif isinstance(v, float):
                yield v

    source = "\n".join(p.read_text() for p in REPORT_SRC.glob("*.py"))
    # figure, table and section references ("Fig. 3.8", "thesis 3.1.2") are not numbers
    source = re.sub(r"(Figs?\.|Figures?|Tables?|thesis|section)\s*\d+(\.\d+)*(-\d+(\.\d+)*)?", "", source)
    found = set(re.findall(r"(?<![\w.])\d+\.\d+", source))
    # the thesis numbers the report holds itself (other sections of the thesis) may coincide: 0.32 mm pixels
    own = {f"{v:g}" for d in (THESIS_SYNC, THESIS_PROJECTION, THESIS_SEGMENT) for v in d.values()}
    for v in [*numbers(THESIS_TABLE_3_1), *numbers(THESIS_TABLE_3_2), *numbers(THESIS)]:
        if f"{abs(v):g}" in own:
            continue
        # the pattern reads numbers without their sign: -36.4 is searched as 36.4
        assert f"{abs(v):g}" not in found, f"thesis number {v} retyped in the report package"


def test_segment_rows_say_which_method_and_pick_best_median_worst():
    per = [{"frame_index": i, "baseline_dice": d, "baseline_hd95_px": 3.0 * i} for i, d in
           enumerate([0.5, 0.9, 0.7, float("nan"), 0.2])]
    js = {"model": None, "frames": 5, "baseline_dice_mean": 0.575, "baseline_dice_min": 0.2,
          "baseline_hd95_px_mean": 6.0, "per_frame": per}
    rows = _rows(summary_rows([_step("segment", js)]), "segment")
    assert "classical baseline" in rows["dice_mean"]["quantity"] and rows["dice_mean"]["status"] == "fail"
    assert rows["hd95_px_mean"]["status"] == "fail"  # 6 px > 5 px
    ext = segment_extremes(per, "baseline_dice")
    assert [ext[k]["frame_index"] for k in ("best", "median", "worst")] == [1, 0, 4]  # NaN left out; lower middle
    nn = _rows(summary_rows([_step("segment", {"model": "m/Dataset510", "dice_mean": 0.95, "dice_min": 0.9,
                                                "hd95_px_mean": 2.0})]), "segment")
    assert "nnU-Net" in nn["dice_mean"]["quantity"] and nn["dice_mean"]["status"] == "pass"
    text = build_report([_step("segment", js)], segment_model=None)["sections"][4]["text"]
    assert any("classical baseline" in t for t in text)


def test_run_rows_gaps_drops_and_real_time_factor():
    pairs = [[i, i, 1000 * i] for i in (0, 1, 4, 5, 9)]
    js = {"topics": {"/fluoro/image": 10, "/sync/image": 5}, "pairs": pairs, "n_pairs": 5, "unpaired_images": [2, 3],
          "dropped": 2, "real_time_factor": 0.2,
          "nodes": {"segmentation": {"method": "baseline", "published": {"/segment/mask": 8}, "dropped": 2,
                                     "dropped_indices": [6, 7], "ms_per_frame": 120.0}}}
    assert pair_gaps(pairs) == [(2, 3), (6, 8)] and gap_text(pair_gaps(pairs)) == "2-3, 6-8"
    rows = _rows(summary_rows([_step("run", js, rc=1)], rate=0.25, wall_s=1000.0), "run")
    assert rows["dropped"]["status"] == "fail" and rows["unpaired_images"]["status"] == "fail"
    assert rows["n_pairs"]["status"] == "fail" and "2-3, 6-8" in rows["n_pairs"]["note"]  # 5 of 10 paired
    assert rows["real_time_factor"]["status"] == "fail"  # 0.2 < 0.9 x 0.25
    assert rows["wall_s"]["status"] == "fail"  # over 15 minutes
    sec = build_report([_step("run", js, rc=1)], rate=0.25)["sections"][-1]
    nodes = sec["tables"][2]["rows"]
    assert nodes == [["segmentation", 8.0, 2.0, "6, 7", 120.0, None]]
    assert any("baseline" in t for t in sec["text"])


def test_segment_overlay_tints_the_mask_and_outlines_the_truth():
    from fluo_mocap_bringup.report.segment_views import overlay_rgb

    image = np.tile(np.linspace(0, 1000, 20), (20, 1))
    mask = np.zeros((20, 20), bool)
    mask[2:6, 2:6] = True
    truth = np.zeros((20, 20), bool)
    truth[10:16, 10:16] = True
    rgb = overlay_rgb(image, mask, truth)
    assert rgb.shape == (20, 20, 3) and rgb.dtype == np.uint8
    assert (rgb[3, 3, 1] > rgb[3, 3, 0]) and (rgb[3, 3, 1] > rgb[3, 3, 2])  # green inside the mask
    assert tuple(rgb[10, 12]) == (255, 0, 255) and tuple(rgb[12, 12]) != (255, 0, 255)  # outline, not fill
    assert rgb[18, 0, 0] == rgb[18, 0, 1] == rgb[18, 0, 2]  # grey elsewhere


def test_goal_rejects_an_unknown_operator():
    with pytest.raises(ValueError, match="<=, >=, abs<=, =="):
        Goal("<", 1.0, "x")
    assert Goal("abs<=", None, "thesis").resolve(-2.0).met(1.9) and not Goal("abs<=", 2.0, "x").met(-2.1)


def _png(path: Path, seed: int, size=(60, 90)) -> Path:
    from PIL import Image

    rng = np.random.default_rng(seed)
    Image.fromarray(rng.integers(0, 255, (*size, 3), dtype=np.uint8)).save(path)
    return path


def _fixture_report(tmp_path: Path, *, broken: bool = False) -> tuple[dict, int]:
    plots = tmp_path / "plots" / "sync"
    plots.mkdir(parents=True)
    _png(plots / "fig3_1_sync.png", 1)
    _png(plots / "fig3_2_xcorr.png", 2)
    figs = ["plots/sync/fig3_1_sync.png", "plots/sync/fig3_2_xcorr.png"] + (["plots/sync/gone.png"] if broken else [])
    steps = [_step("sync", SYNC_OK | {"exposure_offset_ms": float("nan")}, plots=figs),
             _step("calibrate", None, rc=1, tail="RuntimeError: boom")]
    return build_report(steps, rate=0.25, wall_s=12.0), len(figs)


def test_write_report_files_strict_json_and_markdown(tmp_path):
    rep, n = _fixture_report(tmp_path)
    paths = write_report(rep, tmp_path)
    back = json.loads(paths["json"].read_text())  # strict JSON: NaN written as null
    assert "NaN" not in paths["json"].read_text()
    assert [f["path"] for f in back["figures"]] == [f["path"] for f in rep["figures"]] and len(back["figures"]) == n
    assert back["figures"][0]["thesis_figure"] == "Fig. 3.1" and back["summary"][0]["stage"] == "sync"
    page = paths["html"].read_text()
    assert page.count("data:image/png;base64,") == n and 'id="summary"' in page
    md = paths["md"].read_text()
    assert "| stage | quantity | ours | thesis | goal | pass/fail |" in md and "STEP FAILED" in md
    table = terminal_table(rep)
    assert table.splitlines()[0].split() == ["stage", "quantity", "ours", "thesis", "goal", "pass/fail"]
    assert "STEP FAILED: RuntimeError: boom" in table


def test_find_segment_model_and_progress_lines(tmp_path, monkeypatch, capsys):
    from fluo_mocap_bringup.cli import demo

    assert demo.find_segment_model(tmp_path) is None
    m = tmp_path / demo.SEGMENT_LONG_RESULTS / "Dataset510_Femur" / "Trainer__Plans__2d"
    (m / "fold_0").mkdir(parents=True)
    (m / "plans.json").write_text("{}")
    assert demo.find_segment_model(tmp_path) is None  # no checkpoint yet
    (m / "fold_0" / "checkpoint_final.pth").write_bytes(b"")
    assert demo.find_segment_model(tmp_path) == m

    script = ("import sys, time\nfor k in range(4):\n    print(f'\\r[{k}/4] frame', end='', file=sys.stderr, "
              "flush=True)\n    time.sleep(0.25)\nprint('{\"ok\": 1}')\n")
    monkeypatch.setattr(demo, "_fluo", lambda args: [sys.executable, "-c", script])
    monkeypatch.setattr(demo, "PROGRESS_EVERY_S", 0.3)
    with open(tmp_path / "log", "w") as log:
        step = demo._run(demo.Step("fake", ["eval", "x", "--json"]), log)
    out = capsys.readouterr().out
    assert step.returncode == 0 and step.json == {"ok": 1}
    assert re.search(r"\[\s*\d+ s\] \[\d/4\] frame", out), out  # the child's progress, passed through
    assert re.search(r"ok in \d+\.\d s", out)


# ---- the page in a real browser ----------------------------------------------------------------------------

def _chromium() -> str:
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        _absent("chromium is not installed (apt-get install chromium)")
    return exe


def _browser(exe: str, page: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([exe, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
                           "--virtual-time-budget=5000", *args, page.resolve().as_uri()],
                          capture_output=True, text=True, timeout=120)


def _dom_counts(dom: str) -> tuple[int, int, list[str]]:
    body = re.search(r"<body[^>]*>", dom)
    assert body, "no <body> in the DOM dump"
    n = re.search(r'data-images="(\d+)"', body.group(0))
    ok = re.search(r'data-images-loaded="(\d+)"', body.group(0))
    assert n and ok, f"the load script did not run: {body.group(0)}"
    marks = re.findall(r'<img[^>]*data-loaded="([01])"', dom)
    return int(n.group(1)), int(ok.group(1)), marks


@pytest.mark.parametrize("embed", [True, False], ids=["embedded", "relative-links"])
def test_chromium_loads_every_figure_and_shows_the_summary(tmp_path, embed):
    exe = _chromium()
    rep, n = _fixture_report(tmp_path)
    page = tmp_path / "report.html"
    page.write_text(render_html(rep, base_dir=tmp_path, embed=embed), encoding="utf-8")
    proc = _browser(exe, page, "--dump-dom")
    assert proc.returncode == 0, proc.stderr[-2000:]
    dom = proc.stdout
    total, loaded, marks = _dom_counts(dom)
    assert total == n == loaded and marks == ["1"] * n
    table = re.search(r'<table id="summary">.*?</table>', dom, re.S)
    assert table and table.group(0).count('data-status="pass"') >= 3
    assert 'data-stage="calibrate" data-status="failed"' in table.group(0)
    if not embed:
        return
    shot = tmp_path / "shot.png"
    proc = _browser(exe, page, f"--screenshot={shot}", "--window-size=1280,2000")
    assert proc.returncode == 0 and shot.is_file(), proc.stderr[-2000:]
    from PIL import Image

    img = np.asarray(Image.open(shot).convert("RGB"))
    assert img.shape == (2000, 1280, 3)
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 200  # text, table colours and the noise figures
    assert (img < 128).any(axis=2).mean() > 0.005  # some dark ink: the page is not blank


def test_chromium_marks_a_missing_figure(tmp_path):
    exe = _chromium()
    rep, n = _fixture_report(tmp_path, broken=True)
    page = tmp_path / "report.html"
    page.write_text(render_html(rep, base_dir=tmp_path), encoding="utf-8")
    proc = _browser(exe, page, "--dump-dom")
    total, loaded, marks = _dom_counts(proc.stdout)
    assert total == n and loaded == n - 1 and marks.count("0") == 1


def test_the_segment_views_read_truth_only_in_their_comparison():
    import importlib.util

    spec = importlib.util.spec_from_file_location("truth_confined", REPORT_SRC.parents[3] / "tests" /
                                                  "test_truth_confined.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    for f in REPORT_SRC.glob("*.py"):
        assert mod.truth_uses_outside_comparison(f.read_text()) == [], f.name


def test_the_demo_graph_gets_a_domain_of_its_own(monkeypatch):
    from fluo_mocap_bringup.cli import demo

    monkeypatch.setenv("ROS_DOMAIN_ID", "42")
    assert demo.demo_domain_id() == 42
    monkeypatch.setenv("ROS_DOMAIN_ID", "")  # set but empty: as unset
    from fluo_common.domains import DEMO_DOMAINS, TEST_DOMAINS

    picked = demo.demo_domain_id()
    assert picked in DEMO_DOMAINS and picked != 0
    monkeypatch.delenv("ROS_DOMAIN_ID")
    assert demo.demo_domain_id() == picked
    # the demo's domains and the tests' are apart: make run beside make test never mixes graphs
    assert not set(DEMO_DOMAINS) & set(TEST_DOMAINS)


def test_the_reports_registration_taste_uses_the_registrations_default_metric():
    """``make run``'s report registers a few frames with one metric; it is the search's default
    (the report's taste had stayed on NCC after GC became the default)."""
    from fluo_mocap_bringup.cli import demo
    from fluo_register.optimise import RegisterConfig

    assert demo.REGISTER_TASTE_METRIC == RegisterConfig().metric
