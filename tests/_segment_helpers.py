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


def make_phantoms(jobs: list[tuple[Path, dict]], *, timeout_s: float = 300) -> list[Path]:
    """Generate walk sessions ``[(out_dir, PhantomConfig kwargs)]`` in one subprocess."""
    payload = json.dumps([[str(p), cfg] for p, cfg in jobs])
    r = subprocess.run([sys.executable, "-c", _GEN, payload], capture_output=True, text=True, timeout=timeout_s)
    if r.returncode != 0:
        raise RuntimeError(f"phantom generation failed:\n{r.stdout[-2000:]}\n{r.stderr[-4000:]}")
    return [Path(p) for p, _ in jobs]
