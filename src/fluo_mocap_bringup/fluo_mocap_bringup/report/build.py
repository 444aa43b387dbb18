"""The report of ``fluo demo`` as data: a pure function from the steps' JSON to the report dict.

A *step* is what ``fluo demo`` ran and kept (a plain dict)::

    {"name": "eval sync", "stage": "sync", "command": "fluo eval sync ...", "returncode": 0,
     "seconds": 3.2, "json": {...the command's --json output...}, "tail": "last lines of its output",
     "plots": ["plots/sync/fig3_1_sync.png", ...]}   # paths relative to the report folder

``stage`` is one of :data:`STAGES` (``info`` and ``phantom`` steps are listed but not scored). The report
(:func:`build_report`) is a dict with a ``summary`` (one row per scored quantity: stage, ours, thesis, goal,
pass/fail), ``sections`` (per stage: its status, text, tables and figures), ``figures`` (every figure of
the report, flat) and ``steps`` (every step and its JSON). :mod:`.render` turns it into HTML, markdown and
a terminal table.

Rules the rows follow:

* a thesis number comes from the one constant that holds it: the stages that have their own constants put
  them in their JSON (``fluo eval init``: ``thesis`` = :data:`fluo_init.evaluate.THESIS_TABLE_3_1` and
  ``THESIS_TABLE_3_2``; ``fluo eval register``: ``thesis`` = :data:`fluo_register.evaluate.THESIS` and its
  ``success_thresholds``), read from there so that bringup imports no stage (the stages stay plug-ins); the
  others are in :mod:`.thesis`. Where the thesis has none, the row's ``thesis`` is None, shown as "—";
* a goal is the issue's where it states one (:data:`GOALS` cites it), else the project's and says so;
* a step that failed gives its stage one row with ``status`` "failed" and the step's error tail; a stage
  that did not run gives one row with ``status`` "missing"; neither hides the other stages.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import PurePath

from fluo_mocap_bringup.report.thesis import THESIS_PROJECTION, THESIS_SEGMENT, THESIS_SYNC

__all__ = ["GOALS", "STAGES", "STATUSES", "Goal", "build_report", "figure_caption", "fmt_number", "gap_text",
           "pair_gaps", "segment_extremes", "summary_rows"]

#: Scored stages, in report order: (stage key, title, thesis reference).
STAGES = (
    ("sync", "Temporal synchronisation", "thesis 3.1.1, Fig. 3.1-3.2"),
    ("calibrate", "Camera calibration", "thesis 2.1.3"),
    ("projection", "Projection check (camera pose update)", "thesis 3.1.2, Fig. 3.3-3.4"),
    ("init", "MoCap-based initial pose", "thesis 3.2.1-3.2.2, Tables 3.1-3.2"),
    ("segment", "Femur segmentation", "thesis 3.3, Fig. 3.8"),
    ("register", "2D-3D registration", "thesis 3.2.3, Fig. 3.6-3.7"),
    ("run", "The graph run", "DESIGN.md, the graph's contract"),
)
#: Row statuses: a goal met, not met, no goal to judge (``info``), the step failed, the stage did not run,
#: the step ran but its JSON lacks the value.
STATUSES = ("pass", "fail", "info", "failed", "missing", "no value")

#: Real-time factor the run must reach, as a share of the replay rate it asked for.
RATE_SHARE = 0.9
#: Wall-time goal of ``make run`` (issue 16), s.
WALL_GOAL_S = 900.0


@dataclass(frozen=True)
class Goal:
    """A goal on one quantity: ``op`` one of ``<=``, ``>=``, ``abs<=``, ``==``; ``why`` cites its source.

    ``value`` None: the thesis's own number for the row, in magnitude ("no worse than the thesis"), resolved
    by :meth:`resolve` where the row is made.
    """

    op: str
    value: float | None
    why: str

    def __post_init__(self):
        if self.op not in ("<=", ">=", "abs<=", "=="):
            raise ValueError(f"Goal.op: {self.op!r} is not one of <=, >=, abs<=, ==")

    def resolve(self, thesis: float | None) -> Goal | None:
        """This goal with the thesis's magnitude filled in (None when it needs one and there is none)."""
        if self.value is not None:
            return self
        return None if thesis is None else Goal(self.op, abs(float(thesis)), self.why)

    def met(self, x: float) -> bool:
        """Whether ``x`` meets the goal."""
        if self.op == "<=":
            return x <= self.value
        if self.op == ">=":
            return x >= self.value
        if self.op == "abs<=":
            return abs(x) <= self.value
        return x == self.value

    def text(self, unit: str = "") -> str:
        sym = {"<=": "≤", ">=": "≥", "abs<=": "|·| ≤", "==": "="}[self.op]
        return f"{sym} {fmt_number(self.value)}{(' ' + unit) if unit else ''}"


