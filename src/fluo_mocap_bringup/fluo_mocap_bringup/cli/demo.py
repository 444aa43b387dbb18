"""``fluo demo``: what ``make run`` does.

Steps (each prints what it does, a progress line while it runs and how long it took; a failed step is
reported and the rest go on):

1. ``fluo info`` over the small fixtures in ``bags/fixtures``;
2. phantom sessions in ``bags/sessions/demo`` (a walk and, beside it, the calibration box and pendulum
   trials with the X-ray tube moved in between), generated once and reused while they exist;
3. ``fluo calibrate`` on the box session, ``fluo eval sync`` on the pendulum;
4. ``fluo run`` of the whole graph over the walk, recorded to MCAP, with a summary JSON, on a ROS domain of
   its own (:func:`demo_domain_id`) so that no other graph of the host mixes in. It replays at
   a quarter of real time: on 2 CPU cores the segmentation node (no nnU-Net model here, so the classical
   baseline) needs ~50-160 ms a frame beside the other nodes, more than the 67 ms between frames, and in
   real time it would skip frames (counted and listed in the summary). At 0.25x nothing is dropped;
5. ``fluo bag info`` of the recording and the stage evaluations that are available: the projection check,
   the initial pose, the segmentation (``fluo eval segment``: the nnU-Net model of ``--model``, else the one
   ``make segment-long`` trains under ``runs/segment/long`` when it is there, else the classical baseline
   alone) and the registration (three frames from the MoCap starts and by tracking, metric NED; the full
   table takes ``fluo eval register``);
6. the report (:mod:`fluo_mocap_bringup.report`): ``OUT/report.html`` (self-contained: a summary table of
   every stage, ours against the thesis and the goal, then a section per stage with its figures),
   ``OUT/report.json`` (every number of it) and ``OUT/report.md``; the summary table is printed too. The
   plots lie in ``OUT/plots``.

Example::

    fluo demo --out runs/latest            # ~4-5 min on 2 shared cores (the first run makes the sessions: ~50 s)
    fluo demo --out runs/latest --model runs/segment/long/nnUNet_results/Dataset510_Femur/<model folder>
    fluo demo --out runs/latest --quick    # fixtures only (seconds)
"""

from __future__ import annotations

import argparse
import codecs
import json
import os
import shutil
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from fluo_common.plugins import eval_stages, verbs

#: The metric of the report's registration taste: the registration's own default
#: (``fluo_register.optimise.RegisterConfig.metric``; a test keeps the two equal, this package does not
#: import fluo_register).
REGISTER_TASTE_METRIC = "gc"

__all__ = ["main"]

#: Replay speed of the demo graph (see step 4).
DEMO_RATE = 0.25
#: Where ``make segment-long`` leaves its nnU-Net results (tests/bench/segment_long_run.sh).
SEGMENT_LONG_RESULTS = Path("runs/segment/long/nnUNet_results")
#: A running step prints its latest progress line at most this often, s.
PROGRESS_EVERY_S = 10.0


@dataclass
class Step:
    name: str
    argv: list[str]
    stage: str | None = None
    plots: Path | None = None
    returncode: int | None = None
    seconds: float = 0.0
    json: object = None
    tail: str = ""
    extra: dict = field(default_factory=dict)


def _fluo(args: list[str]) -> list[str]:
    return [sys.executable, "-m", "fluo_mocap_bringup.cli", *args]


class _Progress:
    """Reads a child's stderr, keeps all of it and its latest line (``\\r`` or ``\\n`` ended)."""

    def __init__(self, stream):
        self.chunks: list[str] = []
        self.latest = ""
        self.changed = False
        self._buf = ""
        self._thread = threading.Thread(target=self._read, args=(stream,), daemon=True)
        self._thread.start()

    def _read(self, stream) -> None:
        # incremental: a character split between two reads is not garbled
        decode = codecs.getincrementaldecoder("utf-8")("replace").decode
        for piece in iter(lambda: stream.read1(4096) if hasattr(stream, "read1") else stream.read(4096), b""):
            text = decode(piece)
            self.chunks.append(text)
            self._buf += text.replace("\r", "\n")
            *done, self._buf = self._buf.split("\n")
            lines = [ln.strip() for ln in done if ln.strip()]
            if lines:
                self.latest, self.changed = lines[-1], True

    def join(self) -> str:
        self._thread.join()
        return "".join(self.chunks)


