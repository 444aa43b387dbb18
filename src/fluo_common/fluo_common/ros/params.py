"""ROS parameters from a frozen config dataclass: the dataclass is the one source of every default.

A node declares the fields of its stage's config (``SyncConfig``, ``InitConfig`` ...) as ROS
parameters and gets the validated config back::

    self.config = declare_config(self, SyncConfig, values={"frame_period_ns": period_ns})

* names: a field is the parameter of the same name (``prefix`` + name, or ``names[field]``);
* types: from the field's annotation: ``bool``, ``int``, ``float`` (declared as a double; an integer
  given for it, ``-p x:=1``, is taken as ``1.0``), ``str``, ``tuple[str|int|float|bool, ...]``
  (string / integer / double / bool arrays), and ``X | None`` of these;
* defaults: the dataclass's. A field whose default is None (or an empty tuple, which ROS cannot
  type) is declared without a value: left unset it keeps that default;
* validation: the dataclass's ``__post_init__``; its error is re-raised as
  :class:`ConfigParameterError` (a ValueError) naming the node and the parameters; a value of the
  wrong type is refused with the parameter's name and the type it needs.

Parameters are read once, when the node starts (the configs are frozen), so they are declared
read-only: a later ``set_parameters`` is refused instead of silently ignored.
"""

from __future__ import annotations

import array
import dataclasses
import types
import typing
from collections.abc import Iterable, Mapping
from typing import Any, TypeVar

__all__ = ["ConfigParameterError", "ParamSpec", "check_declared", "config_parameters", "declare_config",
           "override_names"]

C = TypeVar("C")
_SCALARS = (bool, int, float, str)


class ConfigParameterError(ValueError):
    """A ROS parameter that does not make a valid config (wrong type or value); names the parameter."""


@dataclasses.dataclass(frozen=True)
class ParamSpec:
    """How one config field appears as a ROS parameter.

    Attributes
    ----------
    name : str
        ROS parameter name.
    field : str
        Dataclass field it fills.
    kind : type
        ``bool``, ``int``, ``float`` or ``str``: the scalar, or the array's element type.
    array : bool
        A ``tuple[kind, ...]`` field (a ROS array parameter).
    optional : bool
        The field accepts None (an unset parameter).
    default : Any
        The dataclass default (None when the field has none: the parameter is then required).
    required : bool
        The field has no default.
    """

    name: str
    field: str
    kind: type
    array: bool
    optional: bool
    default: Any
    required: bool

    @property
    def ros_default(self) -> Any:
        """The value the parameter is declared with; None = declared without a value."""
        if self.required or self.default is None:
            return None
        if self.array:
            return list(self.default) if len(self.default) else None
        return float(self.default) if self.kind is float else self.default

    def type_text(self) -> str:
        base = {bool: "bool", int: "integer", float: "double", str: "string"}[self.kind]
        return f"{base} array" if self.array else base


def _field_kind(cls: type, name: str, annotation) -> tuple[type, bool, bool]:
    """(scalar kind, is array, is optional) of a field annotation; TypeError when ROS cannot hold it."""
    optional = False
    args = typing.get_args(annotation)
    if typing.get_origin(annotation) in (typing.Union, types.UnionType):
        rest = [a for a in args if a is not type(None)]
        optional = len(rest) < len(args)
        if len(rest) == 1:
            annotation, args = rest[0], typing.get_args(rest[0])
    if annotation in _SCALARS:
        return annotation, False, optional
    if typing.get_origin(annotation) is tuple and len(args) == 2 and args[1] is Ellipsis and args[0] in _SCALARS:
        return args[0], True, optional
    raise TypeError(f"{cls.__name__}.{name}: type {annotation!r} is not a ROS parameter type (bool, int, float, "
                    "str, tuple[str, ...] and the like, or X | None); give it with values= or exclude it")


def config_parameters(config_cls: type, *, prefix: str = "", names: Mapping[str, str] | None = None,
                      exclude: Iterable[str] = ()) -> list[ParamSpec]:
    """The ROS parameters :func:`declare_config` declares for ``config_cls`` (same arguments).

    Returns
    -------
    list of ParamSpec
        In field order; fields in ``exclude`` left out.
    """
    if not (dataclasses.is_dataclass(config_cls) and isinstance(config_cls, type)):
        raise TypeError(f"{config_cls!r} is not a dataclass")
    names = dict(names or {})
    skip = set(exclude)
    fields = {f.name: f for f in dataclasses.fields(config_cls) if f.init}
    unknown = (set(names) | skip) - set(fields)
    if unknown:
        raise ValueError(f"{config_cls.__name__} has no field(s) {', '.join(sorted(unknown))}; "
                         f"fields: {', '.join(fields)}")
    hints = typing.get_type_hints(config_cls)
    out = []
    for name, f in fields.items():
        if name in skip:
            continue
        kind, is_array, optional = _field_kind(config_cls, name, hints[name])
        if f.default is not dataclasses.MISSING:
            default, required = f.default, False
        elif f.default_factory is not dataclasses.MISSING:
            default, required = f.default_factory(), False
        else:
            default, required = None, True
        out.append(ParamSpec(prefix + names.get(name, name), name, kind, is_array, optional, default, required))
    return out


