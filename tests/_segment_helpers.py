"""Helpers shared by the test_segment_* files.

Phantom sessions are generated in a subprocess: writing a C3D with ezc3d fails (SWIG
``Parameter_set`` TypeError, or ``free(): invalid pointer``) once SimpleITK is imported in the same
process, and nnU-Net imports SimpleITK.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

_GEN = """
import json, sys
from fluo_mocap_bringup.phantom.config import PhantomConfig
from fluo_mocap_bringup.phantom.generator import generate
for out, cfg in json.loads(sys.argv[1]):
    generate(PhantomConfig(kind="walk", progress=False, **({"difficulty": "easy"} | cfg)), out)
"""

_GEN_CALIBRATED = """
import contextlib, io, json, sys
from fluo_calib.cli import main as calibrate_main
from fluo_mocap_bringup.cli.phantom import main as phantom_main
for out, argv in json.loads(sys.argv[1]):
    log = io.StringIO()
    with contextlib.redirect_stdout(log):
        ok = phantom_main([out, "--kind", "walk", "--difficulty", "easy", *argv, "--with-calibration", "--quiet"]) == 0
        ok = ok and calibrate_main([out + "_box", "--json"]) == 0
    if not ok:
        sys.exit(f"{out}: generation or calibration failed:\\n{log.getvalue()[-3000:]}")
"""


def _run(script: str, payload: str, timeout_s: float) -> None:
    r = subprocess.run([sys.executable, "-c", script, payload], capture_output=True, text=True, timeout=timeout_s)
    if r.returncode != 0:
        raise RuntimeError(f"phantom generation failed:\n{r.stdout[-2000:]}\n{r.stderr[-4000:]}")


def make_phantoms(jobs: list[tuple[Path, dict]], *, timeout_s: float = 300) -> list[Path]:
    """Generate walk sessions ``[(out_dir, PhantomConfig kwargs)]`` in one subprocess (no calibration)."""
    _run(_GEN, json.dumps([[str(p), cfg] for p, cfg in jobs]), timeout_s)
    return [Path(p) for p, _ in jobs]


def make_calibrated_phantoms(jobs: list[tuple[Path, list[str]]], *, timeout_s: float = 300) -> list[Path]:
    """Generate walk sessions with a calibration, in one subprocess.

    Parameters
    ----------
    jobs : list of (Path, list of str)
        The walk folder and ``fluo phantom`` options (``--difficulty easy`` unless they say otherwise).
    timeout_s : float

    Returns
    -------
    list of Path
        The walk folders. Each is written with ``fluo phantom OUT --with-calibration`` (OUT, OUT_box,
        OUT_pendulum) and ``fluo calibrate OUT_box`` is run, so that ``calibration.file`` of the walk's
        session.yaml (``../OUT_box/calibration.yaml``) exists.
    """
    _run(_GEN_CALIBRATED, json.dumps([[str(p), list(argv)] for p, argv in jobs]), timeout_s)
    return [Path(p) for p, _ in jobs]