#: Every goal of the summary, by (stage, quantity key), with where it comes from.
GOALS: dict[tuple[str, str], Goal] = {
    ("sync", "timing_mean_ms"): Goal("<=", THESIS_SYNC["timing_mean_ms"], "no worse than the thesis"),
    ("sync", "xcorr_peak_lag_ms"): Goal("abs<=", 5.0, "project: within half a MoCap frame (10 ms)"),
    ("sync", "xcorr_peak_r"): Goal(">=", THESIS_SYNC["xcorr_peak_r"], "no worse than the thesis"),
    ("sync", "exposure_time_error_ms_mean"): Goal("<=", 1.0, "project: a tenth of a MoCap frame"),
    ("calibrate", "reprojection_px_mean"): Goal("<=", 1.0, "project: sub-pixel PnP fit"),
    ("calibrate", "camera_position_error_mm"): Goal("<=", 10.0, "project"),
    ("calibrate", "camera_rotation_error_deg"): Goal("<=", 0.5, "project"),
    ("projection", "error_px_mean"): Goal("<=", THESIS_PROJECTION["error_px_mean"], "no worse than the thesis"),
    ("projection", "error_mm_mean"): Goal("<=", THESIS_PROJECTION["error_mm_mean"], "no worse than the thesis"),
    ("projection", "tube_rms_mm"): Goal("<=", 0.5, "project: rigid tube-cluster fit"),
    ("init", "x"): Goal("abs<=", None, "no worse than the thesis (Table 3.2, signed mean)"),
    ("init", "y"): Goal("abs<=", None, "no worse than the thesis (Table 3.2, signed mean)"),
    ("init", "z"): Goal("abs<=", None, "no worse than the thesis (Table 3.2, signed mean)"),
    ("init", "alpha"): Goal("abs<=", None, "no worse than the thesis (Table 3.2, signed mean)"),
    ("init", "beta"): Goal("abs<=", None, "no worse than the thesis (Table 3.2, signed mean)"),
    ("init", "gamma"): Goal("abs<=", None, "no worse than the thesis (Table 3.2, signed mean)"),
    ("init", "method_difference_mm"): Goal("<=", 2.0, "project: the two shaft definitions agree"),
    ("segment", "dice_mean"): Goal(">=", 0.9, "issue 6: Dice >= 0.9 on an unseen subject"),
    ("segment", "hd95_px_mean"): Goal("<=", 5.0, "project"),
    ("register", "reference"): Goal(">=", 0.95, "issue 14: success rate of Reference starts"),
    ("register", "mocap_normal"): Goal(">=", 0.90, "issue 14: success rate from the MoCap pose, Normal"),
    ("register", "mocap_large"): Goal(">=", 0.90, "issue 14: success rate from the MoCap pose (as Normal)"),
    ("register", "tracking"): Goal(">=", 0.90, "project: tracking no worse than MoCap-Normal"),
    ("register", "mocap_corrected"): Goal(">=", 0.90, "issue 14: MoCap-Normal, the initial poses bias-corrected"),
    ("run", "dropped"): Goal("==", 0, "DESIGN.md: no frame silently dropped"),
    ("run", "unpaired_images"): Goal("==", 0, "DESIGN.md: every frame paired (gaps reported)"),
    ("run", "wall_s"): Goal("<=", WALL_GOAL_S, "issue 16: make run under 15 minutes"),
}

_AXES = ("x", "y", "z")
_ANGLES = ("alpha", "beta", "gamma")
#: The thesis's names of the ZXY angles (fluo_init.evaluate's docstring).
_ANGLE_THESIS = {"alpha": "x_rt", "beta": "y_rt", "gamma": "z_rt"}

#: What each plot file shows, and the thesis figure it is the analogue of (None: the thesis has none).
FIGURES = {
    "fig3_1_sync.png": ("Pendulum height, MoCap vs fluoroscopy (normalised)", "Fig. 3.1"),
    "fig3_2_xcorr.png": ("Cross-correlation of the two heights against lag", "Fig. 3.2"),
    "box_reprojection.png": ("Calibration box: detected vs reprojected markers", None),
    "fig3_3_trajectories.png": ("Projected vs detected marker trajectories", "Fig. 3.3"),
    "fig3_4_overlay.png": ("Projected MoCap markers on a fluoroscopy frame", "Fig. 3.4"),
    "init_errors.png": ("Initial-pose error per DoF over the gait cycle, AD_AP and THI", "Tables 3.1-3.2"),
    "segment_overlays.png": ("Femur masks of the method scored (green), truth outline (magenta), six frames",
                             "Fig. 3.8"),
    "segment_dice.png": ("Dice per frame", None),
    "segment_extremes.png": ("Best, median and worst frames by the evaluation's Dice: the graph's /segment/mask "
                             "(green), truth outline (magenta)", "Fig. 3.8"),
    "register_errors.png": ("Registration error per frame and DoF, by strategy and metric", "Fig. 3.6"),
    "register_summary.png": ("Mean ± SD of the registration errors by condition", "Fig. 3.7"),
    "phantom_preview.png": ("The phantom walk (preview)", None),
}


def figure_caption(path: str) -> tuple[str, str | None]:
    """``(caption, thesis figure or None)`` of a plot file, by its name (an unknown file: its stem)."""
    name = PurePath(path).name
    return FIGURES.get(name, (PurePath(path).stem.replace("_", " "), None))


