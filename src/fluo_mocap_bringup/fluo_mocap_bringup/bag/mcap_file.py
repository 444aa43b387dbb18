"""A lean MCAP file writer: chunked, indexed, written straight to the file descriptor (issue 15).

Written from the MCAP specification (format version 0: magic, Header, data section, DataEnd, summary
section with Schema, Channel, Statistics, ChunkIndex and MetadataIndex records, SummaryOffset records,
Footer, magic). It writes what :class:`fluo_mocap_bringup.bag.writer.BagWriter` needs, and nothing else
(no attachments, no lz4).

Why not the ``mcap`` package's writer: at full resolution the recorder writes two 3.44 MB images per
frame, and that writer moves each byte several times: into the chunk's buffer, out of it, CRC, into the
chunk record's buffer, out of it, a second CRC for the data section, then into the file. Here:

- a message that fills a chunk on its own (an image) becomes a one-message chunk whose record header is
  packed by hand and written with the message bytes in one ``os.writev``: one CRC pass (zlib releases
  the GIL for it) and the kernel's copy, nothing else;
- smaller messages (markers, poses, masks at 1/4 scale) gather in one ``bytearray`` until
  ``chunk_size`` and are written the same way;
- the data section's CRC is written as 0 ("not available", as the specification allows): every chunk
  carries the CRC of its records, which is what a reader checks and what
  :func:`fluo_mocap_bringup.bag.reader.recover` keeps chunks by.

Schema and channel records go into the data section as they are registered (before any message that uses
them, so that a file cut short still reads from its start) and again into the summary.

Measured by ``tests/bench/test_bench_recorder.py`` (``bag_writer`` against ``bare``, the ``mcap`` package's
writer, same frames and run).
"""

from __future__ import annotations

import os
import struct
import zlib
from collections.abc import Mapping

__all__ = ["MAGIC", "McapFileWriter"]

MAGIC = b"\x89MCAP0\r\n"

# opcodes of the MCAP specification
_HEADER, _FOOTER, _SCHEMA, _CHANNEL, _MESSAGE, _CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
_MESSAGE_INDEX, _CHUNK_INDEX, _STATISTICS, _METADATA, _METADATA_INDEX = 0x07, 0x08, 0x0B, 0x0C, 0x0D
_SUMMARY_OFFSET, _DATA_END = 0x0E, 0x0F

_RECORD = struct.Struct("<BQ")  # opcode, content length
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # record prefix + channel id, sequence, log time, publish time
_U16, _U32, _U64 = struct.Struct("<H"), struct.Struct("<I"), struct.Struct("<Q")


def _string(s: str) -> bytes:
    b = s.encode()
    return _U32.pack(len(b)) + b


def _bytes(b: bytes) -> bytes:
    return _U32.pack(len(b)) + b


def _string_map(m: Mapping[str, str]) -> bytes:
    body = b"".join(_string(k) + _string(v) for k, v in sorted(m.items()))
    return _U32.pack(len(body)) + body


def _record(opcode: int, content: bytes) -> bytes:
    return _RECORD.pack(opcode, len(content)) + content


