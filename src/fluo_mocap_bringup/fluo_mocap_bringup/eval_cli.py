"""``fluo eval STAGE ...``: evaluate a stage against phantom truth (JSON with ``--json``, plots with
``--plots DIR``).

Stages::

    sync        temporal synchronisation on a pendulum session (thesis 2.1.2, 3.1.1)
    projection  marker projection with the updated camera (thesis 3.1.2)
    init        MoCap-based initial pose vs truth (thesis 3.2)
    segment     femur segmentation Dice / HD95 (thesis 3.3)
    register    2D-3D registration accuracy
"""

from __future__ import annotations

import sys

from fluo_mocap_bringup.cli import run_subcommand

STAGES: dict[str, str] = {
    "sync": "fluo_calib.evaluate_sync",
    "projection": "fluo_calib.evaluate_projection",
    "init": "fluo_init.evaluate",
    "segment": "fluo_segment.evaluate",
    "register": "fluo_register.evaluate",
}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__.strip())
        return 0 if argv else 2
    stage, rest = argv[0], argv[1:]
    if stage not in STAGES:
        raise ValueError(f"unknown stage {stage!r}; choose one of {', '.join(STAGES)}")
    return run_subcommand(f"fluo eval {stage}", STAGES[stage], rest)