def _num(x) -> float | None:
    """A finite float, or None (missing, NaN, inf, not a number)."""
    if isinstance(x, bool) or x is None:
        return None
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def fmt_number(x, digits: int = 3) -> str:
    v = _num(x)
    if v is None:
        return "—"
    if v == int(v) and abs(v) < 1e9:
        return str(int(v))
    return f"{v:.{digits}g}" if abs(v) < 1e-2 or abs(v) >= 1e4 else f"{v:.{digits}f}".rstrip("0").rstrip(".")


def _get(d, *keys):
    for k in keys:
        if not isinstance(d, Mapping) or k not in d:
            return None
        d = d[k]
    return d


def _tail_line(step: Mapping) -> str:
    lines = [ln for ln in str(step.get("tail") or "").splitlines() if ln.strip()]
    return lines[-1].strip() if lines else f"exit {step.get('returncode')}"


def _row(stage: str, key: str, quantity: str, ours, unit: str, thesis=None, *, goal: Goal | None = None,
         note: str = "") -> dict:
    v = _num(ours)
    g = goal if goal is not None else GOALS.get((stage, key))
    g = None if g is None else g.resolve(_num(thesis))
    if v is None:
        status, ok = "no value", None
    elif g is None:
        status, ok = "info", None
    else:
        ok = bool(g.met(v))
        status = "pass" if ok else "fail"
    return {"stage": stage, "key": key, "quantity": quantity, "ours": v, "thesis": _num(thesis), "unit": unit,
            "goal": None if g is None else g.text(unit), "goal_source": None if g is None else g.why,
            "pass": ok, "status": status, "note": note}


def _stage_row(stage: str, status: str, note: str) -> dict:
    return {"stage": stage, "key": "step", "quantity": "step", "ours": None, "thesis": None, "unit": "",
            "goal": None, "goal_source": None, "pass": False if status == "failed" else None, "status": status,
            "note": note}


# ---- per-stage rows: each takes the step's JSON (a dict) and returns rows -------------------------------

def _sync_rows(j: Mapping) -> list[dict]:
    return [
        _row("sync", "timing_mean_ms", "frame time vs pulse, mean", j.get("timing_mean_ms"), "ms",
             THESIS_SYNC["timing_mean_ms"]),
        _row("sync", "xcorr_peak_lag_ms", "cross-correlation peak lag", j.get("xcorr_peak_lag_ms"), "ms",
             THESIS_SYNC["xcorr_peak_lag_ms"]),
        _row("sync", "xcorr_peak_r", "cross-correlation peak r", j.get("xcorr_peak_r"), "",
             THESIS_SYNC["xcorr_peak_r"], note=f"signal: {j.get('xcorr_signal') or j.get('signal') or '?'}"),
        _row("sync", "exposure_time_error_ms_mean", "exposure-time error vs truth, mean",
             j.get("exposure_time_error_ms_mean"), "ms"),
    ]


def _calibrate_rows(j: Mapping) -> list[dict]:
    return [
        _row("calibrate", "reprojection_px_mean", "box reprojection, mean", j.get("reprojection_px_mean"), "px"),
        _row("calibrate", "camera_position_error_mm", "X-ray source position error", j.get("camera_position_error_mm"),
             "mm", note="along the beam the box constrains it least"),
        _row("calibrate", "camera_rotation_error_deg", "camera rotation error", j.get("camera_rotation_error_deg"),
             "deg"),
    ]


def _projection_rows(j: Mapping) -> list[dict]:
    return [
        _row("projection", "error_px_mean", "projection error, mean", j.get("error_px_mean"), "px",
             THESIS_PROJECTION["error_px_mean"]),
        _row("projection", "error_mm_mean", "projection error, mean (detector)", j.get("error_mm_mean"), "mm",
             THESIS_PROJECTION["error_mm_mean"]),
        _row("projection", "tube_rms_mm", "tube-cluster update, fit RMS", j.get("tube_rms_mm"), "mm",
             note=f"tube moved {fmt_number(j.get('tube_moved_mm'))} mm"),
    ]


def _init_thesis(j: Mapping) -> tuple[Mapping, Mapping]:
    """Thesis Tables 3.2 (signed means) and 3.1 (AD_AP vs THI) as ``fluo eval init`` reports them."""
    return _get(j, "thesis", "table_3_2_signed_mean") or {}, _get(j, "thesis", "table_3_1_difference") or {}


def _init_rows(j: Mapping) -> list[dict]:
    ad = _get(j, "methods", "AD_AP") or {}
    table_3_2, table_3_1 = _init_thesis(j)
    rows = []
    for a in _AXES:
        rows.append(_row("init", a, f"AD_AP signed error, translation {a}", _get(ad, "signed_translation_error_mm", a),
                         "mm", _get(table_3_2, "translation_mm", a)))
    for a in _ANGLES:
        rows.append(_row("init", a, f"AD_AP signed error, rotation {a} ({_ANGLE_THESIS[a]})",
                         _get(ad, "signed_rotation_error_deg", a), "deg", _get(table_3_2, "rotation_deg", a)))
    rows.append(_row("init", "method_difference_mm", "AD_AP vs THI, translation difference",
                     _get(j, "method_difference", "translation_mm"), "mm", table_3_1.get("translation_mm")))
    return rows


