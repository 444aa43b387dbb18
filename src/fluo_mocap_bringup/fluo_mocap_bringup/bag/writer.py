"""MCAP writer in the shape rosbag2 writes (profile ``ros2``, ``ros2msg`` schemas, ``cdr`` messages).

What a file holds (ENVIRONMENT.md, "MCAP the way rosbag2 writes it"):

- header profile ``ros2``; per topic one schema (``pkg/msg/Name``, encoding ``ros2msg``, text from
  :func:`fluo_mocap_bringup.bag.schema.msg_definition`) and one channel (message encoding ``cdr``)
  whose metadata carries ``offered_qos_profiles`` (YAML, the rosbag2 Jazzy "version 9" form made by
  :func:`qos_profiles_yaml`) and ``topic_type_hash`` (``RIHS01_...``);
- messages in chunks of about ``chunk_size_bytes`` with a CRC of each chunk, optionally zstd; a message at
  least that large (a full-resolution image) is a chunk of its own, written straight from its bytes
  (:class:`fluo_mocap_bringup.bag.mcap_file.McapFileWriter`);
- log_time = receive time, publish_time = send time (integer nanoseconds);
- a ``rosbag2`` metadata record (``serialized_metadata``) and the usual summary, indexes, statistics.

Crash safety: MCAP records are length prefixed and each chunk carries its CRC, so a killed writer
loses only the chunk it had open. :class:`BagWriter` closes the open chunk at least every
``flush_interval_s`` (and flushes it to the operating system) so that loss is bounded in time too;
:func:`fluo_mocap_bringup.bag.reader.recover` brings the complete chunks back.

Splitting: with ``split_size_mb`` or ``split_duration_s`` the output ``OUT.mcap`` becomes
``OUT_0.mcap``, ``OUT_1.mcap``, ... (the rosbag2 naming); each file is complete on its own.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from fluo_common.constants import NS_PER_S
from fluo_mocap_bringup.bag.mcap_file import McapFileWriter

__all__ = [
    "BagWriter",
    "TopicInfo",
    "WriterConfig",
    "qos_profile_dict",
    "qos_profiles_yaml",
]

LIBRARY = "fluo_mocap_bringup/0.2"
#: ``rmw`` "infinite" duration (INT64_MAX ns) as rosbag2 Jazzy writes it.
_INFINITE_NS = 2**63 - 1


@dataclass(frozen=True)
class WriterConfig:
    """Every option of :class:`BagWriter`, validated once.

    Attributes
    ----------
    zstd : bool
        Compress chunks with zstd (~150 MB/s in Python, 18 % smaller on noisy 12-bit frames).
    chunk_size_bytes : int
        A chunk is closed once its uncompressed content exceeds this.
    split_size_mb : float
        Start a new file once the current one holds this many MB (10^6 bytes); 0 = never.
    split_duration_s : float
        Start a new file once its messages span this many seconds of log time; 0 = never.
    flush_interval_s : float
        Close the open chunk and hand it to the OS at least this often (bounds what SIGKILL loses).
    """

    zstd: bool = False
    chunk_size_bytes: int = 1024 * 1024
    split_size_mb: float = 0.0
    split_duration_s: float = 0.0
    flush_interval_s: float = 1.0

    def __post_init__(self) -> None:
        if self.chunk_size_bytes < 1024:
            raise ValueError(f"chunk_size_bytes must be >= 1024, got {self.chunk_size_bytes}")
        if self.split_size_mb < 0:
            raise ValueError(f"split_size_mb must be >= 0 (0 = off), got {self.split_size_mb}")
        if self.split_duration_s < 0:
            raise ValueError(f"split_duration_s must be >= 0 (0 = off), got {self.split_duration_s}")
        if self.flush_interval_s <= 0:
            raise ValueError(f"flush_interval_s must be > 0, got {self.flush_interval_s}")

    @property
    def splitting(self) -> bool:
        return self.split_size_mb > 0 or self.split_duration_s > 0


@dataclass
class TopicInfo:
    """One topic of a bag: what its channel says."""

    topic: str
    type_name: str
    schema_text: str
    schema_encoding: str = "ros2msg"
    message_encoding: str = "cdr"
    metadata: dict[str, str] = field(default_factory=dict)


def _duration_dict(ns: int | None) -> dict[str, int]:
    ns = _INFINITE_NS if ns is None or ns < 0 or ns >= _INFINITE_NS else int(ns)
    return {"sec": ns // NS_PER_S, "nsec": ns % NS_PER_S}


def qos_profile_dict(
    *,
    history: str = "keep_last",
    depth: int = 10,
    reliability: str = "reliable",
    durability: str = "volatile",
    deadline_ns: int | None = None,
    lifespan_ns: int | None = None,
    liveliness: str = "automatic",
    liveliness_lease_duration_ns: int | None = None,
    avoid_ros_namespace_conventions: bool = False,
) -> dict:
    """One QoS profile as rosbag2 (metadata version 9) writes it; None durations mean infinite."""
    return {
        "history": history,
        "depth": int(depth),
        "reliability": reliability,
        "durability": durability,
        "deadline": _duration_dict(deadline_ns),
        "lifespan": _duration_dict(lifespan_ns),
        "liveliness": liveliness,
        "liveliness_lease_duration": _duration_dict(liveliness_lease_duration_ns),
        "avoid_ros_namespace_conventions": bool(avoid_ros_namespace_conventions),
    }


def qos_profiles_yaml(profiles: Sequence[Mapping]) -> str:
    """The ``offered_qos_profiles`` channel metadata: a YAML list of :func:`qos_profile_dict` items.

    Written by hand (block style, the key order of rosbag2) so no YAML library choice leaks into
    the file; ``yaml.safe_load`` and rosbags' parser read it back.
    """
    lines: list[str] = []
    for p in profiles:
        first = True
        for key in (
            "history", "depth", "reliability", "durability", "deadline", "lifespan", "liveliness",
            "liveliness_lease_duration", "avoid_ros_namespace_conventions",
        ):
            value = p[key]
            lead = "- " if first else "  "
            first = False
            if isinstance(value, Mapping):
                lines.append(f"{lead}{key}:")
                lines.append(f"    sec: {int(value['sec'])}")
                lines.append(f"    nsec: {int(value['nsec'])}")
            elif isinstance(value, bool):
                lines.append(f"{lead}{key}: {'true' if value else 'false'}")
            else:
                lines.append(f"{lead}{key}: {value}")
    return "\n".join(lines)


def _split_paths(path: Path, index: int) -> Path:
    return path.with_name(f"{path.stem}_{index}{path.suffix or '.mcap'}")


class _File:
    """One open MCAP file of a (possibly split) bag."""

    def __init__(self, path: Path, config: WriterConfig):
        self.path = path
        self.fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        self.writer = McapFileWriter(self.fd, chunk_size=config.chunk_size_bytes,
                                     compression="zstd" if config.zstd else "", enable_crcs=True)
        self.writer.start(profile="ros2", library=LIBRARY)
        self.channels: dict[str, int] = {}
        self.counts: dict[str, int] = {}
        self.first_log_ns: int | None = None
        self.last_log_ns: int | None = None
        self.bytes_added = 0
        self.last_tell = self.writer.tell()

    def close(self, bag_metadata: str) -> int:
        try:
            self.writer.add_metadata("rosbag2", {"serialized_metadata": bag_metadata})
            self.writer.finish()
        finally:
            os.close(self.fd)
        return self.path.stat().st_size


class BagWriter:
    """Write raw CDR messages to MCAP files that rosbag2 tooling, Foxglove and rosbags open.

    Parameters
    ----------
    path : str or Path
        Output file (``.mcap``). With splitting on, files are ``<stem>_<i>.mcap`` next to it.
    config : WriterConfig, optional
    clock : callable, optional
        Monotonic seconds, used only for the flush interval (tests pass a fake one).

    Examples
    --------
    >>> w = BagWriter("out.mcap")                                        # doctest: +SKIP
    >>> w.add_topic("/chatter", "std_msgs/msg/String", schema_text)      # doctest: +SKIP
    >>> w.write("/chatter", cdr_bytes, log_time_ns=t_ns)                 # doctest: +SKIP
    >>> w.close()["topics"]                                              # doctest: +SKIP
    {'/chatter': 1}

    Not thread-safe: one thread writes (the recorder node gives it its own).
    """

    def __init__(
        self,
        path: str | Path,
        config: WriterConfig | None = None,
        *,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.path = Path(path)
        self.config = config or WriterConfig()
        if self.path.suffix != ".mcap":
            raise ValueError(f"output {self.path} must end in .mcap")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._clock = clock
        self._topics: dict[str, TopicInfo] = {}
        self._files: list[Path] = []
        self._sizes: list[int] = []
        self._file: _File | None = None
        self._counts: dict[str, int] = {}
        self._bytes_in = 0
        self._first_log_ns: int | None = None
        self._last_log_ns: int | None = None
        self._chunk_open_since: float | None = None
        self._closed = False
        self._summary: dict | None = None

    # -- topics -------------------------------------------------------------------------------
    def add_topic(
        self,
        topic: str,
        type_name: str,
        schema_text: str,
        *,
        qos_profiles: str = "",
        type_hash: str = "",
        schema_encoding: str = "ros2msg",
        message_encoding: str = "cdr",
        extra_metadata: Mapping[str, str] | None = None,
    ) -> None:
        """Declare a topic; its schema and channel go into each file before its first message."""
        if topic in self._topics:
            raise ValueError(f"topic {topic!r} already added")
        metadata = {"offered_qos_profiles": qos_profiles, "topic_type_hash": type_hash}
        metadata.update(extra_metadata or {})
        self._topics[topic] = TopicInfo(
            topic, type_name, schema_text, schema_encoding, message_encoding, metadata
        )

    @property
    def topics(self) -> dict[str, TopicInfo]:
        return dict(self._topics)

    def has_topic(self, topic: str) -> bool:
        return topic in self._topics

    # -- writing ------------------------------------------------------------------------------
    def _open_next(self) -> _File:
        if not self.config.splitting:
            path = self.path
        else:
            path = _split_paths(self.path, len(self._files))
        f = _File(path, self.config)
        self._files.append(path)
        self._file = f
        return f

    def _channel(self, f: _File, topic: str) -> int:
        cid = f.channels.get(topic)
        if cid is None:
            info = self._topics[topic]
            sid = f.writer.register_schema(
                name=info.type_name, encoding=info.schema_encoding, data=info.schema_text.encode()
            )
            cid = f.writer.register_channel(
                topic=topic, message_encoding=info.message_encoding, schema_id=sid,
                metadata=dict(info.metadata),
            )
            f.channels[topic] = cid
            f.bytes_added += len(info.schema_text) + 200
        return cid

    def _needs_split(self, f: _File, log_time_ns: int, size: int) -> bool:
        if f.first_log_ns is None:
            return False
        c = self.config
        if c.split_size_mb > 0 and f.bytes_added + size > c.split_size_mb * 1e6:
            return True
        return c.split_duration_s > 0 and log_time_ns - f.first_log_ns >= c.split_duration_s * NS_PER_S

    def write(
        self,
        topic: str,
        data: bytes,
        log_time_ns: int,
        publish_time_ns: int | None = None,
        *,
        sequence: int = 0,
    ) -> None:
        """Append one serialized message.

        Raises
        ------
        KeyError
            When ``topic`` was not added with :meth:`add_topic`.
        RuntimeError
            After :meth:`close`.
        """
        if self._closed:
            raise RuntimeError(f"bag {self.path} is closed")
        if topic not in self._topics:
            raise KeyError(f"topic {topic!r} was not added to bag {self.path}; added: {list(self._topics)}")
        log_time_ns = int(log_time_ns)
        publish_time_ns = log_time_ns if publish_time_ns is None else int(publish_time_ns)
        f = self._file or self._open_next()
        if self._needs_split(f, log_time_ns, len(data)):
            self._close_file(f)
            f = self._open_next()
        cid = self._channel(f, topic)
        f.writer.add_message(
            channel_id=cid, log_time=log_time_ns, data=data, publish_time=publish_time_ns,
            sequence=sequence & 0xFFFFFFFF,
        )
        f.counts[topic] = f.counts.get(topic, 0) + 1
        f.bytes_added += len(data) + 40
        f.first_log_ns = log_time_ns if f.first_log_ns is None else min(f.first_log_ns, log_time_ns)
        f.last_log_ns = log_time_ns if f.last_log_ns is None else max(f.last_log_ns, log_time_ns)
        self._counts[topic] = self._counts.get(topic, 0) + 1
        self._bytes_in += len(data)
        self._first_log_ns = log_time_ns if self._first_log_ns is None else min(self._first_log_ns, log_time_ns)
        self._last_log_ns = log_time_ns if self._last_log_ns is None else max(self._last_log_ns, log_time_ns)
        tell = f.writer.tell()
        if tell != f.last_tell:  # the writer wrote a chunk (straight to the OS)
            f.last_tell = tell
            self._chunk_open_since = None
        elif self._chunk_open_since is None:
            self._chunk_open_since = self._clock()
        else:
            self.maybe_flush()

    def maybe_flush(self) -> bool:
        """Close the open chunk if it is older than ``flush_interval_s``; True when it did."""
        f = self._file
        if f is None or self._chunk_open_since is None:
            return False
        if self._clock() - self._chunk_open_since < self.config.flush_interval_s:
            return False
        self.flush()
        return True

    def flush(self) -> None:
        """Close the open chunk and hand everything written so far to the OS."""
        f = self._file
        if f is None:
            return
        f.writer.flush()
        f.last_tell = f.writer.tell()
        self._chunk_open_since = None

    # -- closing ------------------------------------------------------------------------------
    def _bag_metadata(self, f: _File) -> str:
        """The rosbag2 ``serialized_metadata`` (a small ``rosbag2_bagfile_information`` YAML)."""
        start = f.first_log_ns or 0
        dur = (f.last_log_ns or start) - start
        lines = [
            "rosbag2_bagfile_information:",
            "  version: 9",
            "  storage_identifier: mcap",
            f"  duration:\n    nanoseconds: {dur}",
            f"  starting_time:\n    nanoseconds_since_epoch: {start}",
            f"  message_count: {sum(f.counts.values())}",
            "  topics_with_message_count:" + ("" if f.channels else " []"),
        ]
        for topic in f.channels:
            info = self._topics[topic]
            lines += [
                "    - topic_metadata:",
                f"        name: {_yaml_str(topic)}",
                f"        type: {_yaml_str(info.type_name)}",
                f"        serialization_format: {info.message_encoding}",
                f"        offered_qos_profiles: {_yaml_str(info.metadata.get('offered_qos_profiles', ''))}",
                f"        type_description_hash: {_yaml_str(info.metadata.get('topic_type_hash', ''))}",
                f"      message_count: {f.counts.get(topic, 0)}",
            ]
        lines += [
            '  compression_format: ""',
            '  compression_mode: ""',
            "  relative_file_paths:",
            f"    - {_yaml_str(f.path.name)}",
            "  files: []",
            "  custom_data: ~",
            "  ros_distro: jazzy",
        ]
        return "\n".join(lines) + "\n"

    def _close_file(self, f: _File) -> None:
        self._sizes.append(f.close(self._bag_metadata(f)))
        self._file = None
        self._chunk_open_since = None

    def stats(self) -> dict:
        """Counts so far (files, per-topic messages, payload bytes, log-time span)."""
        return {
            "files": [str(p) for p in self._files],
            "topics": dict(self._counts),
            "messages": sum(self._counts.values()),
            "payload_bytes": self._bytes_in,
            "start_ns": self._first_log_ns,
            "end_ns": self._last_log_ns,
        }

    def close(self) -> dict:
        """Finish every file (summary, indexes, statistics); idempotent.

        Returns
        -------
        dict
            ``files`` (paths), ``topics`` (topic -> count), ``messages``, ``payload_bytes``,
            ``bytes`` (file sizes together), ``start_ns``, ``end_ns``.
        """
        if self._summary is not None:
            return dict(self._summary)
        if self._file is not None:
            self._close_file(self._file)
        elif not self._files:  # nothing written: still leave a valid, empty bag
            self._close_file(self._open_next())
        self._closed = True
        out = self.stats()
        out["bytes"] = int(sum(self._sizes))
        self._summary = out
        return dict(out)

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _yaml_str(s: str) -> str:
    """A YAML double-quoted scalar (safe for the multi-line QoS text)."""
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
