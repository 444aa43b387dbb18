"""ROS 2 message schemas for MCAP (``ros2msg`` encoding), built from installed ``.msg`` files.

rosbag2 stores, per topic, a schema named like ``sensor_msgs/msg/Image`` whose data is the
message's own ``.msg`` text followed by every type it depends on, once each, each preceded by a
line of 80 ``=`` and a line ``MSG: std_msgs/Header`` (ENVIRONMENT.md, "MCAP the way rosbag2 writes
it"). Foxglove, ``mcap_ros2`` and ``rosbags`` decode messages from exactly this text.

No ROS import here: the caller passes the ``share`` directories to search (each holds
``<pkg>/msg/<Name>.msg``); :func:`share_dirs_from_env` reads them from ``AMENT_PREFIX_PATH``.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Iterable, Sequence
from pathlib import Path

__all__ = [
    "PRIMITIVE_TYPES",
    "UnknownTypeError",
    "msg_definition",
    "normalize_type_name",
    "share_dirs_from_env",
    "type_hash",
]

#: Field types that need no definition of their own (rosidl's primitive types).
PRIMITIVE_TYPES = frozenset(
    {
        "bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16",
        "int32", "uint32", "int64", "uint64", "string", "wstring",
    }
)

_SEPARATOR = "=" * 80
_BOUND = re.compile(r"<=\d+$")


class UnknownTypeError(KeyError):
    """A message type whose ``.msg`` file is in none of the searched directories."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else "unknown message type"


def normalize_type_name(type_name: str) -> str:
    """``pkg/msg/Name`` from ``pkg/msg/Name`` or ``pkg/Name``.

    Raises
    ------
    ValueError
        When the name does not have one of those two forms.
    """
    parts = type_name.strip().split("/")
    if len(parts) == 2 and all(parts):
        return f"{parts[0]}/msg/{parts[1]}"
    if len(parts) == 3 and parts[1] == "msg" and parts[0] and parts[2]:
        return type_name.strip()
    raise ValueError(f"message type {type_name!r} is not of the form 'pkg/msg/Name' or 'pkg/Name'")


def share_dirs_from_env(env: dict[str, str] | None = None) -> list[Path]:
    """``<prefix>/share`` for every prefix of ``AMENT_PREFIX_PATH`` (in order) that has one."""
    env = os.environ if env is None else env
    out = []
    for prefix in env.get("AMENT_PREFIX_PATH", "").split(os.pathsep):
        if prefix and (Path(prefix) / "share").is_dir():
            out.append(Path(prefix) / "share")
    return out


def _find(type_name: str, search_dirs: Sequence[Path], suffix: str) -> Path | None:
    pkg, _, name = normalize_type_name(type_name).split("/")
    for d in search_dirs:
        p = Path(d) / pkg / "msg" / f"{name}{suffix}"
        if p.is_file():
            return p
    return None


def _field_types(text: str, package: str) -> Iterable[str]:
    """The non-primitive field types of one ``.msg`` text, as ``pkg/Name``, in field order."""
    for raw in text.splitlines():
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        tokens = line.split()
        if len(tokens) < 2:
            continue
        ftype = tokens[0]
        if "=" in tokens[1] or (len(tokens) > 2 and tokens[2].startswith("=")):
            continue  # a constant: ``int32 ARROW=0`` (constants are primitive)
        base = ftype.split("[", 1)[0]
        base = _BOUND.sub("", base)
        if base in PRIMITIVE_TYPES:
            continue
        if base == "Header":  # ROS 1 shorthand still accepted by rosidl
            yield "std_msgs/Header"
        elif "/" in base:
            yield base
        else:
            yield f"{package}/{base}"


def msg_definition(type_name: str, search_dirs: Sequence[Path]) -> str:
    """The ``ros2msg`` schema text of ``type_name`` with all its dependencies, as rosbag2 writes it.

    Parameters
    ----------
    type_name : str
        ``pkg/msg/Name`` (or ``pkg/Name``).
    search_dirs : sequence of Path
        ``share`` directories, searched in order for ``<pkg>/msg/<Name>.msg``.

    Returns
    -------
    str
        The top-level ``.msg`` text, then for each dependency (depth first, each once) a line of 80
        ``=``, a line ``MSG: pkg/Name`` and that type's ``.msg`` text.

    Raises
    ------
    UnknownTypeError
        When the ``.msg`` file of the type or of one of its dependencies is not found.
    """
    top = normalize_type_name(type_name)
    seen: set[str] = set()
    parts: list[str] = []

    def load(t: str) -> str:
        path = _find(t, search_dirs, ".msg")
        if path is None:
            dirs = ", ".join(str(d) for d in search_dirs) or "(none)"
            raise UnknownTypeError(f"no .msg definition for {t} (needed by {top}) under {dirs}")
        return path.read_text(encoding="utf-8")

    def visit(t: str, text: str) -> None:
        pkg = t.split("/", 1)[0]
        for dep in _field_types(text, pkg):
            if dep in seen:
                continue
            seen.add(dep)
            dep_text = load(dep)
            parts.append(f"{_SEPARATOR}\nMSG: {dep}\n{dep_text.rstrip()}")
            visit(dep, dep_text)

    top_text = load(top)
    seen.add(top.replace("/msg/", "/"))
    visit(top, top_text)
    return "\n".join([top_text.rstrip(), *parts]) + "\n"


def type_hash(type_name: str, search_dirs: Sequence[Path]) -> str:
    """The ``RIHS01_...`` type hash rosidl generated for ``type_name`` ("" when not installed).

    Read from the ``<pkg>/msg/<Name>.json`` type description next to the ``.msg`` file; rosbag2
    stores it in the channel metadata as ``topic_type_hash``.
    """
    path = _find(type_name, search_dirs, ".json")
    if path is None:
        return ""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return ""
    full = normalize_type_name(type_name)
    for entry in data.get("type_hashes", []):
        if entry.get("type_name") == full:
            return str(entry.get("hash_string", ""))
    return ""