def _segment_method(j: Mapping) -> str:
    return f"nnU-Net model {j['model']}" if j.get("model") else "classical baseline"


def _segment_rows(j: Mapping) -> list[dict]:
    p = "" if j.get("model") else "baseline_"
    who = "nnU-Net" if j.get("model") else "classical baseline"
    return [
        _row("segment", "dice_mean", f"Dice, mean ({who})", j.get(p + "dice_mean"), "",
             THESIS_SEGMENT["dice_crossval_mean"], note="thesis: cross-validation on its training subject"),
        _row("segment", "dice_min", f"Dice, worst frame ({who})", j.get(p + "dice_min"), "",
             THESIS_SEGMENT["dice_crossval_min"]),
        _row("segment", "hd95_px_mean", f"HD95, mean ({who})", j.get(p + "hd95_px_mean"), "px"),
    ]


def _register_rows(j: Mapping) -> list[dict]:
    ok = j.get("success_thresholds") or {}
    rows = []
    for s, by_metric in (j.get("table") or {}).items():
        for m, cell in (by_metric or {}).items():
            n = cell.get("registrations", 0) if isinstance(cell, Mapping) else 0
            rows.append(_row("register", s, f"success rate, {s} / {m}", cell.get("success_rate") if n else None, "",
                             goal=GOALS.get(("register", s)),
                             note=f"{n} registrations; success: in-plane ≤ {ok.get('in_plane_mm')} mm, "
                                  f"out-of-plane ≤ {ok.get('out_of_plane_mm')} mm, "
                                  f"rotations ≤ {ok.get('rotation_deg')} deg"))
    return rows or [_row("register", "table", "success rate", None, "")]


def _run_rows(j: Mapping, rate: float | None) -> list[dict]:
    rows = [_row("run", "dropped", "messages dropped", j.get("dropped"), ""),
            _row("run", "unpaired_images", "images without a pulse", _count(j.get("unpaired_images")), "",
                 note=_indices_note(j.get("unpaired_images")))]
    images = _get(j, "topics", "/fluoro/image")
    rows.append(_row("run", "n_pairs", "image-pulse pairs", j.get("n_pairs"), "",
                     goal=Goal("==", images, "every /fluoro/image paired") if _num(images) is not None else None,
                     note=f"gaps: {gap_text(pair_gaps(j.get('pairs')))}"))
    rtf = j.get("real_time_factor")
    rows.append(_row("run", "real_time_factor", "real-time factor", rtf, "",
                     goal=Goal(">=", round(RATE_SHARE * rate, 4), f"{RATE_SHARE:.0%} of the replay rate asked "
                               f"({rate:g})") if rate else None))
    return rows


def _count(x) -> int | None:
    if isinstance(x, Sequence) and not isinstance(x, str):
        return len(x)
    return _num(x)


def _indices_note(x) -> str:
    if isinstance(x, Sequence) and not isinstance(x, str) and x:
        shown = ", ".join(str(i) for i in list(x)[:20])
        return f"indices {shown}{' ...' if len(x) > 20 else ''}"
    return ""


def pair_gaps(pairs) -> list[tuple[int, int]]:
    """Runs of image indices missing from the pairs, as inclusive ``(first, last)`` ranges.

    Parameters
    ----------
    pairs : sequence of [image index, pulse index, exposure ns], or None

    Returns
    -------
    list of (int, int)
        Between the lowest and highest paired image index; empty when there is no gap (or no pairs).
    """
    idx = sorted({int(p[0]) for p in pairs or [] if isinstance(p, Sequence) and p and _num(p[0]) is not None})
    return [(a + 1, b - 1) for a, b in itertools.pairwise(idx) if b - a > 1]


def gap_text(gaps: Iterable[tuple[int, int]]) -> str:
    """``"none"`` or ``"12, 30-32"``."""
    parts = [str(a) if a == b else f"{a}-{b}" for a, b in gaps]
    return ", ".join(parts) if parts else "none"


_ROWS: dict[str, Callable[[Mapping], list[dict]]] = {
    "sync": _sync_rows, "calibrate": _calibrate_rows, "projection": _projection_rows, "init": _init_rows,
    "segment": _segment_rows, "register": _register_rows,
}


def _by_stage(steps: Sequence[Mapping]) -> dict[str, Mapping]:
    out: dict[str, Mapping] = {}
    for s in steps:
        if s.get("stage"):
            out[str(s["stage"])] = s
    return out


def _step_ok(step: Mapping) -> bool:
    return step.get("returncode") == 0 and isinstance(step.get("json"), Mapping)