def _run(step: Step, log) -> Step:
    """Run one ``fluo`` step: its stdout is kept (JSON), its stderr passed through as a progress line every
    :data:`PROGRESS_EVERY_S` seconds while it runs."""
    print(f"==> {step.name}: fluo {' '.join(step.argv)}", flush=True)
    t0 = time.perf_counter()
    with subprocess.Popen(_fluo(step.argv), stdout=subprocess.PIPE, stderr=subprocess.PIPE) as proc:
        out_chunks: list[bytes] = []
        reader = threading.Thread(target=lambda: out_chunks.append(proc.stdout.read()), daemon=True)
        reader.start()
        progress = _Progress(proc.stderr)
        try:
            while True:
                try:
                    proc.wait(timeout=PROGRESS_EVERY_S)
                    break
                except subprocess.TimeoutExpired:
                    elapsed = time.perf_counter() - t0
                    line = progress.latest[:100] if progress.changed else "running"
                    progress.changed = False
                    print(f"    [{elapsed:4.0f} s] {line}", flush=True)
        except BaseException:  # Ctrl-C or an error here: the step's process (a whole graph) goes too
            proc.kill()
            proc.wait()
            raise
        reader.join()
        stderr = progress.join()
    step.seconds = time.perf_counter() - t0
    step.returncode = proc.returncode
    out = b"".join(out_chunks).decode("utf-8", "replace").strip()
    step.tail = "\n".join((out[-4000:] + "\n" + stderr.strip()).strip().splitlines()[-15:])
    if "--json" in step.argv and out:
        try:
            step.json = json.loads(out)
        except json.JSONDecodeError:
            step.json = None
    log.write(f"$ fluo {' '.join(step.argv)}\n{out}\n{stderr}\n")
    status = "ok" if proc.returncode == 0 else f"FAILED (exit {proc.returncode})"
    print(f"    {status} in {step.seconds:.1f} s", flush=True)
    if proc.returncode != 0:
        print("    " + step.tail.replace("\n", "\n    "), flush=True)
    return step


def _available(module: str) -> bool:
    import importlib.util

    try:
        return importlib.util.find_spec(module) is not None
    except ModuleNotFoundError:
        return False


def _has(found: dict, name: str) -> bool:
    """Whether the discovered plug-in ``name`` (a verb or an eval stage) loads and its module is installed."""
    p = found.get(name)
    return p is not None and p.spec is not None and _available(p.spec.module)


def _fixtures(root: Path) -> list[Path]:
    d = root / "bags" / "fixtures"
    if not d.is_dir():
        return []
    keep = [p for p in sorted(d.iterdir()) if p.suffix in (".c3d", ".dcm", ".gz", ".nii") or p.is_dir()]
    sess = [p for p in keep if (p / "session.yaml").is_file()]
    return [p for p in keep if p.is_file()] + sess


def find_segment_model(root: Path) -> Path | None:
    """The nnU-Net model ``make segment-long`` trained (a model folder under :data:`SEGMENT_LONG_RESULTS` with
    ``plans.json`` and a ``fold_*/checkpoint_final.pth``), or None."""
    results = root / SEGMENT_LONG_RESULTS
    if not results.is_dir():
        return None
    found = sorted(p.parent for p in results.glob("*/*/plans.json")
                   if any(p.parent.glob("fold_*/checkpoint_final.pth")))
    return found[-1] if found else None


