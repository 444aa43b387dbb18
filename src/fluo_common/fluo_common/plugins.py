"""The plug-in contract: how a package adds a graph role, a ``fluo`` verb or a ``fluo eval`` stage.

A package declares its plug-ins as entry points in its own ``setup.py``; the application (bringup's runner
and ``fluo`` command) discovers them with :mod:`importlib.metadata` and never names a stage itself
(STYLE.md 11, "Plug-ins, not edits")::

    entry_points={
        "fluo.roles": ["registration = fluo_register.plugin:REGISTRATION_ROLE"],
        "fluo.verbs": ["register = fluo_register.plugin:REGISTER_VERB"],
        "fluo.eval": ["register = fluo_register.plugin:REGISTER_EVAL"],
    }

The entry point's name is the role, verb or stage name; its object is a small spec (:class:`RoleSpec`,
:class:`CommandSpec`) that lives in a light module of the package (``<package>/plugin.py``), importing
nothing but this module. A spec only *names* the heavy module (a node importing rclpy and torch, a CLI
importing nnU-Net) as a string, so listing roles or verbs imports none of them; the application imports
that module when it starts the role or runs the verb.

An entry point whose module does not import (a package installed without one of its parts) or whose
object is not the expected spec is listed as not available, with the reason, instead of failing the
whole command.
"""

from __future__ import annotations

import importlib
import importlib.metadata
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Generic, TypeVar

__all__ = [
    "EVAL_GROUP",
    "ORDER_CALIBRATION",
    "ORDER_INITIALIZER",
    "ORDER_RECORDER",
    "ORDER_REGISTRATION",
    "ORDER_REPLAY",
    "ORDER_SEGMENTATION",
    "ORDER_SYNC",
    "ROLES_GROUP",
    "VERBS_GROUP",
    "CommandSpec",
    "Plugin",
    "RoleSpec",
    "discover",
    "eval_stages",
    "roles",
    "verbs",
]

#: Entry-point group of graph roles (objects: :class:`RoleSpec`).
ROLES_GROUP = "fluo.roles"
#: Entry-point group of ``fluo`` sub-commands (objects: :class:`CommandSpec`).
VERBS_GROUP = "fluo.verbs"
#: Entry-point group of ``fluo eval`` stages (objects: :class:`CommandSpec`).
EVAL_GROUP = "fluo.eval"

# Start order of the graph (RoleSpec.order): producers first, so that each node finds the streams it
# reads announced, the recorder last. Gaps leave room for a stage between two others.
#: The replays (the MoCap replay, then the fluoroscopy replay one above it).
ORDER_REPLAY = 100
#: The sync node.
ORDER_SYNC = 200
#: The calibration node.
ORDER_CALIBRATION = 300
#: The initializer node.
ORDER_INITIALIZER = 400
#: The segmentation node.
ORDER_SEGMENTATION = 500
#: The registration node.
ORDER_REGISTRATION = 600
#: The MCAP recorder: always last.
ORDER_RECORDER = 1000

ParamValue = bool | int | float | str


def _check_target(what: str, target: str, *, attr: bool) -> None:
    module, sep, name = target.partition(":")
    if not module or (attr and not (sep and name)) or (not attr and sep):
        form = "'package.module:Class'" if attr else "'package.module'"
        raise ValueError(f"{what} must be of the form {form}, got {target!r}")


@dataclass(frozen=True)
class RoleSpec:
    """A node of the graph, as its package declares it (entry-point group :data:`ROLES_GROUP`).

    Parameters
    ----------
    node : str
        ``"package.module:Class"`` of the ``rclpy`` node; the class takes ``context=`` and
        ``parameter_overrides=`` keywords. Imported only when the role is started. Its process module
        runs it with :func:`fluo_common.ros.node_main.run_node`, which announces the node's endpoints and
        ``ready`` (:mod:`fluo_common.ros.ready`): with ``fluo run --processes`` the other nodes wait for that.
    order : int
        Start position; smaller starts first, equal orders start by role name. Use the ``ORDER_*``
        constants of this module (replays 100, sync 200, calibration 300, initializer 400, segmentation
        500, registration 600, recorder 1000).
    help : str
        One line for ``fluo run --help``.
    optional : bool
        Started only when asked for (``fluo run --nodes``, or ``--record`` for the recorder).
    process_module : str, optional
        Module to run with ``python -m`` for ``fluo run --processes`` when it is not the class's module.
    reads_mocap : bool
        The node subscribes to ``/mocap/markers``: the MoCap replay waits for it before the first frame.
    params : Mapping[str, bool | int | float | str]
        ROS parameters the graph runner passes this role besides the common ones (``session``,
        ``use_sim_time``), e.g. a queue deep enough for the graph's bursts. Doubles as ``1.0``.
    frame_topics : (str, str), optional
        ``(input, output)``: the role publishes one ``output`` message per ``input`` frame it processes,
        both carrying the acquisition index (``frame_id "<frame>#<index>"``). ``fluo run --processes``
        names, after a node process died and was restarted, the input frames that never got an output
        from it (the frames it lost).
    fast_backlog : int, optional
        ``fluo run --fast`` backpressure (issue 15): the MoCap replay holds back while more than this many
        ``/sync/image`` frames wait at this node (received and not yet finished with, as the node reports
        on ``/fluo/progress``: :func:`fluo_common.ros.ready.report_frames`), so a slow stage gets every
        frame and its bounded queue never drops one. None: the role does not pace the replay.

    Raises
    ------
    ValueError
        ``node`` or ``process_module`` is malformed, or ``order`` is not an int.
    """

    node: str
    order: int
    help: str = ""
    optional: bool = False
    process_module: str | None = None
    reads_mocap: bool = False
    params: Mapping[str, ParamValue] = field(default_factory=dict)
    frame_topics: tuple[str, str] | None = None
    fast_backlog: int | None = None

    def __post_init__(self) -> None:
        _check_target("RoleSpec.node", self.node, attr=True)
        if self.process_module is not None:
            _check_target("RoleSpec.process_module", self.process_module, attr=False)
        if isinstance(self.order, bool) or not isinstance(self.order, int):
            raise ValueError(f"RoleSpec.order must be an int, got {self.order!r}")
        if self.fast_backlog is not None and (isinstance(self.fast_backlog, bool)
                                              or not isinstance(self.fast_backlog, int) or self.fast_backlog < 1):
            raise ValueError(f"RoleSpec.fast_backlog must be an int >= 1 or None, got {self.fast_backlog!r}")
        object.__setattr__(self, "params", MappingProxyType(dict(self.params)))

    @property
    def module(self) -> str:
        """The module of the node class."""
        return self.node.partition(":")[0]

    @property
    def runnable_module(self) -> str:
        """The module that runs this role alone (``python -m <module> --ros-args ...``)."""
        return self.process_module or self.module

    def load_class(self) -> type:
        """Import and return the node class.

        Raises
        ------
        ModuleNotFoundError
            The node's module (or one it needs) is not part of this build.
        """
        module_name, _, cls_name = self.node.partition(":")
        return getattr(importlib.import_module(module_name), cls_name)


