"""MCAP recorder with real rclpy + Fast DDS: read back by rosbags and mcap_ros2; SIGINT/SIGTERM/SIGKILL.

Each test process uses its own ROS_DOMAIN_ID (from the pid) and localhost-only discovery, so parallel
runs do not hear each other.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest
import rclpy
import yaml
from _ros import spin_until
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rclpy.duration import Duration
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore
from sensor_msgs.msg import CameraInfo, Image, TimeReference
from std_msgs.msg import String

import fluo_common.ros  # noqa: F401  (AMENT_PREFIX_PATH)
from fluo_common.ros.qos import qos_for
from fluo_mocap_bringup.bag.reader import BagReader, recover
from fluo_mocap_bringup.ros.recorder import RecorderNode, default_topics, import_message_type

pytestmark = pytest.mark.ros
TS = get_typestore(Stores.ROS2_JAZZY)


def _image(i: int) -> Image:
    m = Image()
    m.header.stamp.sec, m.header.stamp.nanosec = 100 + i, 1000 * i
    m.header.frame_id = f"xray_detector#{i}"
    m.height, m.width, m.encoding, m.step = 4, 3, "mono16", 6
    m.data = bytes(range(i % 200, i % 200 + 24))
    return m



def _wait_matched(executor, pubs, timeout_s=10.0) -> None:
    assert spin_until(executor, lambda: all(p.get_subscription_count() > 0 for p in pubs), timeout_s), \
        "recorder subscriptions did not match"


def test_record_in_process_read_back_by_rosbags_and_mcap_ros2(ctx, tmp_path):
    out = tmp_path / "rec.mcap"
    rec = RecorderNode(
        context=ctx,
        parameter_overrides=[
            Parameter("output", value=str(out)),
            Parameter("topics", Parameter.Type.STRING_ARRAY,
                      ["/fluoro/image", "/fluoro/exposure", "/fluoro/camera_info", "/extra/chatter"]),
        ],
    )
    src = rclpy.create_node("source", context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(rec)
    ex.add_node(src)
    try:
        # latched camera_info published before the recorder matched: transient-local brings it
        p_info = src.create_publisher(CameraInfo, "/fluoro/camera_info", qos_for("/fluoro/camera_info"))
        info = CameraInfo()
        info.width, info.height, info.header.frame_id = 640, 480, "cam"
        p_info.publish(info)
        p_img = src.create_publisher(Image, "/fluoro/image", qos_for("/fluoro/image"))
        p_exp = src.create_publisher(TimeReference, "/fluoro/exposure", qos_for("/fluoro/exposure"))
        p_str = src.create_publisher(String, "/extra/chatter", 10)  # not in the contract: discovered
        _wait_matched(ex, [p_img, p_exp, p_info])
        assert spin_until(ex, lambda: "/extra/chatter" in rec.summary()["subscribed"], 10.0)
        _wait_matched(ex, [p_str])
        n = 30
        for i in range(n):
            p_img.publish(_image(i))
            t = TimeReference()
            t.header.stamp.sec, t.header.frame_id, t.source = 200 + i, "mocap", f"pulse{i}"
            p_exp.publish(t)
            p_str.publish(String(data=f"hello {i}"))
            ex.spin_once(timeout_sec=0.005)
        assert spin_until(ex, lambda: sum(rec.summary()["received"].values()) >= 3 * n + 1, 10.0)
        summary = rec.close()
    finally:
        ex.remove_node(rec)
        ex.remove_node(src)
        rec.destroy_node()
        src.destroy_node()
    assert summary["closed"] and summary["dropped_total"] == 0
    assert summary["topics"] == {"/fluoro/image": n, "/fluoro/exposure": n, "/fluoro/camera_info": 1,
                                 "/extra/chatter": n}
    assert summary["files"] == [str(out)] and summary["bytes"] == out.stat().st_size

    # rosbags (independent parser + CDR decoder): stamps and order intact
    with AnyReader([out], default_typestore=TS) as ar:
        conns = {c.topic: c for c in ar.connections}
        assert conns["/fluoro/image"].msgtype == "sensor_msgs/msg/Image"
        assert conns["/fluoro/camera_info"].ext.offered_qos_profiles[0].durability.name == "TRANSIENT_LOCAL"
        frames, stamps, log_times = [], [], []
        for c, ts, raw in ar.messages(connections=[conns["/fluoro/image"]]):
            m = ar.deserialize(raw, c.msgtype)
            frames.append(m.header.frame_id)
            stamps.append((m.header.stamp.sec, m.header.stamp.nanosec))
            log_times.append(ts)
        chatter = [ar.deserialize(raw, c.msgtype).data
                   for c, _, raw in ar.messages(connections=[conns["/extra/chatter"]])]
    assert frames == [f"xray_detector#{i}" for i in range(n)]
    assert stamps == [(100 + i, 1000 * i) for i in range(n)]
    assert log_times == sorted(log_times)
    assert chatter == [f"hello {i}" for i in range(n)]

    # mcap_ros2 decodes from the schema text we wrote; metadata as rosbag2 writes it
    with open(out, "rb") as f:
        r = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
        assert r.get_header().profile == "ros2"
        s = r.get_summary()
        for ch in s.channels.values():
            assert ch.metadata["topic_type_hash"].startswith("RIHS01_")
            assert yaml.safe_load(ch.metadata["offered_qos_profiles"])
        imgs = [(m.publish_time, m.log_time, d) for _, c, m, d in r.iter_decoded_messages(topics=["/fluoro/image"])]
    assert [d.header.frame_id for _, _, d in imgs] == frames
    assert bytes(imgs[5][2].data) == bytes(_image(5).data)
    assert all(0 < pub <= log for pub, log, _ in imgs), "publish_time = send time <= log_time = receive time"


def test_unknown_type_skipped_others_keep_flowing(ctx, tmp_path):
    with pytest.raises(ImportError, match="no_such_msgs/msg/Thing"):
        import_message_type("no_such_msgs/msg/Thing")
    out = tmp_path / "u.mcap"
    rec = RecorderNode(context=ctx, parameter_overrides=[
        Parameter("output", value=str(out)),
        Parameter("topics", Parameter.Type.STRING_ARRAY, ["/fluoro/exposure"])])
    src = rclpy.create_node("source2", context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(rec)
    ex.add_node(src)
    try:
        rec._subscribe("/weird", "no_such_msgs/msg/Thing", None)  # as discovery would for such a topic
        pub = src.create_publisher(TimeReference, "/fluoro/exposure", qos_for("/fluoro/exposure"))
        _wait_matched(ex, [pub])
        for i in range(5):
            pub.publish(TimeReference(source=str(i)))
        assert spin_until(ex, lambda: rec.summary()["received"].get("/fluoro/exposure", 0) == 5, 10.0)
        summary = rec.close()
    finally:
        ex.remove_node(rec)
        ex.remove_node(src)
        rec.destroy_node()
        src.destroy_node()
    assert "no_such_msgs/msg/Thing" in summary["skipped_topics"]["/weird"]
    assert summary["topics"] == {"/fluoro/exposure": 5}
    assert "/clock" not in default_topics() and "/fluoro/image" in default_topics()


# -- the recorder in its own process: signals ----------------------------------------------------
def _start_recorder(out, topics: list[str]) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "fluo_mocap_bringup.nodes.recorder_node", "--ros-args",
           "-p", f"output:={out}", "-p", "topics:=[" + ",".join(f"'{t}'" for t in topics) + "]"]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=dict(os.environ))


def _publish_frames(ctx, n: int, period_s: float, *, after=None) -> list[int]:
    """Publish ``n`` small images (index in frame_id) once a recorder subscribes; returns indices sent."""
    node = rclpy.create_node("frames", context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    sent = []
    try:
        # a writer history deep enough to hold every frame until the recorder acknowledges it: a sample
        # sent while the reader side is still matching is repaired from the history, never overwritten
        qos = qos_for("/fluoro/image")
        qos.depth = max(qos.depth, n) if n < 1000 else 1000
        pub = node.create_publisher(Image, "/fluoro/image", qos)
        _wait_matched(ex, [pub], 30.0)
        time.sleep(0.3)  # discovery both ways (the subscriber side matches a little later)
        for i in range(n):
            pub.publish(_image(i))
            sent.append(i)
            ex.spin_once(timeout_sec=period_s)
            if after is not None and after(i):
                break
        # reliable QoS: wait until the recorder's reader has every sample (a loaded machine lags)
        pub.wait_for_all_acked(Duration(seconds=15))
    finally:
        ex.remove_node(node)
        node.destroy_node()
    return sent


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_sigint_sigterm_give_complete_file(ctx, tmp_path, sig):
    out = tmp_path / "clean.mcap"
    proc = _start_recorder(out, ["/fluoro/image"])
    try:
        sent = _publish_frames(ctx, 40, 0.01)
        time.sleep(1.5)  # let the recorder's executor take what its reader holds
        proc.send_signal(sig)
        log, _ = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, log.decode(errors="replace")
    reader = BagReader(out)  # strict: raises if the summary is missing
    assert all(reader.complete.values())
    frames = [m for m in reader.messages()]
    with open(out, "rb") as f:
        stats = make_reader(f).get_summary().statistics
    assert stats.message_count == len(frames) == len(sent)
    with AnyReader([out], default_typestore=TS) as ar:
        ids = [ar.deserialize(raw, c.msgtype).header.frame_id for c, _, raw in ar.messages()]
    assert ids == [f"xray_detector#{i}" for i in sent]


def test_sigkill_complete_chunks_come_back(ctx, tmp_path):
    out = tmp_path / "killed.mcap"
    proc = _start_recorder(out, ["/fluoro/image"])
    t_first: list[float] = []

    def enough(i):
        if i == 0:
            t_first.append(time.monotonic())
        return time.monotonic() - t_first[0] > 3.0  # > flush interval (1 s): chunks were written

    try:
        sent = _publish_frames(ctx, 10_000, 0.02, after=enough)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert len(sent) > 50
    with pytest.raises(ValueError, match="recover"):
        BagReader(out)
    got = [m for m in BagReader(out, tolerant=True)]
    assert len(got) >= 20, "at least the chunks older than the flush interval"
    fixed = tmp_path / "fixed.mcap"
    res = recover(out, fixed)
    assert res["messages"] == len(got) and not res["complete"]
    with AnyReader([fixed], default_typestore=TS) as ar:
        ids = [int(ar.deserialize(raw, c.msgtype).header.frame_id.split("#")[1]) for c, _, raw in ar.messages()]
    assert ids == list(range(ids[0], ids[0] + len(ids))), "a gap-free run of frames, in order"
    assert ids[0] == 0
