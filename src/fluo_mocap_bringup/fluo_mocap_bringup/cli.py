"""``fluo``: one command for every tool of the project.

Usage::

    fluo info PATH [--json]             what a C3D, DICOM, volume or session holds
    fluo phantom OUT --kind walk|box|pendulum [options]   generate a session with ground truth
    fluo run SESSION [--record OUT.mcap] [--fast]         the whole graph over a session
    fluo bag play|record|info|recover ...                 MCAP bags
    fluo calibrate BOX_SESSION [--json]                   camera calibration from a box trial
    fluo segment dataset|train|predict ...                nnU-Net v2 femur segmentation
    fluo eval sync|projection|init|segment|register ...   accuracy against truth, JSON and plots
    fluo demo [--out DIR]                                 what `make run` does

Each sub-command has its own ``--help``. Errors are one line naming the file and the problem; set
``FLUO_DEBUG=1`` for a traceback.
"""

from __future__ import annotations

import importlib
import os
import sys

__all__ = ["COMMANDS", "main", "run_subcommand"]

#: sub-command -> (module with ``main(argv) -> int``, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "info": ("fluo_mocap_bringup.info", "what a C3D, DICOM, volume or session holds"),
    "phantom": ("fluo_mocap_bringup.phantom.cli", "generate a phantom session with ground truth"),
    "run": ("fluo_mocap_bringup.ros.runner", "run the graph over a session (launch-free)"),
    "bag": ("fluo_mocap_bringup.ros.bag_cli", "MCAP bags: play, record, info, recover"),
    "calibrate": ("fluo_calib.cli", "camera calibration from a box session"),
    "segment": ("fluo_segment.cli", "nnU-Net v2 dataset export, training, prediction"),
    "eval": ("fluo_mocap_bringup.eval_cli", "evaluate a stage against phantom truth"),
    "demo": ("fluo_mocap_bringup.demo", "set up a phantom session, run the graph, write a report"),
}


def _usage() -> str:
    lines = ["usage: fluo COMMAND [options]   (fluo COMMAND --help for details)", "", "commands:"]
    lines += [f"  {name:<10} {help_}" for name, (_, help_) in COMMANDS.items()]
    return "\n".join(lines)


def run_subcommand(prog: str, module_name: str, argv: list[str]) -> int:
    """Import ``module_name`` and call its ``main(argv)``; turn expected errors into one line."""
    debug = os.environ.get("FLUO_DEBUG", "") not in ("", "0")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if debug or not (exc.name and module_name.startswith(exc.name)):
            raise
        print(f"{prog}: error: this command is not available in this build ({exc.name})", file=sys.stderr)
        return 2
    try:
        return int(module.main(argv) or 0)
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    except (ValueError, OSError, KeyError, RuntimeError) as exc:
        if debug:
            raise
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else exc.__class__.__name__
        print(f"{prog}: error: {msg}", file=sys.stderr)
        return 2


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(__doc__.strip() + "\n\n" + _usage())
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"fluo: error: unknown command {name!r}\n{_usage()}", file=sys.stderr)
        return 2
    return run_subcommand(f"fluo {name}", COMMANDS[name][0], rest)


if __name__ == "__main__":
    sys.exit(main())