def demo_domain_id() -> int:
    """The ROS domain of the demo's graph: ``ROS_DOMAIN_ID`` when set, else one of
    :data:`fluo_common.domains.DEMO_DOMAINS` (apart from the tests') from this process's id.

    The demo's graph is self-contained (it records what it needs); on the default domain 0 it would meet any
    other graph of the host (a lab's live one, another ``make run``, a test), and their topics would mix:
    one such run counted 270 images from a 90-frame session.
    """
    from fluo_common.domains import DEMO_DOMAINS, pick_domain_id

    env = os.environ.get("ROS_DOMAIN_ID", "")
    return int(env) if env.strip().isdigit() else pick_domain_id(DEMO_DOMAINS)


def _plot_files(step: Step, out: Path) -> list[str]:
    if step.plots is None or not step.plots.exists():
        return []
    files = [step.plots] if step.plots.is_file() else sorted(step.plots.rglob("*.png"))
    return [f.relative_to(out).as_posix() for f in files]


def main(argv: list[str] | None = None) -> int:
    from fluo_mocap_bringup.report import build_report, terminal_table, write_report

    ap = argparse.ArgumentParser(prog="fluo demo", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("runs/latest"), help="report folder (default runs/latest)")
    ap.add_argument("--sessions", type=Path, default=Path("bags/sessions/demo"),
                    help="where the phantom sessions live (default bags/sessions/demo)")
    ap.add_argument("--seconds", type=float, default=6.0, help="length of the phantom walk in s (default 6)")
    ap.add_argument("--scale", type=float, default=0.25, help="detector downscale of the walk (default 0.25)")
    ap.add_argument("--model", type=Path, default=None,
                    help="nnU-Net model folder for `fluo eval segment` (default: the one `make segment-long` "
                         f"wrote under {SEGMENT_LONG_RESULTS} if any, else the classical baseline)")
    ap.add_argument("--quick", action="store_true", help="only `fluo info` over the fixtures")
    ap.add_argument("--regenerate", action="store_true", help="rebuild the phantom sessions")
    args = ap.parse_args(argv)

    root = Path.cwd()
    out = args.out
    # nothing of an earlier run may pass for this run's: its figures and its recording go first
    shutil.rmtree(out / "plots", ignore_errors=True)
    (out / "walk.mcap").unlink(missing_ok=True)
    (out / "plots").mkdir(parents=True, exist_ok=True)
    model = args.model if args.model is not None else find_segment_model(root)
    steps: list[Step] = []
    t_start = time.perf_counter()
    with open(out / "demo.log", "w") as log:
        for f in _fixtures(root):
            steps.append(_run(Step(f"info {f.name}", ["info", str(f), "--json"], stage="info"), log))
        if not args.quick:
            steps += _pipeline(args, out, log, model)
    wall_s = round(time.perf_counter() - t_start, 1)
    step_dicts = [{"name": s.name, "stage": s.stage, "command": "fluo " + " ".join(s.argv) if s.argv else "",
                   "returncode": s.returncode, "seconds": round(s.seconds, 2), "json": s.json, "tail": s.tail,
                   "plots": _plot_files(s, out), **s.extra} for s in steps]
    report = build_report(step_dicts, rate=DEMO_RATE, wall_s=wall_s,
                          segment_model=None if model is None else str(model))
    paths = write_report(report, out)
    failed = [s.name for s in steps if s.returncode != 0]
    print("\n" + terminal_table(report))
    c = report["counts"]
    print(f"\nreport: {paths['html']} (also {paths['json'].name}, {paths['md'].name}); {len(steps)} steps, "
          f"{len(failed)} failed; {c['pass']} rows pass, {c['fail']} fail; {wall_s:.0f} s in all")
    if failed:
        print("failed steps: " + ", ".join(failed))
    return 1 if failed else 0


def _segment_views(step: Step, session: Path, bag: Path, folder: Path) -> None:
    """The best / median / worst frames of the segmentation evaluation, drawn with the graph's masks (a failure
    here is printed and leaves the report without that figure)."""
    if step.returncode != 0 or not isinstance(step.json, dict) or not bag.is_file():
        return
    from fluo_mocap_bringup.report.segment_views import write_segment_views

    try:
        path = write_segment_views(session, step.json, bag, folder)
    except Exception as exc:  # a figure must not cost the report
        print(f"    best / median / worst overlays not drawn: {exc.__class__.__name__}: {exc}", flush=True)
        return
    if path is not None:
        print(f"    best / median / worst overlays: {path}", flush=True)


