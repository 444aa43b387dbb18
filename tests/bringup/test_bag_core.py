"""MCAP core (no rclpy): schemas from .msg files, writer, reader filters, tolerant reading, recover, info.

Written files are read back with independent readers: ``rosbags`` (AnyReader, its own MCAP parser and
CDR decoder) and ``mcap_ros2.decoder`` (decodes from our schema text).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from fluo_mocap_bringup.bag.info import bag_info, format_info
from fluo_mocap_bringup.bag.reader import BagError, BagReader, TopicFilter, recover
from fluo_mocap_bringup.bag.schema import (
    UnknownTypeError,
    msg_definition,
    normalize_type_name,
    share_dirs_from_env,
    type_hash,
)
from fluo_mocap_bringup.bag.writer import BagWriter, WriterConfig, qos_profile_dict, qos_profiles_yaml

TS = get_typestore(Stores.ROS2_JAZZY)
DIRS = share_dirs_from_env({"AMENT_PREFIX_PATH": sys.prefix})
IMAGE = "sensor_msgs/msg/Image"
TREF = "sensor_msgs/msg/TimeReference"


def _image(i: int, rows: int = 8, cols: int = 6) -> bytes:
    T = TS.types
    data = (np.arange(rows * cols, dtype=np.uint16) + i).astype("<u2").view(np.uint8)
    m = T[IMAGE](
        header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=i, nanosec=7), frame_id=f"cam#{i}"),
        height=rows, width=cols, encoding="mono16", is_bigendian=0, step=cols * 2, data=data,
    )
    return bytes(TS.serialize_cdr(m, IMAGE))


def _tref(i: int) -> bytes:
    T = TS.types
    m = T[TREF](
        header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=i, nanosec=0), frame_id="mocap"),
        time_ref=T["builtin_interfaces/msg/Time"](sec=i, nanosec=5), source=f"pulse{i}",
    )
    return bytes(TS.serialize_cdr(m, TREF))


QOS = qos_profiles_yaml([qos_profile_dict(depth=10)])


def _writer(path: Path, **cfg) -> BagWriter:
    w = BagWriter(path, WriterConfig(**cfg))
    w.add_topic("/fluoro/image", IMAGE, msg_definition(IMAGE, DIRS), qos_profiles=QOS, type_hash=type_hash(IMAGE, DIRS))
    w.add_topic("/fluoro/exposure", TREF, msg_definition(TREF, DIRS), qos_profiles=QOS, type_hash=type_hash(TREF, DIRS))
    return w


def _fill(w: BagWriter, n: int = 20) -> list[tuple[str, int]]:
    order = []
    for i in range(n):
        t = 1_000_000_000 + i * 66_666_667
        w.write("/fluoro/exposure", _tref(i), t, t - 1000, sequence=i)
        w.write("/fluoro/image", _image(i), t + 10_000, t + 5_000, sequence=i)
        order += [("/fluoro/exposure", t), ("/fluoro/image", t + 10_000)]
    return order


# -- schema --------------------------------------------------------------------------------------
def test_schema_text_like_rosbag2():
    text = msg_definition("visualization_msgs/msg/MarkerArray", DIRS)
    sep = "=" * 80
    deps = [ln for ln in text.splitlines() if ln.startswith("MSG: ")]
    assert "MSG: visualization_msgs/Marker" in deps and "MSG: std_msgs/Header" in deps
    assert len(deps) == len(set(deps)), "each dependency once"
    assert text.count(sep) == len(deps)
    for i, line in enumerate(text.splitlines()):
        if line.startswith("MSG: "):
            assert text.splitlines()[i - 1] == sep
    assert normalize_type_name("sensor_msgs/Image") == IMAGE
    assert type_hash(IMAGE, DIRS).startswith("RIHS01_")


def test_schema_unknown_type_and_bad_name():
    with pytest.raises(UnknownTypeError, match="no_such_msgs/msg/Thing"):
        msg_definition("no_such_msgs/msg/Thing", DIRS)
    with pytest.raises(ValueError, match="pkg/msg/Name"):
        normalize_type_name("Image")
    assert type_hash("no_such_msgs/msg/Thing", DIRS) == ""


# -- writer / reader round trip ------------------------------------------------------------------
def test_round_trip_independent_readers(tmp_path):
    path = tmp_path / "a.mcap"
    with _writer(path) as w:
        order = _fill(w)
    summary = w.close()
    assert summary["topics"] == {"/fluoro/exposure": 20, "/fluoro/image": 20}
    assert summary["bytes"] == path.stat().st_size

    # mcap: profile, encodings, metadata, CRC-validated chunks, decoding from our schema text
    with open(path, "rb") as f:
        r = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
        assert r.get_header().profile == "ros2"
        s = r.get_summary()
        for ch in s.channels.values():
            assert ch.message_encoding == "cdr"
            assert s.schemas[ch.schema_id].encoding == "ros2msg"
            assert ch.metadata["topic_type_hash"].startswith("RIHS01_")
            assert yaml.safe_load(ch.metadata["offered_qos_profiles"])[0]["reliability"] == "reliable"
        assert s.chunk_indexes and all(ci.compression == "" for ci in s.chunk_indexes)
        decoded = [(c.topic, m.log_time, d) for _, c, m, d in r.iter_decoded_messages(log_time_order=True)]
    assert [(t, lt) for t, lt, _ in decoded] == order
    assert decoded[1][2].header.frame_id == "cam#0" and decoded[3][2].width == 6

    # rosbags: its own MCAP parser and CDR decoder, QoS parsed from our YAML
    with AnyReader([path], default_typestore=TS) as ar:
        assert {c.topic: c.msgcount for c in ar.connections} == summary["topics"]
        got = []
        for conn, ts, raw in ar.messages():
            msg = ar.deserialize(raw, conn.msgtype)
            got.append((conn.topic, ts, msg.header.frame_id))
        qos = ar.connections[0].ext.offered_qos_profiles
        assert qos and qos[0].depth == 10
    assert [(t, lt) for t, lt, _ in got] == order
    img = [g for g in got if g[0] == "/fluoro/image"]
    assert [g[2] for g in img] == [f"cam#{i}" for i in range(20)]

    # ours: raw bytes identical, publish times kept
    msgs = list(BagReader(path))
    assert [(m.topic, m.log_time_ns) for m in msgs] == order
    assert msgs[1].data == _image(0) and msgs[1].publish_time_ns == order[1][1] - 5_000
    assert msgs[1].type_name == IMAGE and msgs[2].sequence == 1


def test_reader_filters(tmp_path):
    path = tmp_path / "f.mcap"
    with _writer(path) as w:
        order = _fill(w, 10)
    r = BagReader(path)
    assert {m.topic for m in r.messages(topics=["/fluoro/image"])} == {"/fluoro/image"}
    assert {m.topic for m in r.messages(regex="/fluoro/.*", exclude=".*image")} == {"/fluoro/exposure"}
    assert {m.topic for m in r.messages(regex="fluoro")} == set(), "regex is a full match, as rosbag2"
    t_lo, t_hi = order[4][1], order[10][1]
    win = list(r.messages(start_ns=t_lo, end_ns=t_hi))
    assert [(m.topic, m.log_time_ns) for m in win] == order[4:10]
    assert r.topics["/fluoro/image"].count == 10
    with pytest.raises(ValueError, match="regex"):
        TopicFilter(regex="(")


def test_zstd_and_split_by_size_and_duration(tmp_path):
    z = tmp_path / "z.mcap"
    with _writer(z, zstd=True) as w:
        order = _fill(w)
    with open(z, "rb") as f:
        assert {ci.compression for ci in make_reader(f).get_summary().chunk_indexes} == {"zstd"}
    assert [(m.topic, m.log_time_ns) for m in BagReader(z)] == order

    out = tmp_path / "split" / "s.mcap"
    w = _writer(out, split_duration_s=0.06, chunk_size_bytes=4096)
    order = _fill(w)
    res = w.close()
    files = [Path(p) for p in res["files"]]
    assert len(files) >= 3 and files[0].name == "s_0.mcap" and not out.exists()
    for p in files:  # each file complete and self-describing
        with AnyReader([p], default_typestore=TS) as ar:
            assert ar.duration <= 0.06e9 + 1
    assert len(files) > 10, "enough files to check the natural order s_2 < s_10"
    assert [(m.topic, m.log_time_ns) for m in BagReader(files)] == order
    assert [(m.topic, m.log_time_ns) for m in BagReader(out.parent)] == order

    w = _writer(tmp_path / "sz.mcap", split_size_mb=0.001)
    _fill(w)
    res = w.close()
    assert len(res["files"]) > 3
    counts = [sum(1 for _ in BagReader(p)) for p in res["files"]]
    assert sum(counts) == 40 and min(counts) >= 1


def test_writer_errors(tmp_path):
    with pytest.raises(ValueError, match=r"\.mcap"):
        BagWriter(tmp_path / "x.bag")
    with pytest.raises(ValueError, match="split_size_mb"):
        WriterConfig(split_size_mb=-1)
    w = _writer(tmp_path / "e.mcap")
    with pytest.raises(KeyError, match="/nope"):
        w.write("/nope", b"", 0)
    w.close()
    with pytest.raises(RuntimeError, match="closed"):
        w.write("/fluoro/image", _image(0), 0)
    empty = BagWriter(tmp_path / "empty.mcap")
    assert empty.close()["messages"] == 0
    assert bag_info(tmp_path / "empty.mcap").message_count == 0


# -- crash safety --------------------------------------------------------------------------------
def _truncated(tmp_path: Path, cut_back: int) -> tuple[Path, list[tuple[str, int]], int]:
    full = tmp_path / "full.mcap"
    w = _writer(full, chunk_size_bytes=2048)
    order = _fill(w, 30)
    w.close()
    data = full.read_bytes()
    with open(full, "rb") as f:
        s = make_reader(f).get_summary()
    chunks = sorted(s.chunk_indexes, key=lambda c: c.chunk_start_offset)
    # cut inside the data section, in the middle of a chunk
    target = chunks[len(chunks) // 2]
    cut = target.chunk_start_offset + cut_back
    bad = tmp_path / "cut.mcap"
    bad.write_bytes(data[:cut])
    complete_msgs = sum(
        1 for ci in chunks if ci.chunk_start_offset + ci.chunk_length <= cut for _ in range(1)
    )
    return bad, order, complete_msgs


def test_truncated_file_tolerant_read_and_recover(tmp_path):
    bad, order, n_chunks = _truncated(tmp_path, 100)
    with pytest.raises(BagError, match="recover"):
        BagReader(bad)
    r = BagReader(bad, tolerant=True)
    got = [(m.topic, m.log_time_ns) for m in r]
    assert 0 < len(got) < len(order)
    assert got == order[: len(got)], "a prefix, in order, nothing invented"
    rep = r.reports[bad]
    assert rep.chunks_ok == n_chunks and rep.truncated_at is not None and not rep.complete

    info = bag_info(bad)
    assert not info.complete and info.message_count == len(got)
    assert "INCOMPLETE" in format_info(info)

    fixed = tmp_path / "fixed.mcap"
    res = recover(bad, fixed)
    assert res["messages"] == len(got) and not res["complete"] and res["chunks_ok"] == n_chunks
    with AnyReader([fixed], default_typestore=TS) as ar:
        assert [(c.topic, t) for c, t, _ in ar.messages()] == got
        assert all(c.ext.offered_qos_profiles for c in ar.connections), "QoS metadata carried over"
    assert [m.data for m in BagReader(fixed)] == [m.data for m in BagReader(bad, tolerant=True)]
    with pytest.raises(ValueError, match="differ"):
        recover(fixed, fixed)


def test_corrupt_chunk_is_skipped(tmp_path):
    full = tmp_path / "c.mcap"
    w = _writer(full, chunk_size_bytes=2048)
    order = _fill(w, 30)
    w.close()
    with open(full, "rb") as f:
        chunks = sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    data = bytearray(full.read_bytes())
    victim = chunks[2]
    pos = victim.chunk_start_offset + victim.chunk_length - 50
    data[pos] ^= 0xFF  # flip a payload byte: the CRC no longer matches
    bad = tmp_path / "flip.mcap"
    bad.write_bytes(bytes(data[: chunks[-1].chunk_start_offset + chunks[-1].chunk_length]))
    r = BagReader(bad, tolerant=True)
    got = [(m.topic, m.log_time_ns) for m in r]
    rep = r.reports[bad]
    assert rep.chunks_bad == 1 and rep.chunks_ok == len(chunks) - 1
    assert set(got) < set(order) and got == sorted(got, key=lambda x: x[1])


def test_info_text(tmp_path):
    path = tmp_path / "i.mcap"
    with _writer(path) as w:
        _fill(w, 15)
    info = bag_info(path)
    assert info.complete and info.message_count == 30
    assert {t.topic: t.count for t in info.topics} == {"/fluoro/exposure": 15, "/fluoro/image": 15}
    assert info.duration_s == pytest.approx(14 * 0.066666667 + 1e-5, abs=1e-6)
    text = format_info(info)
    assert "sensor_msgs/msg/Image" in text and "Count: 15" in text and "Duration:" in text
    assert info.as_dict()["topics"][0]["serialization_format"] == "cdr"
    with pytest.raises(FileNotFoundError):
        bag_info(tmp_path / "missing.mcap")
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file at all, no magic here " * 4)
    with pytest.raises(BagError, match="magic"):
        bag_info(tmp_path / "junk.mcap")
