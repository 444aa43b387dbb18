"""``fluo``: one command for every tool of the project.

The commands are plug-ins: each package declares its own in the ``fluo.verbs`` entry-point group of its
``setup.py`` (:mod:`fluo_common.plugins`); the list below is what this installation holds. Each
sub-command has its own ``--help``. Errors are one line naming the file and the problem; set
``FLUO_DEBUG=1`` for a traceback.
"""

from __future__ import annotations

import importlib
import os
import sys

from fluo_common.plugins import CommandSpec, Plugin, verbs

__all__ = ["commands", "dispatch", "main", "run_subcommand", "usage_lines"]


def commands() -> dict[str, Plugin[CommandSpec]]:
    """The ``fluo`` sub-commands of this installation (entry-point group ``fluo.verbs``), by name."""
    return verbs()


def usage_lines(found: dict[str, Plugin[CommandSpec]]) -> list[str]:
    """One ``  name   help`` line per plug-in; one that does not load says why.

    Parameters
    ----------
    found : dict
        name -> :class:`fluo_common.plugins.Plugin`, as :func:`commands` returns.

    Returns
    -------
    list of str
    """
    width = max([10, *(len(n) for n in found)])
    return [f"  {name:<{width}} {p.spec.help if p.spec is not None else f'(not available in this build: {p.error})'}"
            for name, p in found.items()]


def _usage(found: dict[str, Plugin[CommandSpec]]) -> str:
    lines = ["usage: fluo COMMAND [options]   (fluo COMMAND --help for details)", "", "commands:"]
    return "\n".join(lines + usage_lines(found))


def run_subcommand(prog: str, module_name: str, argv: list[str]) -> int:
    """Import ``module_name`` and call its ``main(argv)``; turn expected errors into one line.

    Parameters
    ----------
    prog : str
        How the command is called in messages (``"fluo calibrate"``).
    module_name : str
        Module with ``main(argv) -> int``.
    argv : list of str
        Its arguments.

    Returns
    -------
    int
        The exit status: ``main``'s, 2 for an expected error or a module not in this build, 130 on Ctrl-C.
    """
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


def dispatch(prog: str, plugin: Plugin[CommandSpec], argv: list[str]) -> int:
    """Run a discovered command; one whose entry point did not load is "not available in this build".

    Parameters
    ----------
    prog : str
        How the command is called in messages.
    plugin : Plugin
        The discovered verb or stage.
    argv : list of str
        Its arguments.

    Returns
    -------
    int
        The exit status (see :func:`run_subcommand`).
    """
    if plugin.spec is None:
        print(f"{prog}: error: this command is not available in this build ({plugin.error})", file=sys.stderr)
        return 2
    return run_subcommand(prog, plugin.spec.module, argv)


def main(argv: list[str] | None = None) -> int:
    """The ``fluo`` console script: dispatch ``argv[0]`` to its sub-command.

    Parameters
    ----------
    argv : list of str, optional
        Arguments (default ``sys.argv[1:]``).

    Returns
    -------
    int
        The exit status.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    found = commands()
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(__doc__.strip() + "\n\n" + _usage(found))
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in found:
        print(f"fluo: error: unknown command {name!r}\n{_usage(found)}", file=sys.stderr)
        return 2
    return dispatch(f"fluo {name}", found[name], rest)