@dataclass(frozen=True)
class CommandSpec:
    """A ``fluo`` verb or a ``fluo eval`` stage (groups :data:`VERBS_GROUP`, :data:`EVAL_GROUP`).

    Parameters
    ----------
    module : str
        Module with ``main(argv: list[str] | None) -> int``; imported only when the command runs.
    help : str
        One line for ``fluo --help`` / ``fluo eval --help``.

    Raises
    ------
    ValueError
        ``module`` is malformed.
    """

    module: str
    help: str = ""

    def __post_init__(self) -> None:
        _check_target("CommandSpec.module", self.module, attr=False)


S = TypeVar("S", RoleSpec, CommandSpec)


@dataclass(frozen=True)
class Plugin(Generic[S]):
    """One discovered entry point: its spec, or why it is not available.

    Attributes
    ----------
    name : str
        The entry point's name (role, verb or stage).
    group : str
        Its entry-point group.
    target : str
        What the entry point names (``module:attribute``).
    distribution : str or None
        The installed distribution that declares it.
    spec : RoleSpec or CommandSpec or None
        The loaded spec; None when the entry point could not be loaded.
    error : str or None
        Why it is not available (None when it is).
    """

    name: str
    group: str
    target: str
    distribution: str | None
    spec: S | None = None
    error: str | None = None

    @property
    def available(self) -> bool:
        """True when the spec loaded."""
        return self.spec is not None


def _dist_name(ep: importlib.metadata.EntryPoint) -> str:
    dist = getattr(ep, "dist", None)
    return (dist.metadata["Name"] or "") if dist is not None else ""


def discover(group: str, kind: type[S]) -> list[Plugin[S]]:
    """Every entry point of ``group``, loaded, sorted by name.

    Only the light module the entry point names is imported. A name declared by two distributions is
    taken from the first of them in alphabetical order.

    Parameters
    ----------
    group : str
        Entry-point group (:data:`ROLES_GROUP`, :data:`VERBS_GROUP`, :data:`EVAL_GROUP`).
    kind : type
        The spec class the entry points must name (:class:`RoleSpec` or :class:`CommandSpec`).

    Returns
    -------
    list of Plugin
        One per name; ``spec`` is None and ``error`` says why when the entry point does not load (its
        module is missing, the attribute is absent, or the object is not a ``kind``).
    """
    found: dict[str, Plugin[S]] = {}
    eps = sorted(importlib.metadata.entry_points(group=group), key=lambda e: (e.name, _dist_name(e)))
    for ep in eps:
        if ep.name in found:
            continue
        dist = _dist_name(ep) or None
        try:
            obj = ep.load()
        except ImportError as exc:
            missing = getattr(exc, "name", None) or str(exc)
            found[ep.name] = Plugin(ep.name, group, ep.value, dist, error=f"{missing} not available")
            continue
        except AttributeError as exc:
            found[ep.name] = Plugin(ep.name, group, ep.value, dist, error=f"{ep.value}: {exc}")
            continue
        if not isinstance(obj, kind):
            found[ep.name] = Plugin(ep.name, group, ep.value, dist,
                                    error=f"{ep.value} is a {type(obj).__name__}, not a {kind.__name__}")
            continue
        found[ep.name] = Plugin(ep.name, group, ep.value, dist, spec=obj)
    return list(found.values())


def roles() -> dict[str, Plugin[RoleSpec]]:
    """The graph's roles (group :data:`ROLES_GROUP`) in start order.

    Returns
    -------
    dict
        role -> :class:`Plugin`, ordered by ``(RoleSpec.order, role)``; roles whose entry point did not
        load come last, by name.
    """
    found = discover(ROLES_GROUP, RoleSpec)
    found.sort(key=lambda p: (p.spec is None, p.spec.order if p.spec is not None else 0, p.name))
    return {p.name: p for p in found}


def verbs() -> dict[str, Plugin[CommandSpec]]:
    """The ``fluo`` sub-commands (group :data:`VERBS_GROUP`), by name."""
    return {p.name: p for p in discover(VERBS_GROUP, CommandSpec)}


def eval_stages() -> dict[str, Plugin[CommandSpec]]:
    """The ``fluo eval`` stages (group :data:`EVAL_GROUP`), by name."""
    return {p.name: p for p in discover(EVAL_GROUP, CommandSpec)}
