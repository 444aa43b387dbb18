"""``fluo demo``: what ``make run`` does.

Steps (each prints what it does and how long it took; a failed step is reported and the rest go on):

1. ``fluo info`` over the small fixtures in ``bags/fixtures``;
2. phantom sessions in ``bags/sessions/demo`` (a walk and, beside it, the calibration box and pendulum
   trials with the X-ray tube moved in between), generated once and reused while they exist;
3. ``fluo calibrate`` on the box session, ``fluo eval sync`` on the pendulum;
4. ``fluo run`` of the whole graph over the walk, recorded to MCAP, with a summary JSON. It replays at
   a quarter of real time: on 2 CPU cores the segmentation node (no nnU-Net model here, so the classical
   baseline) needs ~50-160 ms a frame beside the other nodes, more than the 67 ms between frames, and in
   real time it would skip frames (counted and listed in the summary). At 0.25x nothing is dropped;
5. ``fluo bag info`` of the recording and the stage evaluations that are available (registration: three
   frames from the MoCap starts and by tracking, metric NED; the full table takes ``fluo eval register``);
6. a report: ``OUT/report.md`` and ``OUT/report.json`` (every step, its exit code, its JSON), plots in
   ``OUT/plots``.

Example::

    fluo demo --out runs/latest            # about a minute on 2 cores (sessions are made once)
    fluo demo --out runs/latest --quick    # fixtures only (seconds)
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from fluo_common.plugins import eval_stages, verbs

__all__ = ["main"]

#: Replay speed of the demo graph (see step 4).
DEMO_RATE = 0.25


@dataclass
class Step:
    name: str
    argv: list[str]
    returncode: int | None = None
    seconds: float = 0.0
    json: object = None
    tail: str = ""
    extra: dict = field(default_factory=dict)


def _fluo(args: list[str]) -> list[str]:
    return [sys.executable, "-m", "fluo_mocap_bringup.cli", *args]


def _run(step: Step, log) -> Step:
    print(f"==> {step.name}: fluo {' '.join(step.argv)}", flush=True)
    t0 = time.perf_counter()
    proc = subprocess.run(_fluo(step.argv), capture_output=True, text=True)
    step.seconds = time.perf_counter() - t0
    step.returncode = proc.returncode
    out = proc.stdout.strip()
    step.tail = "\n".join((out + "\n" + proc.stderr.strip()).strip().splitlines()[-15:])
    if "--json" in step.argv and out:
        try:
            step.json = json.loads(out)
        except json.JSONDecodeError:
            step.json = None
    log.write(f"$ fluo {' '.join(step.argv)}\n{proc.stdout}\n{proc.stderr}\n")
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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="fluo demo", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("runs/latest"), help="report folder (default runs/latest)")
    ap.add_argument("--sessions", type=Path, default=Path("bags/sessions/demo"),
                    help="where the phantom sessions live (default bags/sessions/demo)")
    ap.add_argument("--seconds", type=float, default=6.0, help="length of the phantom walk in s (default 6)")
    ap.add_argument("--scale", type=float, default=0.25, help="detector downscale of the walk (default 0.25)")
    ap.add_argument("--quick", action="store_true", help="only `fluo info` over the fixtures")
    ap.add_argument("--regenerate", action="store_true", help="rebuild the phantom sessions")
    args = ap.parse_args(argv)

    root = Path.cwd()
    out = args.out
    (out / "plots").mkdir(parents=True, exist_ok=True)
    steps: list[Step] = []
    t_start = time.perf_counter()
    with open(out / "demo.log", "w") as log:
        for f in _fixtures(root):
            steps.append(_run(Step(f"info {f.name}", ["info", str(f), "--json"]), log))
        if not args.quick:
            steps += _pipeline(args, out, log)
    report = {
        "seconds": round(time.perf_counter() - t_start, 1),
        "steps": [{"name": s.name, "command": "fluo " + " ".join(s.argv), "returncode": s.returncode,
                   "seconds": round(s.seconds, 2), "json": s.json, **s.extra} for s in steps],
    }
    (out / "report.json").write_text(json.dumps(report, indent=2, default=str))
    lines = ["# fluo demo report", "", f"Total {report['seconds']} s.", "",
             "| step | exit | seconds |", "|---|---|---|"]
    lines += [f"| {s.name} | {s.returncode} | {s.seconds:.1f} |" for s in steps]
    for s in steps:
        if s.json is not None and not s.name.startswith("info "):
            lines += ["", f"## {s.name}", "", "```json", json.dumps(s.json, indent=2, default=str)[:4000], "```"]
    plots = sorted((out / "plots").rglob("*.png"))
    if plots:
        lines += ["", "## Plots", ""] + [f"![{p.stem}]({p.relative_to(out)})" for p in plots]
    (out / "report.md").write_text("\n".join(lines) + "\n")
    failed = [s.name for s in steps if s.returncode != 0]
    print(f"\nreport: {out / 'report.md'} ({len(steps)} steps, {len(failed)} failed)")
    if failed:
        print("failed steps: " + ", ".join(failed))
    return 1 if failed else 0


def _pipeline(args, out: Path, log) -> list[Step]:
    commands, stages = verbs(), eval_stages()
    steps: list[Step] = []
    if not _has(commands, "phantom"):
        print("phantom generator not available in this build: only the fixtures were shown")
        return steps
    sess = args.sessions
    walk = sess / "walk"
    box, pend = sess / "walk_box", sess / "walk_pendulum"  # written beside the walk by --with-calibration
    if args.regenerate or not all((f / "session.yaml").is_file() for f in (walk, box, pend)):
        steps.append(_run(Step("phantom walk + box + pendulum", [
            "phantom", str(walk), "--kind", "walk", "--seed", "3", "--seconds", str(args.seconds),
            "--scale", str(args.scale), "--with-calibration", "--box-depth-mm", "300", "--preview", "--quiet"]), log))
    plots = out / "plots"
    if (walk / "preview.png").is_file():
        shutil.copy(walk / "preview.png", plots / "phantom_preview.png")
    if _has(commands, "calibrate"):
        steps.append(_run(Step("calibrate box", ["calibrate", str(box), "--json"]), log))
    if _has(stages, "sync"):
        steps.append(_run(Step("eval sync", ["eval", "sync", str(pend), "--json", "--plots", str(plots / "sync")]),
                          log))
    if _has(commands, "run"):
        bag = out / "walk.mcap"
        summary = out / "run_summary.json"
        steps.append(_run(Step("run graph", ["run", str(walk), "--rate", str(DEMO_RATE), "--record", str(bag),
                                              "--summary-json", str(summary)]), log))
        if summary.is_file():
            steps[-1].json = json.loads(summary.read_text())
        if bag.exists() and _has(commands, "bag"):
            steps.append(_run(Step("bag info", ["bag", "info", str(bag)]), log))
    if _has(stages, "projection"):
        steps.append(_run(Step("eval projection", ["eval", "projection", str(pend), "--json",
                                                   "--plots", str(plots / "projection")]), log))
    if _has(stages, "init"):
        steps.append(_run(Step("eval init", ["eval", "init", str(walk), "--json", "--plots", str(plots / "init")]),
                          log))
    if _has(stages, "register"):
        # a taste (~30 s): the full table is `fluo eval register` with its defaults (docs/registration.md)
        steps.append(_run(Step("eval register", ["eval", "register", str(walk), "--frames", "3", "--strategies",
                                                 "mocap_normal,tracking", "--metrics", "ned", "--json",
                                                 "--plots", str(plots / "register")]), log))
    return steps
