"""The lean MCAP writer (:mod:`fluo_mocap_bringup.bag.mcap_file`), read back by the ``mcap`` package's readers.

Both readers of the ``mcap`` package check what we write: the seeking one works from the summary (chunk
indexes, statistics, message indexes), the non-seeking one from the records in order, both with CRC checks
on. Messages larger than a chunk (the full-resolution images) take the one-message-chunk path, smaller ones
the gathered path; both are mixed here, on two channels, with and without zstd.
"""

from __future__ import annotations

import os

import numpy as np
import pytest
from mcap.reader import NonSeekingReader, make_reader

from fluo_mocap_bringup.bag import mcap_file
from fluo_mocap_bringup.bag.mcap_file import McapFileWriter
from fluo_mocap_bringup.bag.reader import recover

CHUNK = 4096


def _payloads(n: int = 30) -> list[tuple[int, int, bytes]]:
    """(channel, log time ns, bytes): every third one larger than a chunk; log times not all in order."""
    rng = np.random.default_rng(3)
    out = []
    for i in range(n):
        size = int(rng.integers(CHUNK, 3 * CHUNK)) if i % 3 == 0 else int(rng.integers(1, 900))
        t = 1_000_000 * i + (500_000 if i == 7 else 0)  # message 7 later than 8: kept as written, indexed by time
        out.append((i % 2, t, rng.integers(0, 256, size, dtype=np.uint8).tobytes()))
    return out


def _write(path, payloads, *, compression: str = "") -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
        w = McapFileWriter(fd, chunk_size=CHUNK, compression=compression)
        w.start("ros2", "test")
        sid = w.register_schema("pkg/msg/A", "ros2msg", b"uint8[] data")
        ids = [w.register_channel(f"/t{c}", "cdr", sid, {"k": f"v{c}"}) for c in range(2)]
        for seq, (c, t, data) in enumerate(payloads):
            w.add_message(ids[c], t, data, t + 1, sequence=seq)
        w.add_metadata("rosbag2", {"serialized_metadata": "x: 1\n"})
        w.finish()
        assert w.tell() == os.fstat(fd).st_size
    finally:
        os.close(fd)


@pytest.mark.parametrize("compression", ["", "zstd"])
def test_both_readers_get_every_message_back(tmp_path, compression):
    payloads = _payloads()
    path = tmp_path / "a.mcap"
    _write(path, payloads, compression=compression)
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert summary.statistics.message_count == len(payloads)
        assert dict(summary.statistics.channel_message_counts) == {0: 15, 1: 15}
        assert summary.statistics.message_start_time == 0
        assert summary.statistics.message_end_time == 29_000_000
        assert summary.statistics.metadata_count == 1
        assert {ch.topic: ch.metadata for ch in summary.channels.values()} == {"/t0": {"k": "v0"}, "/t1": {"k": "v1"}}
        big = sum(1 for _, _, d in payloads if len(d) >= CHUNK)
        assert summary.statistics.chunk_count >= big + 1
        assert all(ci.compression == compression for ci in summary.chunk_indexes)
        got = [(ch.topic, m.log_time, m.publish_time, m.sequence, m.data)
               for _, ch, m in reader.iter_messages(log_time_order=True)]
        assert [m.name for m in reader.iter_metadata()] == ["rosbag2"]
    want = sorted(((f"/t{c}", t, t + 1, s, d) for s, (c, t, d) in enumerate(payloads)), key=lambda r: r[1])
    assert got == want
    with open(path, "rb") as f:
        streamed = [(ch.topic, m.sequence, m.data)
                    for _, ch, m in NonSeekingReader(f, validate_crcs=True).iter_messages()]
    assert streamed == [(f"/t{c}", s, d) for s, (c, _, d) in enumerate(payloads)]  # file order = write order


def test_message_indexes_point_at_their_messages(tmp_path):
    """Each chunk's message index gives each message's log time and its offset in the chunk's records."""
    from mcap.records import Chunk, MessageIndex
    from mcap.stream_reader import StreamReader, breakup_chunk

    payloads = _payloads(12)
    path = tmp_path / "i.mcap"
    _write(path, payloads)
    chunk, n_indexed = None, 0
    with open(path, "rb") as f:
        for rec in StreamReader(f, emit_chunks=True, validate_crcs=True).records:
            if isinstance(rec, Chunk):
                chunk = rec
            elif isinstance(rec, MessageIndex):
                msgs = breakup_chunk(chunk)
                for t, offset in rec.records:
                    # the record at that offset: opcode 0x05, then its channel id and log time
                    body = chunk.data[offset:]
                    assert body[0] == 0x05
                    assert int.from_bytes(body[9:11], "little") == rec.channel_id
                    assert int.from_bytes(body[15:23], "little") == t
                    n_indexed += 1
                assert len(msgs) >= len(rec.records)
    assert n_indexed == len(payloads)


def test_partial_writes_give_the_same_file(tmp_path, monkeypatch):
    payloads = _payloads(9)
    whole = tmp_path / "whole.mcap"
    _write(whole, payloads)
    real = os.writev

    def short(fd, parts):  # the kernel may take fewer bytes than offered: at most 1000 a call here
        buf = b"".join(bytes(p) for p in parts)[:1000]
        return real(fd, [buf])

    monkeypatch.setattr(mcap_file.os, "writev", short)
    part = tmp_path / "part.mcap"
    _write(part, payloads)
    assert part.read_bytes() == whole.read_bytes()


def test_a_file_cut_inside_a_large_chunk_keeps_every_complete_chunk(tmp_path):
    payloads = _payloads(12)
    path = tmp_path / "full.mcap"
    _write(path, payloads)
    data = path.read_bytes()
    # cut in the middle of the last one-message chunk (message 9 is the last larger than a chunk)
    with open(path, "rb") as f:
        offsets = [(ci.chunk_start_offset, ci.chunk_length) for ci in make_reader(f).get_summary().chunk_indexes]
    start, length = offsets[-2] if len(payloads[-1][2]) < CHUNK else offsets[-1]
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: start + length // 2])
    out = recover(cut, tmp_path / "rec.mcap")
    with open(tmp_path / "rec.mcap", "rb") as f:
        kept = [m.data for _, _, m in make_reader(f, validate_crcs=True).iter_messages(log_time_order=False)]
    n_before = sum(1 for s, e in offsets if s + e <= start)
    assert kept, out
    assert kept == [d for _, _, d in payloads][: len(kept)]
    assert len(kept) >= n_before  # every message of every complete chunk before the cut


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="compression"):
        McapFileWriter(0, compression="lz4")
    fd = os.open(os.devnull, os.O_WRONLY)
    try:
        with pytest.raises(KeyError, match="channel 3"):
            McapFileWriter(fd).add_message(3, 0, b"x", 0)
    finally:
        os.close(fd)