def summary_rows(steps: Sequence[Mapping], *, rate: float | None = None, wall_s: float | None = None) -> list[dict]:
    """The summary table: one row per scored quantity of every stage of :data:`STAGES`.

    Parameters
    ----------
    steps : sequence of dict
        The demo's steps (module docstring); a stage's last step counts.
    rate : float, optional
        The replay rate the graph run asked for (its real-time factor is judged against it).
    wall_s : float, optional
        The demo's wall time (a row of the ``run`` stage when given).

    Returns
    -------
    list of dict
        Keys ``stage, key, quantity, ours, thesis, unit, goal, goal_source, pass, status, note``; ``ours`` and
        ``thesis`` are floats or None (shown "—"), ``status`` one of :data:`STATUSES`, ``pass`` True, False
        or None (no goal to judge, or the stage did not run).

    Notes
    -----
    ``fluo run`` exits 1 when frames were lost but still writes its summary: the ``run`` stage is scored from
    that summary whatever the exit code, and the exit shows in its ``dropped`` row. Every other stage with a
    non-zero exit or no JSON is one ``failed`` row carrying the last line of its output.
    """
    stages = _by_stage(steps)
    rows: list[dict] = []
    for key, _title, _ref in STAGES:
        step = stages.get(key)
        if step is None:
            rows.append(_stage_row(key, "missing", "not run in this build"))
            continue
        j = step.get("json")
        if key == "run":
            if not isinstance(j, Mapping):
                rows.append(_stage_row(key, "failed", _tail_line(step)))
            else:
                rows += _run_rows(j, rate)
            if wall_s is not None:
                rows.append(_row("run", "wall_s", "make run wall time", wall_s, "s"))
            continue
        if not _step_ok(step):
            rows.append(_stage_row(key, "failed", _tail_line(step)))
            continue
        rows += _ROWS[key](j)
    return rows


# ---- sections --------------------------------------------------------------------------------------------

def _table(title: str, columns: Sequence[str], rows: Iterable[Sequence]) -> dict:
    return {"title": title, "columns": list(columns), "rows": [[_cell(v) for v in r] for r in rows]}


def _cell(v):
    if isinstance(v, bool) or v is None or isinstance(v, str):
        return v
    n = _num(v)
    return n if n is not None else str(v)


def _kv(j: Mapping, spec: Sequence[tuple[str, str, str, object]]) -> list[list]:
    """Rows ``[quantity, ours, thesis, unit]`` of the keys in ``spec`` (``(key, label, unit, thesis)``)."""
    return [[label, _cell(j.get(key)), _cell(thesis), unit] for key, label, unit, thesis in spec if key in j]


def _sync_section(j: Mapping) -> tuple[list[str], list[dict]]:
    T = THESIS_SYNC
    spec = [("frames", "frames", "", None), ("timing_mean_ms", "frame time vs pulse, mean", "ms", T["timing_mean_ms"]),
            ("timing_sd_ms", "frame time vs pulse, SD", "ms", T["timing_sd_ms"]),
            ("timing_max_ms", "frame time vs pulse, max", "ms", T["timing_max_ms"]),
            ("xcorr_peak_lag_ms", "cross-correlation peak lag", "ms", T["xcorr_peak_lag_ms"]),
            ("xcorr_peak_r", "cross-correlation peak r", "", T["xcorr_peak_r"]),
            ("xcorr_z_peak_lag_ms", "peak lag against MoCap Z (the thesis's signal)", "ms", None),
            ("xcorr_z_peak_r", "peak r against MoCap Z", "", None),
            ("exposure_offset_ms", "fitted exposure offset", "ms", None),
            ("exposure_fit_r2", "exposure fit R²", "", None),
            ("exposure_time_error_ms_mean", "exposure-time error vs truth, mean", "ms", None),
            ("exposure_time_error_ms_max", "exposure-time error vs truth, max", "ms", None),
            ("pulse_only_error_ms_mean", "error taking the pulse as the exposure, mean", "ms", None)]
    text = [f"Signal compared with the image height: {j.get('xcorr_signal') or j.get('signal') or '?'}; "
            f"offset applied to the exposure estimate: {j.get('exposure_offset_applied')}. "
            f"Frames without a pulse: {_count(j.get('frames_without_pulse')) or 0}, without a marker: "
            f"{_count(j.get('frames_without_marker')) or 0}."]
    return text, [_table("Pendulum trial", ["quantity", "ours", "thesis", "unit"], _kv(j, spec))]


def _calibrate_section(j: Mapping) -> tuple[list[str], list[dict]]:
    spec = [("reprojection_px_mean", "box reprojection, mean", "px", None),
            ("reprojection_px_max", "box reprojection, max", "px", None),
            ("sid_nominal_mm", "SID, nominal", "mm", None), ("sid_estimated_mm", "SID, estimated", "mm", None),
            ("sid_true_mm", "SID, truth", "mm", None), ("sid_error_percent", "SID error", "%", None),
            ("camera_position_error_mm", "X-ray source position error", "mm", None),
            ("camera_rotation_error_deg", "camera rotation error", "deg", None)]
    text = [f"Method: {j.get('method', '?')}; rejected correspondences: {j.get('rejected')}; focal length "
            f"estimated: {j.get('focal_estimated')}; calibration file: {j.get('calibration_file', '?')}."]
    return text, [_table("Box trial", ["quantity", "ours", "thesis", "unit"], _kv(j, spec))]


