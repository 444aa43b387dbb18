"""The typed configuration of one ``fluo run``: every flag, its default, validated once.

:func:`build_parser` defines the command line; :meth:`RunConfig.from_args` turns the parsed flags into a
frozen :class:`RunConfig` and says which flag is wrong. Everything else in the runner reads the config,
never ``argparse`` output.
"""

from __future__ import annotations

import argparse
import os
from dataclasses import dataclass
from pathlib import Path

from fluo_common.plugins import roles as discovered_roles

__all__ = ["DEFAULT_DRAIN_S", "EXECUTORS", "FAST_NOT_MONITORED", "RESPAWN_BACKOFF_S", "RunConfig", "build_parser",
           "parse_param"]

#: Quiet time (s) that ends a run once the replays and the sync are done.
DEFAULT_DRAIN_S = 0.5
#: ``--fast``: topics the runner does not subscribe to (full-resolution images); counted by their publishers.
FAST_NOT_MONITORED = frozenset({"/fluoro/image", "/sync/image"})
#: ``--processes``: first wait before restarting a dead node process (doubles with each restart of the role).
RESPAWN_BACKOFF_S = 0.5
#: ``--executor`` choices (:func:`fluo_common.ros.executors.make_executor`).
EXECUTORS = ("events", "single")


def _param_loader():
    """A YAML SafeLoader whose booleans are only true / false (any case), as YAML 1.2's core schema."""
    import re

    import yaml

    class Loader(yaml.SafeLoader):
        pass

    bool_tag = "tag:yaml.org,2002:bool"
    Loader.yaml_implicit_resolvers = {k: [r for r in v if r[0] != bool_tag]
                                      for k, v in yaml.SafeLoader.yaml_implicit_resolvers.items()}
    Loader.add_implicit_resolver(bool_tag, re.compile(r"^(?:true|True|TRUE|false|False|FALSE)$"), list("tTfF"))
    return Loader


def parse_param(text: str) -> tuple[str, str, bool | int | float | str | tuple]:
    """One ``--param ROLE.NAME=VALUE``: the role, the ROS parameter name and its value.

    The value is read as ``-p NAME:=VALUE`` reads it (YAML): ``true``/``false``, an integer, a float, a
    list of one of these (``[1.0, 2.5]``), anything else a string. Only ``true`` and ``false`` are
    booleans (YAML 1.2): ``off``, ``on``, ``yes`` and ``no`` stay strings (``initializer.bias_mode=off``).

    Parameters
    ----------
    text : str
        ``registration.metric=wems``, ``registration.fine_restarts=0``, ``segmentation.device=cpu``.

    Returns
    -------
    (str, str, value)

    Raises
    ------
    ValueError
        Not of the form ROLE.NAME=VALUE, an empty value, or a value no ROS parameter holds (a mapping, a
        mixed list); the message quotes the argument.
    """
    import yaml

    head, eq, raw = str(text).partition("=")
    role, dot, name = head.strip().partition(".")
    role, name, raw = role.strip(), name.strip(), raw.strip()
    if not (eq and dot and role and name and raw):
        raise ValueError(f"--param {text!r}: give ROLE.NAME=VALUE, e.g. --param registration.metric=wems")
    try:
        value = yaml.load(raw, Loader=_param_loader())
    except yaml.YAMLError:
        value = raw
    if isinstance(value, list):
        kinds = {type(v) for v in value}
        if not value or len(kinds) != 1 or not kinds <= {bool, int, float, str}:
            if kinds == {int, float}:
                value = [float(v) for v in value]
            else:
                raise ValueError(f"--param {text!r}: a list value needs items of one type (a ROS array), got {raw}")
        value = tuple(value)
    elif value is None or not isinstance(value, (bool, int, float, str)):
        raise ValueError(f"--param {text!r}: the value {raw!r} is no ROS parameter value (bool, int, float, string "
                         "or a list of one of them)")
    return role, name, value


