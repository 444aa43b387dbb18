"""Read ros2-profile MCAP bags as raw CDR messages; recover the complete chunks of a damaged file.

:class:`BagReader` yields :class:`BagMessage` ``(topic, type_name, data, log_time_ns,
publish_time_ns, sequence)`` in log-time order, with rosbag2's topic selection (exact names,
regular expression, exclusion) and a time window. A file without a summary (the writer was killed)
is read by a tolerant scan when ``tolerant=True``: it walks the records from the start, keeps every
chunk whose length and CRC are intact and stops at the first truncated record, which is what
``mcap recover`` does. :func:`recover` writes what that scan finds into a new, complete file.

No ROS import: messages stay CDR bytes; decode them with ``rclpy.serialization`` or
``mcap_ros2.decoder`` on the caller's side.
"""

from __future__ import annotations

import io
import re
import struct
import zlib
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Message, Schema
from mcap.stream_reader import breakup_chunk

__all__ = [
    "BagError",
    "BagMessage",
    "BagReader",
    "ChannelInfo",
    "ScanReport",
    "TopicFilter",
    "recover",
]

_MAGIC = b"\x89MCAP0\r\n"


class BagError(ValueError):
    """A bag that cannot be read as asked (names the file and the reason)."""


class BagMessage(NamedTuple):
    """One message of a bag, still serialized."""

    topic: str
    type_name: str
    data: bytes
    log_time_ns: int
    publish_time_ns: int
    sequence: int = 0


@dataclass
class ChannelInfo:
    """A topic of a bag (merged over the channels and files that carry it)."""

    topic: str
    type_name: str
    schema_encoding: str
    schema_text: str
    message_encoding: str
    metadata: dict[str, str] = field(default_factory=dict)
    count: int = 0


@dataclass
class ScanReport:
    """What a tolerant scan of one file found."""

    path: str
    complete: bool = False  # footer reached
    chunks_ok: int = 0
    chunks_bad: int = 0  # CRC mismatch or undecodable: skipped
    truncated_at: int | None = None  # byte offset of the first incomplete record
    messages: int = 0
    problems: list[str] = field(default_factory=list)


@dataclass(frozen=True)
class TopicFilter:
    """rosbag2's selection: ``topics`` or ``regex`` (full match) select, ``exclude`` removes.

    Nothing selected means every topic.
    """

    topics: tuple[str, ...] = ()
    regex: str = ""
    exclude: str = ""

    def __post_init__(self) -> None:
        for name in ("regex", "exclude"):
            pattern = getattr(self, name)
            if pattern:
                try:
                    re.compile(pattern)
                except re.error as exc:
                    raise ValueError(f"{name} {pattern!r} is not a regular expression: {exc}") from None

    def accepts(self, topic: str) -> bool:
        selected = not self.topics and not self.regex
        if self.topics and topic in self.topics:
            selected = True
        if self.regex and re.fullmatch(self.regex, topic):
            selected = True
        if selected and self.exclude and re.fullmatch(self.exclude, topic):
            return False
        return selected


def _natural_key(p: Path) -> list:
    """``s_2.mcap`` before ``s_10.mcap`` (split files in the order they were written)."""
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", p.name)]


def _as_paths(paths: str | Path | Sequence[str | Path]) -> list[Path]:
    if isinstance(paths, (str, Path)):
        paths = [paths]
    out = [Path(p) for p in paths]
    if not out:
        raise BagError("no bag file given")
    for p in out:
        if p.is_dir():
            found = sorted(p.glob("*.mcap"), key=_natural_key)
            if not found:
                raise BagError(f"{p} is a folder without .mcap files")
            out = [q for q in out if q != p] + found
    for p in out:
        if not p.is_file():
            raise FileNotFoundError(f"bag file {p} does not exist")
    return out


def _has_summary(path: Path) -> bool:
    """True when the file ends with a footer and magic (the writer finished it)."""
    size = path.stat().st_size
    if size < 8 + 9 + 20 + 8:
        return False
    with open(path, "rb") as f:
        head = f.read(8)
        f.seek(size - 8)
        tail = f.read(8)
    if head != _MAGIC:
        raise BagError(f"{path} is not an MCAP file (bad magic)")
    return tail == _MAGIC