def _projection_section(j: Mapping) -> tuple[list[str], list[dict]]:
    T = THESIS_PROJECTION
    spec = [("frames", "frames", "", T["frames"]), ("error_px_mean", "error, mean", "px", T["error_px_mean"]),
            ("error_px_min", "error, min", "px", T["error_px_min"]),
            ("error_px_max", "error, max", "px", T["error_px_max"]), ("error_px_sd", "error, SD", "px", None),
            ("error_mm_mean", "error, mean (detector mm)", "mm", T["error_mm_mean"]),
            ("error_mm_object_mean", "error, mean at the marker's depth", "mm", None),
            ("tube_rms_mm", "tube-cluster fit RMS", "mm", None), ("tube_moved_mm", "tube moved since calibration",
                                                                    "mm", None),
            ("sid_used_mm", "SID used", "mm", None),
            ("camera_position_error_mm", "camera position error (updated camera)", "mm", None),
            ("camera_rotation_error_deg", "camera rotation error (updated camera)", "deg", None)]
    text = ["The calibrated camera moved with the tube cluster, pendulum marker projected at each exposure "
            f"pulse and compared with the disc found in the frame. Thesis Fig. 3.4 (a walking frame): about "
            f"{fmt_number(T['walking_error_px'])} px (~{fmt_number(T['walking_error_mm'])} mm)."]
    return text, [_table("Pendulum trial, updated camera", ["quantity", "ours", "thesis", "unit"], _kv(j, spec))]


def _init_section(j: Mapping) -> tuple[list[str], list[dict]]:
    methods = j.get("methods") or {}
    ad, thi = methods.get("AD_AP") or {}, methods.get("THI") or {}
    table_3_2, table_3_1 = _init_thesis(j)
    rows = []
    for a, unit, group, tk in [(a, "mm", "translation", "translation_mm") for a in _AXES] + \
                              [(a, "deg", "rotation", "rotation_deg") for a in _ANGLES]:
        sk = f"signed_{group}_error_{unit}"
        rows.append([a if group == "translation" else f"{a} ({_ANGLE_THESIS[a]})",
                     _get(ad, sk, a), _get(ad, f"sd_{group}_error_{unit}", a), _get(ad, f"{group}_error_{unit}", a),
                     _get(ad, f"max_abs_{group}_error_{unit}", a), _get(thi, sk, a), _get(table_3_2, tk, a),
                     unit])
    t1 = _table("AD_AP and THI against truth (cf. thesis Table 3.2, signed means)",
                ["DoF", "AD_AP signed mean", "AD_AP SD", "AD_AP mean |error|", "AD_AP max |error|",
                 "THI signed mean", "thesis Table 3.2", "unit"], rows)
    d = j.get("method_difference") or {}
    drows = [["translation (Euclidean)", d.get("translation_mm"), table_3_1.get("translation_mm"), "mm"]]
    drows += [[f"rotation {a} ({_ANGLE_THESIS[a]}), mean |difference|", _get(d, "rotation_deg", a),
               _get(table_3_1, "rotation_deg", a), "deg"] for a in _ANGLES]
    t2 = _table("AD_AP vs THI (cf. thesis 3.2.1 / Table 3.1)", ["quantity", "ours", "thesis", "unit"], drows)
    cfg = j.get("config") or {}
    text = [f"{j.get('frames_estimated', '?')} of {j.get('frames', '?')} frames estimated "
            f"({_count(j.get('unused_frames')) or 0} unused); markers at the paired exposure pulse; Euler order "
            f"{cfg.get('euler_order', '?')}, cube construction {cfg.get('construction', '?')}. The thesis compares "
            "with manual registrations of four real trials; ours with the phantom's truth."]
    return text, [t1, t2]