class McapFileWriter:
    """Write one MCAP file (profile and encodings as given; ``BagWriter`` uses ``ros2`` / ``cdr``).

    Parameters
    ----------
    fd : int
        A file descriptor open for writing at offset 0 (the writer owns its position; it does not close it).
    chunk_size : int
        A chunk is written once its records exceed this many bytes; a message at least this large is a
        chunk of its own.
    compression : {"", "zstd"}
        Chunk compression ("" = none).
    enable_crcs : bool
        CRC-32 of each chunk's uncompressed records and of the summary section.

    Raises
    ------
    OSError
        From the file system (a full disk, for one): what was written before stays readable up to the
        last complete chunk.
    """

    def __init__(self, fd: int, *, chunk_size: int = 1024 * 1024, compression: str = "",
                 enable_crcs: bool = True):
        if compression not in ("", "zstd"):
            raise ValueError(f"compression must be '' or 'zstd', got {compression!r}")
        self._fd = fd
        self._pos = 0
        self.chunk_size = int(chunk_size)
        self.compression = compression
        self.crcs = bool(enable_crcs)
        self._zstd = None
        if compression == "zstd":
            import zstandard

            self._zstd = zstandard.ZstdCompressor()
        self._schemas: list[bytes] = []  # records, for the summary
        self._channels: list[bytes] = []
        self._n_schemas = self._n_channels = 0
        self._chunk_indexes: list[bytes] = []
        self._metadata_indexes: list[bytes] = []
        self._channel_counts: dict[int, int] = {}
        self._n_messages = 0
        self._start: int | None = None
        self._end: int | None = None
        self._finished = False
        self._new_chunk()

    # -- low level -------------------------------------------------------------------------------
    def tell(self) -> int:
        """Bytes written to the file so far."""
        return self._pos

    def _put(self, *parts) -> None:
        """Write ``parts`` in order with as few system calls as the kernel allows (partial writes go on)."""
        n = sum(len(p) for p in parts)
        views = [memoryview(p) for p in parts if len(p)]
        while views:
            done = os.writev(self._fd, views)
            while views and done >= len(views[0]):
                done -= len(views[0])
                views.pop(0)
            if views and done:
                views[0] = views[0][done:]
        self._pos += n

    def _new_chunk(self) -> None:
        self._records = bytearray()
        self._index: dict[int, list[tuple[int, int]]] = {}
        self._chunk_start: int | None = None
        self._chunk_end: int | None = None

    # -- records ---------------------------------------------------------------------------------
    def start(self, profile: str, library: str) -> None:
        """Magic and Header record."""
        self._put(MAGIC, _record(_HEADER, _string(profile) + _string(library)))

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        """A Schema record (ids from 1); returns its id."""
        self._n_schemas += 1
        rec = _record(_SCHEMA, _U16.pack(self._n_schemas) + _string(name) + _string(encoding) + _bytes(data))
        self._schemas.append(rec)
        self._put(rec)
        return self._n_schemas

    def register_channel(self, topic: str, message_encoding: str, schema_id: int,
                         metadata: Mapping[str, str] | None = None) -> int:
        """A Channel record (ids from 0); returns its id."""
        cid = self._n_channels
        self._n_channels += 1
        rec = _record(_CHANNEL, _U16.pack(cid) + _U16.pack(schema_id) + _string(topic) + _string(message_encoding)
                      + _string_map(metadata or {}))
        self._channels.append(rec)
        self._channel_counts[cid] = 0
        self._put(rec)
        return cid

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int,
                    sequence: int = 0) -> bool:
        """Append one message; True when a chunk went to the file with it (or before it)."""
        if channel_id not in self._channel_counts:
            raise KeyError(f"channel {channel_id} was not registered")
        head = _MESSAGE_HEAD.pack(_MESSAGE, 22 + len(data), channel_id, sequence & 0xFFFFFFFF, log_time, publish_time)
        self._n_messages += 1
        self._channel_counts[channel_id] += 1
        self._start = log_time if self._start is None else min(self._start, log_time)
        self._end = log_time if self._end is None else max(self._end, log_time)
        if len(head) + len(data) >= self.chunk_size:  # a chunk of its own, the open one first
            self._finish_chunk()
            self._write_chunk([head, data], {channel_id: [(log_time, 0)]}, log_time, log_time)
            return True
        offset = len(self._records)
        self._records += head
        self._records += data
        self._index.setdefault(channel_id, []).append((log_time, offset))
        self._chunk_start = log_time if self._chunk_start is None else min(self._chunk_start, log_time)
        self._chunk_end = log_time if self._chunk_end is None else max(self._chunk_end, log_time)
        if len(self._records) >= self.chunk_size:
            self._finish_chunk()
            return True
        return False

    def _finish_chunk(self) -> bool:
        if not self._records:
            return False
        records, index, start, end = self._records, self._index, self._chunk_start, self._chunk_end
        self._new_chunk()
        self._write_chunk([records], index, start, end)
        return True

    def _write_chunk(self, parts: list, index: dict[int, list[tuple[int, int]]], start: int, end: int) -> None:
        usize = sum(len(p) for p in parts)
        crc = 0
        if self.crcs:
            for p in parts:
                crc = zlib.crc32(p, crc)
        if self._zstd is not None:
            parts = [self._zstd.compress(b"".join(parts))]
        csize = sum(len(p) for p in parts)
        compression = _string(self.compression)
        head = (_RECORD.pack(_CHUNK, 8 + 8 + 8 + 4 + len(compression) + 8 + csize)
                + struct.pack("<QQQI", start, end, usize, crc) + compression + _U64.pack(csize))
        chunk_offset = self._pos
        chunk_length = len(head) + csize
        # message indexes follow their chunk, one per channel
        index_offsets, index_records = {}, []
        at = chunk_offset + chunk_length
        for cid in sorted(index):
            entries = b"".join(struct.pack("<QQ", t, o) for t, o in sorted(index[cid]))
            rec = _record(_MESSAGE_INDEX, _U16.pack(cid) + _U32.pack(len(entries)) + entries)
            index_offsets[cid] = at
            at += len(rec)
            index_records.append(rec)
        tail = b"".join(index_records)
        self._put(head, *parts, tail)
        offsets = b"".join(_U16.pack(c) + _U64.pack(o) for c, o in index_offsets.items())
        self._chunk_indexes.append(_record(_CHUNK_INDEX, struct.pack("<QQQQ", start, end, chunk_offset, chunk_length)
                                           + _U32.pack(len(offsets)) + offsets + _U64.pack(len(tail))
                                           + compression + _U64.pack(csize) + _U64.pack(usize)))

    def flush(self) -> None:
        """Write the open chunk now (its messages reach the operating system)."""
        self._finish_chunk()

    def add_metadata(self, name: str, metadata: Mapping[str, str]) -> None:
        """A Metadata record (after the open chunk), indexed in the summary."""
        self._finish_chunk()
        rec = _record(_METADATA, _string(name) + _string_map(metadata))
        self._metadata_indexes.append(_record(_METADATA_INDEX, _U64.pack(self._pos) + _U64.pack(len(rec))
                                              + _string(name)))
        self._put(rec)

    def finish(self) -> None:
        """The open chunk, DataEnd, the summary section, Footer and the closing magic; idempotent."""
        if self._finished:
            return
        self._finish_chunk()
        self._put(_record(_DATA_END, _U32.pack(0)))  # data section CRC: 0 = not available (module docstring)
        summary_start = self._pos
        counts = b"".join(_U16.pack(c) + _U64.pack(n) for c, n in sorted(self._channel_counts.items()))
        statistics = _record(_STATISTICS, struct.pack(
            "<QHIIIIQQ", self._n_messages, self._n_schemas, self._n_channels, 0, len(self._metadata_indexes),
            len(self._chunk_indexes), self._start or 0, self._end or 0) + _U32.pack(len(counts)) + counts)
        groups = [(_SCHEMA, self._schemas), (_CHANNEL, self._channels), (_STATISTICS, [statistics]),
                  (_CHUNK_INDEX, self._chunk_indexes), (_METADATA_INDEX, self._metadata_indexes)]
        summary, offsets, at = [], [], summary_start
        for opcode, records in groups:
            if not records:
                continue
            body = b"".join(records)
            offsets.append(_record(_SUMMARY_OFFSET, struct.pack("<BQQ", opcode, at, len(body))))
            summary.append(body)
            at += len(body)
        summary_offset_start = at
        summary_bytes = b"".join(summary) + b"".join(offsets)
        footer_head = _RECORD.pack(_FOOTER, 8 + 8 + 4) + _U64.pack(summary_start) + _U64.pack(summary_offset_start)
        crc = zlib.crc32(footer_head, zlib.crc32(summary_bytes)) if self.crcs else 0
        self._put(summary_bytes, footer_head, _U32.pack(crc), MAGIC)
        self._finished = True