@dataclass(frozen=True)
class RunConfig:
    """One run of the graph (``fluo run``); see :func:`build_parser` for the meaning of each field.

    Attributes
    ----------
    session : Path
        Session folder (with ``session.yaml``).
    record : Path or None
        MCAP file to record to (adds the recorder role).
    rate : float
        Replay speed, 1.0 = real time (ignored with ``fast``).
    fast : bool
        Credit-paced, as fast as the consumers keep up.
    nodes : tuple of str or None
        Roles asked for (``--nodes``); None: every available role.
    processes : bool
        One process per node.
    summary_json : Path or None
        Where to write the summary.
    domain_id : int
        ROS_DOMAIN_ID of the run (the flag, else the environment's, else 0).
    timeout_s : float
        Wall-time limit (0 = none).
    drain_s : float
        Quiet time that ends the run once the replays are done.
    image_latency_ms : float
        Fluoroscopy read-out delay.
    executor : str or None
        rclpy executor of every node (``events``, ``single``), None: the environment's (``FLUO_EXECUTOR``).
    params : tuple of (str, str, value)
        ``--param ROLE.NAME=VALUE`` (:func:`parse_param`): ROS parameters of single roles, over the defaults
        (a role's own spec included); the parameters the runner sets itself cannot be given.
    quiet : bool
        Do not print the summary.
    respawn : bool
        ``--processes``: restart a node process that dies (``--no-respawn``: end the run instead).
    max_restarts : int
        Restarts allowed per role (back-off :data:`RESPAWN_BACKOFF_S` doubling each time).
    """

    session: Path
    record: Path | None = None
    rate: float = 1.0
    fast: bool = False
    nodes: tuple[str, ...] | None = None
    processes: bool = False
    summary_json: Path | None = None
    domain_id: int = 0
    timeout_s: float = 0.0
    drain_s: float = DEFAULT_DRAIN_S
    image_latency_ms: float = 0.0
    executor: str | None = None
    params: tuple[tuple[str, str, object], ...] = ()
    quiet: bool = False
    respawn: bool = True
    max_restarts: int = 3

    def __post_init__(self) -> None:
        if not self.rate > 0:
            raise ValueError(f"--rate must be positive, got {self.rate}")
        if not self.timeout_s >= 0:
            raise ValueError(f"--timeout must be >= 0 (0 = no limit), got {self.timeout_s}")
        if not self.drain_s >= 0:
            raise ValueError(f"--drain-s must be >= 0, got {self.drain_s}")
        if not self.image_latency_ms >= 0:
            raise ValueError(f"--image-latency-ms must be >= 0, got {self.image_latency_ms}")
        if self.executor is not None and self.executor not in EXECUTORS:
            raise ValueError(f"--executor {self.executor!r}; choose one of {', '.join(EXECUTORS)}")
        if self.nodes is not None and not self.nodes:
            raise ValueError("--nodes names no role")
        if self.max_restarts < 0:
            raise ValueError(f"--max-restarts must be >= 0, got {self.max_restarts}")

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> RunConfig:
        """The config of parsed ``fluo run`` flags (:func:`build_parser`).

        Parameters
        ----------
        args : argparse.Namespace
            Output of ``build_parser().parse_args(...)``.

        Returns
        -------
        RunConfig

        Raises
        ------
        ValueError
            A flag out of range (the message names it).
        """
        domain_id = args.domain_id
        if domain_id is None:
            domain_id = int(os.environ.get("ROS_DOMAIN_ID", "0") or 0)
        nodes = None
        if args.nodes:
            nodes = tuple(r.strip() for r in args.nodes.split(",") if r.strip())
        return cls(
            session=Path(args.session),
            record=Path(args.record) if args.record else None,
            rate=float(args.rate),
            fast=bool(args.fast),
            nodes=nodes,
            processes=bool(args.processes),
            summary_json=Path(args.summary_json) if args.summary_json else None,
            domain_id=int(domain_id),
            timeout_s=float(args.timeout),
            drain_s=float(args.drain_s),
            image_latency_ms=float(args.image_latency_ms),
            executor=args.executor,
            params=tuple(parse_param(t) for t in (getattr(args, "param", None) or ())),
            quiet=bool(args.quiet),
            respawn=not bool(getattr(args, "no_respawn", False)),
            max_restarts=int(getattr(args, "max_restarts", 3)),
        )

    @property
    def not_monitored(self) -> frozenset[str]:
        """Topics the runner's own counter leaves alone: with ``--fast`` the image topics (a third 3.4 MB
        copy of every frame in the runner would cost ~10 % of the pace); their publishers' counts stand in
        and their readers (sync, recorder, segmentation) count what they miss."""
        return FAST_NOT_MONITORED if self.fast else frozenset()


def build_parser(doc: str | None = None) -> argparse.ArgumentParser:
    """The ``fluo run`` command line.

    Parameters
    ----------
    doc : str, optional
        Description and epilog (the runner's module docstring: first paragraph, then the rest).

    Returns
    -------
    argparse.ArgumentParser
    """
    doc = doc or "Run the graph over a session."
    head, _, tail = doc.partition("\n\n")
    ap = argparse.ArgumentParser(prog="fluo run", description=head, epilog=tail or None,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("session", help="session folder (with session.yaml)")
    ap.add_argument("--record", metavar="OUT.mcap", help="record every contract topic (except /clock) to MCAP")
    speed = ap.add_mutually_exclusive_group()
    speed.add_argument("--rate", type=float, default=1.0, help="replay speed, 1.0 = real time (default)")
    speed.add_argument("--fast", action="store_true",
                       help="as fast as the consumers keep up (reliable, credit-paced, no drops)")
    ap.add_argument("--nodes", metavar="LIST",
                    help="comma-separated roles to run (default: all available). Roles: "
                         + ", ".join(discovered_roles()))
    ap.add_argument("--processes", action="store_true", help="one process per node (they meet over DDS)")
    ap.add_argument("--summary-json", metavar="FILE", help="write the run summary there")
    ap.add_argument("--domain-id", type=int, default=None,
                    help="ROS_DOMAIN_ID for this run (default: the environment's, else 0)")
    ap.add_argument("--timeout", type=float, default=0.0, metavar="S",
                    help="stop after S seconds of wall time (0 = no limit)")
    ap.add_argument("--drain-s", type=float, default=DEFAULT_DRAIN_S, metavar="S",
                    help=f"quiet time that ends the run once the replay is done (default {DEFAULT_DRAIN_S})")
    ap.add_argument("--image-latency-ms", type=float, default=0.0,
                    help="fluoroscopy read-out delay: images are sent this long after their exposure")
    ap.add_argument("--executor", choices=EXECUTORS, default=None,
                    help="rclpy executor of every node: events (rclpy's events executor, the default) or "
                         "single (SingleThreadedExecutor); also FLUO_EXECUTOR")
    ap.add_argument("--param", action="append", default=[], metavar="ROLE.NAME=VALUE",
                    help="a ROS parameter of one role, as its node takes it alone with -p NAME:=VALUE (repeat "
                         "for more); e.g. --param registration.metric=wems, --param registration.fine_restarts=0; "
                         "a name the node does not declare is an error (python -m <node module> --help lists them)")
    ap.add_argument("--quiet", action="store_true", help="do not print the summary")
    ap.add_argument("--no-respawn", action="store_true",
                    help="--processes: end the run when a node process dies (default: restart it, with back-off)")
    ap.add_argument("--max-restarts", type=int, default=3, metavar="N",
                    help="--processes: restarts allowed per node (default 3)")
    return ap