def _convert(spec: ParamSpec, value: Any, node_name: str) -> Any:
    """A parameter's value as the field's type; ConfigParameterError naming it otherwise."""

    def one(v):
        if spec.kind is float and isinstance(v, int) and not isinstance(v, bool):
            return float(v)  # -p x:=1 for a double: what the user meant
        if spec.kind is int and isinstance(v, bool):
            raise TypeError
        if not isinstance(v, spec.kind):
            raise TypeError
        return v

    try:
        if spec.array:
            if isinstance(value, (str, bytes)) or not isinstance(value, (list, tuple, array.array)):
                raise TypeError
            return tuple(one(v) for v in value)
        return one(value)
    except TypeError:
        pass
    need = spec.type_text() + (" (or unset)" if spec.optional else "")
    raise ConfigParameterError(f"{node_name}: parameter {spec.name!r} must be of type {need}, got {value!r} "
                               f"({type(value).__name__})") from None


def declare_config(node, config_cls: type[C], *, prefix: str = "", names: Mapping[str, str] | None = None,
                   exclude: Iterable[str] = (), values: Mapping[str, Any] | None = None) -> C:
    """Declare ``config_cls``'s fields as ROS parameters of ``node``, read them, build the config.

    Parameters
    ----------
    node : rclpy.node.Node
    config_cls : frozen dataclass type
        Its field annotations give the parameter types, its defaults the parameter defaults.
    prefix : str
        Prepended to every parameter name (``"predictor."`` -> ``predictor.threads``).
    names : mapping field -> parameter name, optional
        Parameters named otherwise than their field (``{"all_topics": "all"}``); ``prefix`` applies.
    exclude : iterable of str
        Fields not declared (they keep the dataclass default unless in ``values``).
    values : mapping field -> value, optional
        Fields the node fills itself (from the session, from a parameter in other units): not
        declared as parameters.

    Returns
    -------
    config_cls instance
        Validated by its ``__post_init__``.

    Raises
    ------
    ConfigParameterError
        A parameter of the wrong type, a required one unset, or a value the config refuses; the
        message names the node and the parameter.
    TypeError
        A field whose type no ROS parameter holds (give it in ``values`` or ``exclude`` it).
    """
    from rcl_interfaces.msg import ParameterDescriptor

    values = dict(values or {})
    specs = config_parameters(config_cls, prefix=prefix, names=names, exclude={*exclude, *values})
    node_name = node.get_name()
    kwargs = dict(values)
    for spec in specs:
        desc = ParameterDescriptor(
            description=f"{config_cls.__name__}.{spec.field} ({spec.type_text()}"
                        f"{', optional' if spec.optional else ''}); default "
                        f"{'required' if spec.required else repr(spec.default)}",
            dynamic_typing=True,  # types are checked here: an integer for a double is accepted
            read_only=True,
        )
        value = node.declare_parameter(spec.name, spec.ros_default, desc).value
        if value is None:  # unset
            if spec.required:
                raise ConfigParameterError(f"{node_name}: parameter {spec.name!r} ({spec.type_text()}) is required")
            kwargs[spec.field] = spec.default
            continue
        kwargs[spec.field] = _convert(spec, value, node_name)
    try:
        return config_cls(**kwargs)
    except (ValueError, TypeError) as exc:
        text = str(exc)
        renamed = [f"{s.field!r} is parameter {s.name!r}" for s in specs if s.name != s.field and s.field in text]
        hint = f" ({'; '.join(renamed)})" if renamed else ""
        raise ConfigParameterError(f"{node_name}: ROS parameters do not make a valid {config_cls.__name__}: "
                                   f"{text}{hint}") from exc


def override_names(argv: Iterable[str], node_name: str | None = None) -> list[str]:
    """The parameter names a command line sets with ``--ros-args -p NAME:=VALUE`` (``--param`` too), in order.

    Parameters
    ----------
    argv : iterable of str
        The process's arguments (``sys.argv``); only those after a ``--ros-args`` (up to a ``--``) count.
    node_name : str, optional
        A node-qualified ``-p NODE:NAME:=VALUE`` counts (as ``NAME``) only for this node; without a name it
        is left out.

    Returns
    -------
    list of str
    """
    names, in_ros, take = [], False, False
    for a in argv:
        if a == "--ros-args":
            in_ros, take = True, False
        elif a == "--" and in_ros:
            in_ros = False
        elif in_ros and a in ("-p", "--param"):
            take = True
        elif take:
            take = False
            if ":=" in a:
                name = a.split(":=", 1)[0]
                node, colon, rest = name.rpartition(":")
                if not colon:
                    names.append(name)
                elif node_name is not None and node.lstrip("/") == node_name:
                    names.append(rest)
    return names


def check_declared(node, names: Iterable[str], *, how: str = "-p") -> None:
    """Refuse parameters given to ``node`` that it never declared (ROS drops them without a word, so a typo
    such as ``-p fine_restart:=0`` would run with the default).

    Call once the node is built (and has said ``ready``: :func:`fluo_common.ros.ready.announce_ready`
    declares its own parameters).

    Parameters
    ----------
    node : rclpy.node.Node
    names : iterable of str
        The parameter names given (:func:`override_names`, or ``fluo run --param``).
    how : str
        How they were given, for the message (``"-p"``, ``"--param registration.NAME=..."``).

    Raises
    ------
    ConfigParameterError
        Names it has not declared; the message lists them and the node's parameters.
    """
    unknown = [n for n in dict.fromkeys(names) if not node.has_parameter(n)]
    if unknown:
        known = sorted(node.list_parameters([], 0).names)
        raise ConfigParameterError(
            f"{node.get_name()}: no parameter {', '.join(map(repr, unknown))} (given with {how}; ROS would ignore "
            f"it); its parameters: {', '.join(known)}")