def _pipeline(args, out: Path, log, model: Path | None) -> list[Step]:
    commands, stages = verbs(), eval_stages()
    steps: list[Step] = []
    if not _has(commands, "phantom"):
        print("phantom generator not available in this build: only the fixtures were shown")
        return steps
    sess = args.sessions
    walk = sess / "walk"
    box, pend = sess / "walk_box", sess / "walk_pendulum"  # written beside the walk by --with-calibration
    plots = out / "plots"
    if args.regenerate or not all((f / "session.yaml").is_file() for f in (walk, box, pend)):
        steps.append(_run(Step("phantom walk + box + pendulum", [
            "phantom", str(walk), "--kind", "walk", "--seed", "3", "--seconds", str(args.seconds),
            "--scale", str(args.scale), "--with-calibration", "--box-depth-mm", "300", "--preview", "--quiet"],
            stage="phantom"), log))
    if (walk / "preview.png").is_file():
        shutil.copy(walk / "preview.png", plots / "phantom_preview.png")
        if not steps or steps[-1].stage != "phantom":  # sessions reused: the preview still goes in the report
            steps.append(Step("phantom (reused)", [], stage="phantom", returncode=0,
                              plots=plots / "phantom_preview.png", extra={"note": f"sessions reused from {sess}"}))
        else:
            steps[-1].plots = plots / "phantom_preview.png"
    if _has(commands, "calibrate"):
        steps.append(_run(Step("calibrate box", ["calibrate", str(box), "--json", "--plots", str(plots / "calibrate")],
                               stage="calibrate", plots=plots / "calibrate"), log))
    if _has(stages, "sync"):
        steps.append(_run(Step("eval sync", ["eval", "sync", str(pend), "--json", "--plots", str(plots / "sync")],
                               stage="sync", plots=plots / "sync"), log))
    if _has(commands, "run"):
        bag = out / "walk.mcap"
        summary = out / "run_summary.json"
        summary.unlink(missing_ok=True)
        steps.append(_run(Step("run graph", ["run", str(walk), "--rate", str(DEMO_RATE), "--record", str(bag),
                                              "--summary-json", str(summary), "--domain-id", str(demo_domain_id())],
                               stage="run"), log))
        if summary.is_file():
            try:
                steps[-1].json = json.loads(summary.read_text())
            except ValueError:  # cut short: the step shows as it ended, without figures
                steps[-1].json = None
        if bag.exists() and _has(commands, "bag"):
            steps.append(_run(Step("bag info", ["bag", "info", str(bag), "--json"], stage="bag"), log))
    if _has(stages, "projection"):
        steps.append(_run(Step("eval projection", ["eval", "projection", str(pend), "--json",
                                                   "--plots", str(plots / "projection")],
                               stage="projection", plots=plots / "projection"), log))
    if _has(stages, "init"):
        steps.append(_run(Step("eval init", ["eval", "init", str(walk), "--json", "--plots", str(plots / "init")],
                               stage="init", plots=plots / "init"), log))
    if _has(stages, "segment"):
        which = ["--model", str(model)] if model is not None else ["--baseline-only"]
        steps.append(_run(Step("eval segment", ["eval", "segment", str(walk), *which, "--json",
                                                "--plots", str(plots / "segment")],
                               stage="segment", plots=plots / "segment"), log))
        _segment_views(steps[-1], walk, out / "walk.mcap", plots / "segment")
    if _has(stages, "register"):
        # a taste (~30 s): the full table is `fluo eval register` with its defaults (docs/registration.md)
        steps.append(_run(Step("eval register", ["eval", "register", str(walk), "--frames", "3", "--strategies",
                                                 "mocap_normal,tracking", "--metrics", REGISTER_TASTE_METRIC,
                                                 "--json",
                                                 "--plots", str(plots / "register")],
                               stage="register", plots=plots / "register"), log))
    return steps
