"""``fluo eval STAGE ...``: evaluate a stage against phantom truth (JSON with ``--json``, plots with
``--plots DIR``).

The stages are plug-ins: each package declares its evaluations in the ``fluo.eval`` entry-point group of
its ``setup.py`` (:mod:`fluo_common.plugins`); ``fluo eval --help`` lists what this installation holds,
and ``fluo eval STAGE --help`` the options of one.
"""

from __future__ import annotations

import sys

from fluo_common.plugins import eval_stages
from fluo_mocap_bringup.cli import dispatch, usage_lines

__all__ = ["main"]


def main(argv: list[str] | None = None) -> int:
    """``fluo eval``: dispatch ``argv[0]`` to its stage's evaluation.

    Parameters
    ----------
    argv : list of str, optional
        Arguments (default ``sys.argv[1:]``).

    Returns
    -------
    int
        The exit status.

    Raises
    ------
    ValueError
        Unknown stage (the message lists the known ones).
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    found = eval_stages()
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__.strip() + "\n\nusage: fluo eval STAGE SESSION [options]\n\nstages:\n"
              + "\n".join(usage_lines(found)))
        return 0 if argv else 2
    stage, rest = argv[0], argv[1:]
    if stage not in found:
        raise ValueError(f"unknown stage {stage!r}; choose one of {', '.join(found) or '(none installed)'}")
    return dispatch(f"fluo eval {stage}", found[stage], rest)


if __name__ == "__main__":
    sys.exit(main())
