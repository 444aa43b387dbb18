"""What a bag holds (``fluo bag info``): topics, types, counts, duration, size, like ``ros2 bag info``."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

from fluo_common.constants import NS_PER_S
from fluo_mocap_bringup.bag.reader import BagReader

__all__ = ["BagInfo", "TopicSummary", "bag_info", "format_info"]


@dataclass
class TopicSummary:
    topic: str
    type_name: str
    count: int
    serialization_format: str
    offered_qos_profiles: str = ""
    topic_type_hash: str = ""


@dataclass
class BagInfo:
    """Summary of one bag.

    Attributes
    ----------
    files : list of str
    size_bytes : int
        All files together.
    complete : bool
        Every file has its summary (False after a killed recorder; counts then come from a scan of
        the intact chunks).
    start_ns, end_ns : int or None
        First and last log time (ns); None for an empty bag.
    duration_s : float
    message_count : int
    topics : list of TopicSummary
    problems : list of str
        What a tolerant scan found wrong (truncation, bad chunks).
    """

    files: list[str]
    size_bytes: int
    complete: bool
    start_ns: int | None
    end_ns: int | None
    duration_s: float
    message_count: int
    topics: list[TopicSummary] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)

    def as_dict(self) -> dict:
        return asdict(self)


def bag_info(paths: str | Path | Sequence[str | Path]) -> BagInfo:
    """Read the summary (or, for an incomplete file, scan the intact chunks) of a bag."""
    reader = BagReader(paths, tolerant=True)
    topics = reader.topics
    problems = [p for rep in reader.reports.values() for p in rep.problems]
    t0, t1 = reader.start_ns, reader.end_ns
    return BagInfo(
        files=[str(p) for p in reader.paths],
        size_bytes=int(sum(p.stat().st_size for p in reader.paths)),
        complete=all(reader.complete.values()),
        start_ns=t0,
        end_ns=t1,
        duration_s=0.0 if t0 is None or t1 is None else (t1 - t0) / NS_PER_S,
        message_count=int(sum(t.count for t in topics.values())),
        topics=[
            TopicSummary(
                topic=name, type_name=t.type_name, count=t.count, serialization_format=t.message_encoding,
                offered_qos_profiles=t.metadata.get("offered_qos_profiles", ""),
                topic_type_hash=t.metadata.get("topic_type_hash", ""),
            )
            for name, t in sorted(topics.items())
        ],
        problems=problems,
    )


def _size(n: int) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.1f} {unit}" if unit != "B" else f"{n} B"
        n /= 1024
    return f"{n} B"


def format_info(info: BagInfo) -> str:
    """Human-readable text in the layout of ``ros2 bag info``."""
    lines = [
        f"Files:             {info.files[0] if info.files else ''}",
        *[f"                   {f}" for f in info.files[1:]],
        f"Bag size:          {_size(info.size_bytes)}",
        "Storage id:        mcap" + ("" if info.complete else "   (INCOMPLETE: run `fluo bag recover`)"),
        f"Duration:          {info.duration_s:.3f}s",
    ]
    if info.start_ns is not None:
        lines.append(f"Start:             {info.start_ns / NS_PER_S:.9f} s")
        lines.append(f"End:               {info.end_ns / NS_PER_S:.9f} s")
    lines.append(f"Messages:          {info.message_count}")
    width = max((len(t.topic) for t in info.topics), default=0)
    twidth = max((len(t.type_name) for t in info.topics), default=0)
    for i, t in enumerate(info.topics):
        lead = "Topic information: " if i == 0 else "                   "
        lines.append(
            f"{lead}Topic: {t.topic:<{width}} | Type: {t.type_name:<{twidth}} | Count: {t.count} | "
            f"Serialization Format: {t.serialization_format}"
        )
    if not info.topics:
        lines.append("Topic information: (none)")
    for p in info.problems:
        lines.append(f"Problem:           {p}")
    return "\n".join(lines)