def _scan_records(path: Path, report: ScanReport) -> Iterator[Schema | Channel | Message]:
    """Schemas, channels and messages of every intact record, in file order (tolerant)."""
    with open(path, "rb") as f:
        if f.read(8) != _MAGIC:
            raise BagError(f"{path} is not an MCAP file (bad magic)")
        while True:
            offset = f.tell()
            head = f.read(9)
            if not head:
                report.truncated_at = offset
                report.problems.append(f"no footer: file ends at byte {offset}")
                return
            if len(head) < 9:
                report.truncated_at = offset
                report.problems.append(f"record header cut at byte {offset}")
                return
            opcode, length = struct.unpack("<BQ", head)
            if opcode == Opcode.FOOTER:
                report.complete = True
                return
            body = f.read(length)
            if len(body) < length:
                report.truncated_at = offset
                report.problems.append(
                    f"record (opcode 0x{opcode:02x}) at byte {offset} cut: {len(body)} of {length} bytes"
                )
                return
            stream = ReadDataStream(io.BytesIO(body))
            try:
                if opcode == Opcode.SCHEMA:
                    yield Schema.read(stream)
                elif opcode == Opcode.CHANNEL:
                    yield Channel.read(stream)
                elif opcode == Opcode.MESSAGE:
                    yield Message.read(stream, length)
                elif opcode == Opcode.CHUNK:
                    try:
                        records = breakup_chunk(Chunk.read(stream), validate_crc=True)
                    except (McapError, ValueError, struct.error, zlib.error, EOFError) as exc:
                        report.chunks_bad += 1
                        report.problems.append(f"chunk at byte {offset} skipped: {exc}")
                        continue
                    report.chunks_ok += 1
                    for rec in records:
                        if isinstance(rec, (Schema, Channel, Message)):
                            yield rec
            except (McapError, struct.error, UnicodeDecodeError, EOFError) as exc:
                report.problems.append(f"record (opcode 0x{opcode:02x}) at byte {offset} unreadable: {exc}")


class BagReader:
    """Messages and topics of one bag (one file, or the files of a split bag in order).

    Parameters
    ----------
    paths : path or sequence of paths
        ``.mcap`` files (or a folder of them), read one after the other.
    tolerant : bool
        Read files without a summary (a killed writer) by scanning their intact chunks; otherwise
        such a file raises :class:`BagError` that says to run ``fluo bag recover``.
    """

    def __init__(self, paths: str | Path | Sequence[str | Path], *, tolerant: bool = False):
        self.paths = _as_paths(paths)
        self.tolerant = tolerant
        self.complete = {p: _has_summary(p) for p in self.paths}
        if not tolerant:
            for p, ok in self.complete.items():
                if not ok:
                    raise BagError(
                        f"{p} is incomplete (no summary: was the recorder killed?); "
                        f"read it with tolerant=True or run `fluo bag recover {p}`"
                    )
        self.reports: dict[Path, ScanReport] = {}
        self._channels: dict[str, ChannelInfo] | None = None
        self._times: tuple[int | None, int | None] = (None, None)

    # -- topics ---------------------------------------------------------------------------------
    def _collect(self) -> None:
        channels: dict[str, ChannelInfo] = {}
        t0: int | None = None
        t1: int | None = None
        for p in self.paths:
            if self.complete[p]:
                with open(p, "rb") as f:
                    summary = make_reader(f).get_summary()
                if summary is None:
                    continue
                stats = summary.statistics
                for cid, ch in summary.channels.items():
                    schema = summary.schemas.get(ch.schema_id)
                    info = channels.setdefault(ch.topic, _info(ch, schema))
                    info.count += stats.channel_message_counts.get(cid, 0) if stats else 0
                if stats and stats.message_count:
                    t0 = stats.message_start_time if t0 is None else min(t0, stats.message_start_time)
                    t1 = stats.message_end_time if t1 is None else max(t1, stats.message_end_time)
            else:
                for m in self._tolerant_messages(p, TopicFilter(), None, None, channels=channels):
                    channels[m.topic].count += 1
                    t0 = m.log_time_ns if t0 is None else min(t0, m.log_time_ns)
                    t1 = m.log_time_ns if t1 is None else max(t1, m.log_time_ns)
        self._channels = channels
        self._times = (t0, t1)

    @property
    def topics(self) -> dict[str, ChannelInfo]:
        """topic -> :class:`ChannelInfo` (with message counts)."""
        if self._channels is None:
            self._collect()
        return dict(self._channels or {})

    @property
    def start_ns(self) -> int | None:
        if self._channels is None:
            self._collect()
        return self._times[0]

    @property
    def end_ns(self) -> int | None:
        if self._channels is None:
            self._collect()
        return self._times[1]

    # -- messages -------------------------------------------------------------------------------
    def _tolerant_messages(
        self, path: Path, flt: TopicFilter, start_ns: int | None, end_ns: int | None,
        *, channels: dict[str, ChannelInfo] | None = None,
    ) -> Iterator[BagMessage]:
        report = ScanReport(str(path))
        self.reports[path] = report
        schemas: dict[int, Schema] = {}
        chans: dict[int, Channel] = {}
        for rec in _scan_records(path, report):
            if isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                chans[rec.id] = rec
                if channels is not None and rec.topic not in channels:
                    channels[rec.topic] = _info(rec, schemas.get(rec.schema_id))
            else:
                ch = chans.get(rec.channel_id)
                if ch is None:
                    report.problems.append(f"message on unknown channel {rec.channel_id} skipped")
                    continue
                report.messages += 1
                if not flt.accepts(ch.topic):
                    continue
                if start_ns is not None and rec.log_time < start_ns:
                    continue
                if end_ns is not None and rec.log_time >= end_ns:
                    continue
                schema = schemas.get(ch.schema_id)
                yield BagMessage(
                    ch.topic, schema.name if schema else "", bytes(rec.data), rec.log_time,
                    rec.publish_time, rec.sequence,
                )

    def messages(
        self,
        *,
        topics: Iterable[str] | None = None,
        regex: str = "",
        exclude: str = "",
        start_ns: int | None = None,
        end_ns: int | None = None,
    ) -> Iterator[BagMessage]:
        """Messages in log-time order (file after file), filtered.

        Parameters
        ----------
        topics : iterable of str, optional
            Exact topic names to keep.
        regex : str
            Also keep topics that fully match this regular expression.
        exclude : str
            Drop topics that fully match this regular expression.
        start_ns, end_ns : int, optional
            Keep ``start_ns <= log_time < end_ns`` (nanoseconds, the bag's log clock).
        """
        flt = TopicFilter(tuple(topics or ()), regex, exclude)
        for p in self.paths:
            if not self.complete[p]:
                yield from self._tolerant_messages(p, flt, start_ns, end_ns)
                continue
            with open(p, "rb") as f:
                reader = make_reader(f)
                summary = reader.get_summary()
                names = sorted({c.topic for c in summary.channels.values()}) if summary else []
                wanted = [t for t in names if flt.accepts(t)]
                if not wanted:
                    continue
                for schema, channel, msg in reader.iter_messages(
                    topics=wanted, starting_at=start_ns, ending_before=end_ns, log_time_order=True
                ):
                    yield BagMessage(
                        channel.topic, schema.name if schema else "", bytes(msg.data), msg.log_time,
                        msg.publish_time, msg.sequence,
                    )

    def __iter__(self) -> Iterator[BagMessage]:
        return self.messages()