def segment_extremes(per_frame: Sequence[Mapping], key: str = "dice") -> dict[str, Mapping]:
    """The best, median and worst frames by ``key`` (rows without a finite value are skipped).

    Parameters
    ----------
    per_frame : sequence of dict
        ``per_frame`` of ``fluo eval segment --json`` (each with ``frame_index`` and the score).
    key : str
        ``dice`` (nnU-Net) or ``baseline_dice``.

    Returns
    -------
    dict
        ``{"best": row, "median": row, "worst": row}``; empty when no row has the score. The median is the
        lower middle row of the frames sorted by score (ties: by frame index).
    """
    scored = [r for r in per_frame or [] if isinstance(r, Mapping) and _num(r.get(key)) is not None]
    if not scored:
        return {}
    ranked = sorted(scored, key=lambda r: (float(r[key]), int(r.get("frame_index", 0))))
    return {"best": ranked[-1], "median": ranked[(len(ranked) - 1) // 2], "worst": ranked[0]}


def _segment_section(j: Mapping) -> tuple[list[str], list[dict]]:
    spec = [("frames", "frames", "", None),
            ("dice_mean", "nnU-Net Dice, mean", "", THESIS_SEGMENT["dice_crossval_mean"]),
            ("dice_min", "nnU-Net Dice, min", "", THESIS_SEGMENT["dice_crossval_min"]),
            ("hd95_px_mean", "nnU-Net HD95, mean", "px", None), ("raw_dice_mean", "nnU-Net Dice before isolation", "",
                                                                 None),
            ("ms_per_frame", "nnU-Net ms per frame", "ms", None),
            ("baseline_dice_mean", "classical baseline Dice, mean", "", None),
            ("baseline_dice_min", "classical baseline Dice, min", "", None),
            ("baseline_hd95_px_mean", "classical baseline HD95, mean", "px", None),
            ("false_positive_frames", "false-positive frames (nnU-Net)", "", None),
            ("baseline_false_positive_frames", "false-positive frames (baseline)", "", None),
            ("truth_empty_frames", "frames without femur in truth", "", None)]
    key = "dice" if j.get("model") else "baseline_dice"
    ext = segment_extremes(j.get("per_frame") or [], key)
    hd = "hd95_px" if key == "dice" else "baseline_hd95_px"
    t_ext = _table(f"Best / median / worst frames by {key.replace('_', ' ')}", ["frame", "acquisition index",
                   "Dice", "HD95 (px)"], [[k, r.get("frame_index"), r.get(key), r.get(hd)] for k, r in ext.items()])
    text = [f"Method scored: {_segment_method(j)}. The thesis's Dice 0.988 is a cross-validation on its "
            "training subject (its unseen subject was judged by eye); ours is an unseen phantom against its "
            f"truth masks. Unpaired frames (no knee prior): {_count(j.get('unpaired_frames')) or 0}."]
    if not j.get("model"):
        text.append("No nnU-Net model: the overlays of `fluo eval segment` show the classical baseline's masks. The "
                    "best / median / worst figure shows the mask the graph's segmentation node published for those "
                    "frames.")
    return text, [_table("Femur masks against truth", ["quantity", "ours", "thesis", "unit"], _kv(j, spec)), t_ext]


def _register_section(j: Mapping) -> tuple[list[str], list[dict]]:
    dof = ("x", "y", "z", "rx", "ry", "rz")
    rows = []
    for s, by_metric in (j.get("table") or {}).items():
        for m, c in (by_metric or {}).items():
            c = c or {}
            rows.append([s, m, c.get("registrations"), c.get("success_rate"), c.get("strict_rate"),
                         *[_get(c, "mean_abs_error_knee", k) for k in dof], c.get("s_per_registration")])
    t = _table("Mean |error| at the knee by strategy and metric (mm, deg)",
               ["strategy", "metric", "registrations", "success rate", "strict rate", *dof, "s / registration"], rows)
    thesis = j.get("thesis") or {}
    tsai = thesis.get("tsai_2010_wems") or {}
    text = [f"Frames {j.get('frame_indices')}, {j.get('failed_registrations', 0)} failed registrations. "
            f"Thesis Fig. 3.7: {thesis.get('figure_3_7', '—')}. For scale (a paper the thesis cites, not the "
            f"thesis): Tsai et al. 2010 reached {tsai.get('in_plane_mm')} mm in-plane, "
            f"{tsai.get('out_of_plane_mm')} mm out-of-plane, {tsai.get('rotation_deg')} deg."]
    return text, [t]


def _run_section(j: Mapping, bag: Mapping | None) -> tuple[list[str], list[dict]]:
    topics = j.get("topics") or {}
    in_bag = {t.get("topic"): t.get("count") for t in (bag or {}).get("topics") or [] if isinstance(t, Mapping)}
    names = sorted(set(topics) | set(in_bag))
    t_topics = _table("Topics: messages seen on the graph and in the recording", ["topic", "graph", "bag"],
                      [[n, topics.get(n), in_bag.get(n)] for n in names])
    spec = [("n_pairs", "image-pulse pairs", "", None), ("dropped", "messages dropped", "", None),
            ("real_time_factor", "real-time factor", "", None), ("startup_s", "start-up", "s", None),
            ("clock_offset_ms", "fluoroscope clock offset", "ms", None),
            ("clock_drift_ppm", "fluoroscope clock drift", "ppm", None), ("cpu_s", "CPU time", "s", None),
            ("bottleneck_busy_s", "bottleneck busy", "s", None),
            ("bottleneck_utilisation", "bottleneck utilisation", "", None)]
    t_run = _table("Run", ["quantity", "value", "thesis", "unit"], _kv(j, spec))
    t_nodes = _table("Nodes: output, drops, frames without output, timing", ["node", "published", "dropped",
                     "frames without output (indices)", "ms per frame", "busy s"],
                     [_node_row(name, n, (j.get("unanswered_frames") or {}).get(name) or ())
                      for name, n in (j.get("nodes") or {}).items() if isinstance(n, Mapping)])
    gaps = pair_gaps(j.get("pairs"))
    text = [f"Gaps in the paired image indices: {gap_text(gaps)}. Images without a pulse: "
            f"{_indices_note(j.get('unpaired_images')) or 'none'}; pulses without an image: "
            f"{_indices_note(j.get('unpaired_pulses')) or 'none'}. Bottleneck: {j.get('bottleneck') or '?'}; "
            f"ended early: {j.get('ended_early')}; roles skipped: {j.get('skipped') or 'none'}."]
    seg = _get(j, "nodes", "segmentation")
    if isinstance(seg, Mapping) and seg.get("method"):
        text.append(f"The graph's segmentation node used: {seg.get('method')}.")
    if bag:
        text.append(f"Recording: {bag.get('message_count')} messages, {fmt_number(bag.get('duration_s'))} s, "
                    f"{fmt_number((_num(bag.get('size_bytes')) or 0) / 1e6)} MB, complete: {bag.get('complete')}.")
    return text, [t_topics, t_run, t_nodes]


def _node_row(name: str, n: Mapping, unanswered=()) -> list:
    """One node's line: messages published, dropped, the frames it gave no output for (with a reason in its
    summary, or ``unanswered``: the run's ``unanswered_frames`` of this node), its timing."""
    pub = n.get("published", _get(n, "counts", "published"))
    published = sum(v for v in pub.values() if _num(v) is not None) if isinstance(pub, Mapping) else _num(pub)
    missing = sorted({int(k) for k in (n.get("answered_frames") or {})}
                     | {int(r["index"]) for r in n.get("never_ready") or [] if isinstance(r, Mapping) and "index" in r}
                     | {int(i) for i in n.get("dropped_indices") or [] if _num(i) is not None}
                     | {int(i) for i in n.get("missing_frames") or [] if _num(i) is not None}
                     | {int(i) for i in unanswered if _num(i) is not None})
    ms = _num(n.get("ms_per_frame"))
    if ms is None and _num(n.get("s_per_frame")) is not None:
        ms = 1000.0 * float(n["s_per_frame"])
    return [name, published, n.get("dropped", 0), gap_text((i, i) for i in missing) if missing else "none", ms,
            n.get("busy_s")]


_SECTIONS = {"sync": _sync_section, "calibrate": _calibrate_section, "projection": _projection_section,
             "init": _init_section, "segment": _segment_section, "register": _register_section}


def _figures(step: Mapping | None, section: str) -> list[dict]:
    out = []
    for p in (step or {}).get("plots") or []:
        cap, thesis = figure_caption(str(p))
        out.append({"section": section, "path": str(p), "caption": cap, "thesis_figure": thesis})
    return out


def build_report(steps: Sequence[Mapping], *, title: str = "fluo demo report", rate: float | None = None,
                 wall_s: float | None = None, segment_model: str | None = None) -> dict:
    """The report dict of a demo run (pure: no file is read).

    Parameters
    ----------
    steps : sequence of dict
        The steps (module docstring).
    title : str
    rate : float, optional
        Replay rate of the graph run.
    wall_s : float, optional
        Wall time of the whole demo, s.
    segment_model : str, optional
        The nnU-Net model the demo was given or found (None: the classical baseline); stated in the report.

    Returns
    -------
    dict
        ``title``, ``wall_s``, ``summary`` (:func:`summary_rows`), ``counts`` (rows per status), ``sections``
        (each ``id, title, thesis_ref, status, step, error_tail, text, tables, figures``), ``figures`` (every
        figure, flat) and ``steps`` (name, stage, command, exit code, seconds, JSON).
    """
    rows = summary_rows(steps, rate=rate, wall_s=wall_s)
    stages = _by_stage(steps)
    sections = []
    for key, stitle, ref in STAGES:
        step = stages.get(key)
        sec = {"id": key, "title": stitle, "thesis_ref": ref, "step": None if step is None else step.get("name"),
               "command": None if step is None else step.get("command"), "text": [], "tables": [], "figures": [],
               "error_tail": None}
        if step is None:
            sec["status"] = "missing"
            sec["text"] = ["This stage did not run in this build."]
        else:
            j, rc = step.get("json"), step.get("returncode")
            # the run's summary is scored whatever its exit (it exits 1 when frames were lost)
            usable = isinstance(j, Mapping) and (key == "run" or rc == 0)
            sec["status"] = "failed" if not usable else ("ok" if rc == 0 else f"ok with exit {rc}")
            if rc != 0:
                sec["error_tail"] = str(step.get("tail") or "")
            if usable and key == "run":
                bag = (stages.get("bag") or {}).get("json")
                sec["text"], sec["tables"] = _run_section(j, bag if isinstance(bag, Mapping) else None)
            elif usable:
                sec["text"], sec["tables"] = _SECTIONS[key](j)
            sec["figures"] = _figures(step, key)
        if key == "segment":
            sec["text"].insert(0, "Model: " + (f"nnU-Net, {segment_model}" if segment_model else
                                               "none available: the classical baseline was scored"))
        if key == "run":
            sec["figures"] += _figures(stages.get("phantom"), key)
        sections.append(sec)
    counts = {s: sum(r["status"] == s for r in rows) for s in STATUSES}
    steps_out = [{"name": s.get("name"), "stage": s.get("stage"), "command": s.get("command"),
                  "returncode": s.get("returncode"), "seconds": s.get("seconds"), "json": s.get("json")}
                 for s in steps]
    return {"title": title, "wall_s": wall_s, "rate": rate, "segment_model": segment_model, "summary": rows,
            "counts": counts, "sections": sections, "figures": [f for s in sections for f in s["figures"]],
            "steps": steps_out}