def _info(ch: Channel, schema: Schema | None) -> ChannelInfo:
    return ChannelInfo(
        topic=ch.topic,
        type_name=schema.name if schema else "",
        schema_encoding=schema.encoding if schema else "",
        schema_text=schema.data.decode("utf-8", "replace") if schema else "",
        message_encoding=ch.message_encoding,
        metadata=dict(ch.metadata),
    )


def recover(src: str | Path, dst: str | Path, *, zstd: bool = False) -> dict:
    """Rewrite every intact chunk of ``src`` (e.g. after the recorder was killed) into ``dst``.

    Returns
    -------
    dict
        ``source``, ``output``, ``complete`` (the source had its footer), ``chunks_ok``,
        ``chunks_bad``, ``truncated_at`` (byte offset or None), ``topics`` (topic -> messages
        recovered), ``messages``, ``problems`` (list of str).
    """
    from fluo_mocap_bringup.bag.writer import BagWriter, WriterConfig

    src, dst = Path(src), Path(dst)
    if src.resolve() == dst.resolve():
        raise ValueError(f"recover output {dst} must differ from its input")
    reader = BagReader(src, tolerant=True)
    reader.complete[src] = False  # always scan: that is the point
    channels: dict[str, ChannelInfo] = {}
    writer = BagWriter(dst, WriterConfig(zstd=zstd))
    for m in reader._tolerant_messages(src, TopicFilter(), None, None, channels=channels):
        if not writer.has_topic(m.topic):
            info = channels[m.topic]
            md = dict(info.metadata)
            writer.add_topic(
                m.topic, info.type_name, info.schema_text,
                qos_profiles=md.pop("offered_qos_profiles", ""), type_hash=md.pop("topic_type_hash", ""),
                schema_encoding=info.schema_encoding, message_encoding=info.message_encoding,
                extra_metadata=md,
            )
        writer.write(m.topic, m.data, m.log_time_ns, m.publish_time_ns, sequence=m.sequence)
    out = writer.close()
    rep = reader.reports[src]
    return {
        "source": str(src),
        "output": str(dst),
        "complete": rep.complete,
        "chunks_ok": rep.chunks_ok,
        "chunks_bad": rep.chunks_bad,
        "truncated_at": rep.truncated_at,
        "topics": out["topics"],
        "messages": out["messages"],
        "problems": list(rep.problems),
    }
