"""Bag player and ``fluo bag`` with real rclpy + Fast DDS: re-recording a played bag gives the same
messages; filters, rate, pause / step services, /clock; a bag with an unknown type plays its other
topics; ``fluo bag info|recover|record|play`` from the command line.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import pytest
import rclpy
from _ros import spin_until
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.serialization import deserialize_message, serialize_message
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import Image, TimeReference
from std_msgs.msg import String
from std_srvs.srv import Trigger

import fluo_common.ros  # noqa: F401  (AMENT_PREFIX_PATH)
from fluo_common.ros.qos import qos_for
from fluo_mocap_bringup.bag.playback import PlaybackClock
from fluo_mocap_bringup.bag.reader import BagReader
from fluo_mocap_bringup.bag.schema import msg_definition, share_dirs_from_env
from fluo_mocap_bringup.bag.writer import BagWriter, WriterConfig
from fluo_mocap_bringup.ros.bag_cli import main as bag_main
from fluo_mocap_bringup.ros.player import PlayerNode
from fluo_mocap_bringup.ros.recorder import RecorderNode

pytestmark = pytest.mark.ros
DIRS = share_dirs_from_env()
N = 20
PERIOD_NS = 50_000_000  # 20 Hz in the bag


def _image(i: int) -> Image:
    m = Image()
    m.header.stamp.sec, m.header.frame_id = 50 + i, f"xray_detector#{i}"
    m.height, m.width, m.encoding, m.step = 2, 2, "mono16", 4
    m.data = bytes([i % 256] * 8)
    return m


@pytest.fixture
def bag(tmp_path):
    """A bag with two contract topics, one other topic and one whose type is not installed."""
    path = tmp_path / "in.mcap"
    w = BagWriter(path, WriterConfig(chunk_size_bytes=2048))  # several chunks
    for topic, t in [("/fluoro/image", "sensor_msgs/msg/Image"), ("/fluoro/exposure", "sensor_msgs/msg/TimeReference"),
                     ("/extra/chatter", "std_msgs/msg/String")]:
        w.add_topic(topic, t, msg_definition(t, DIRS))
    w.add_topic("/alien", "alien_msgs/msg/Thing", "float64 x\n")
    t0 = 1_700_000_000_000_000_000
    for i in range(N):
        t = t0 + i * PERIOD_NS
        w.write("/fluoro/exposure", serialize_message(TimeReference(source=f"p{i}")), t)
        w.write("/alien", b"\x00\x01\x00\x00" + bytes(8), t + 1000)
        w.write("/fluoro/image", serialize_message(_image(i)), t + 2000)
        w.write("/extra/chatter", serialize_message(String(data=f"s{i}")), t + 3000)
    w.close()
    return path



class _Sink:
    def __init__(self, ctx, topics):
        self.node = rclpy.create_node("sink", context=ctx)
        self.got: dict[str, list] = {t: [] for t in topics}
        self.times: dict[str, list] = {t: [] for t in topics}
        types = {"/fluoro/image": Image, "/fluoro/exposure": TimeReference, "/extra/chatter": String, "/clock": Clock}
        for t in topics:
            qos = qos_for(t) if t != "/extra/chatter" else 10
            self.node.create_subscription(types[t], t, lambda m, t=t: self._on(t, m), qos)

    def _on(self, t, m):
        self.got[t].append(m)
        self.times[t].append(time.monotonic())


def _player(ctx, bag, **params):
    overrides = [Parameter("bag", value=str(bag)), Parameter("wait_for_subscribers_s", value=10.0)]
    for k, v in params.items():
        overrides.append(Parameter(k, Parameter.Type.STRING_ARRAY, v) if isinstance(v, list) else Parameter(k, value=v))
    return PlayerNode(context=ctx, parameter_overrides=overrides)


def test_playback_clock_pause_resume_step():
    now = [0]
    c = PlaybackClock(2.0, now_ns=lambda: now[0])
    c.anchor(1000)
    assert c.due_in_ns(1000) == 0 and c.due_in_ns(3000) == 1000
    now[0] = 500
    assert c.bag_now_ns() == 2000
    assert c.pause() and not c.pause()
    now[0] = 10_000
    assert c.bag_now_ns() == 2000 and c.due_in_ns(2500) > 1e15
    c.step_to(2600)
    assert c.resume() and c.bag_now_ns() == 2600 and c.due_in_ns(3600) == 500
    with pytest.raises(ValueError, match="rate"):
        PlaybackClock(0.0)


def test_play_filters_rate_and_unknown_type(ctx, bag):
    sink = _Sink(ctx, ["/fluoro/image", "/fluoro/exposure", "/extra/chatter"])
    player = _player(ctx, bag, rate=2.0, exclude="/fluoro/exposure")
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(sink.node)
    ex.add_node(player)
    try:
        assert spin_until(ex, player.done.is_set, 20.0)
        assert spin_until(ex, lambda: len(sink.got["/extra/chatter"]) == N, 5.0)
        s = player.close()
    finally:
        ex.remove_node(player)
        ex.remove_node(sink.node)
        player.destroy_node()
        sink.node.destroy_node()
    assert "alien_msgs/msg/Thing" in s["skipped_topics"]["/alien"]
    assert s["topics"] == {"/fluoro/image": N, "/extra/chatter": N}
    assert sink.got["/fluoro/exposure"] == []
    assert [m.header.frame_id for m in sink.got["/fluoro/image"]] == [f"xray_detector#{i}" for i in range(N)]
    span = sink.times["/fluoro/image"][-1] - sink.times["/fluoro/image"][0]
    expected = (N - 1) * PERIOD_NS / 1e9 / 2.0
    assert expected * 0.8 < span < expected * 1.6, (span, expected)


def test_offset_duration_topics_and_clock(ctx, bag):
    sink = _Sink(ctx, ["/fluoro/image", "/clock"])
    player = _player(ctx, bag, rate=4.0, topics=["/fluoro/image"], start_offset_s=0.25, duration_s=0.5,
                     clock=True, clock_hz=100.0)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(sink.node)
    ex.add_node(player)
    try:
        assert spin_until(ex, player.done.is_set, 20.0)
        spin_until(ex, lambda: False, 0.2)
        s = player.close()
    finally:
        ex.remove_node(player)
        ex.remove_node(sink.node)
        player.destroy_node()
        sink.node.destroy_node()
    # bag time 0.25 s .. 0.75 s: frames 5..14 (image i is at i * 50 ms + 2 us)
    assert [m.header.frame_id for m in sink.got["/fluoro/image"]] == [f"xray_detector#{i}" for i in range(5, 15)]
    assert s["topics"] == {"/fluoro/image": 10}
    clocks = [c.clock.sec * 10**9 + c.clock.nanosec for c in sink.got["/clock"]]
    t0 = 1_700_000_000_000_000_000
    assert clocks and all(t0 + 240_000_000 <= c <= t0 + 800_000_000 for c in clocks)
    assert clocks == sorted(clocks)


def test_pause_step_resume_services(ctx, bag):
    sink = _Sink(ctx, ["/fluoro/exposure"])
    player = _player(ctx, bag, topics=["/fluoro/exposure"], start_paused=True)
    client_node = rclpy.create_node("client", context=ctx)
    clients = {n: client_node.create_client(Trigger, f"/player/{n}") for n in ("play_next", "resume", "pause")}
    ex = SingleThreadedExecutor(context=ctx)
    for n in (sink.node, player, client_node):
        ex.add_node(n)

    def call(name):
        fut = clients[name].call_async(Trigger.Request())
        assert spin_until(ex, fut.done, 5.0)
        return fut.result()

    try:
        assert all(c.wait_for_service(timeout_sec=5.0) for c in clients.values())
        spin_until(ex, lambda: player._started, 10.0)
        spin_until(ex, lambda: False, 0.5)
        assert sink.got["/fluoro/exposure"] == [], "paused at start"
        for _ in range(3):
            r = call("play_next")
            assert r.success and r.message == "/fluoro/exposure"
        assert spin_until(ex, lambda: len(sink.got["/fluoro/exposure"]) == 3, 5.0)
        spin_until(ex, lambda: False, 0.3)
        assert len(sink.got["/fluoro/exposure"]) == 3, "still paused after stepping"
        assert call("resume").success
        assert spin_until(ex, player.done.is_set, 10.0)
        assert spin_until(ex, lambda: len(sink.got["/fluoro/exposure"]) == N, 5.0)
        assert not call("play_next").success  # not paused any more
    finally:
        for n in (sink.node, player, client_node):
            ex.remove_node(n)
            n.destroy_node()
    assert [m.source for m in sink.got["/fluoro/exposure"]] == [f"p{i}" for i in range(N)]


def test_fluo_bag_play_re_recorded_gives_same_messages(ctx, bag, tmp_path):
    """`fluo bag play` in its own process; RecorderNode here records what it publishes."""
    out = tmp_path / "again.mcap"
    rec = RecorderNode(context=ctx, parameter_overrides=[
        Parameter("output", value=str(out)),
        Parameter("topics", Parameter.Type.STRING_ARRAY, ["/fluoro/image", "/fluoro/exposure", "/extra/chatter"])])
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(rec)
    proc = subprocess.Popen(
        [sys.executable, "-m", "fluo_mocap_bringup.cli", "bag", "play", str(bag), "--rate", "4",
         "--wait-for-subscribers", "15"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=dict(os.environ))
    try:
        assert spin_until(ex, lambda: proc.poll() is not None, 60.0), "player did not finish"
        assert spin_until(ex, lambda: sum(rec.summary()["received"].values()) >= 3 * N, 5.0)
        rec.close()
    finally:
        if proc.poll() is None:
            proc.kill()
        ex.remove_node(rec)
        rec.destroy_node()
    stdout, stderr = proc.communicate()
    assert proc.returncode == 0, stderr.decode(errors="replace")
    played = json.loads(stdout)
    assert "/alien" in played["skipped_topics"] and played["messages"] == 3 * N
    assert b"alien_msgs/msg/Thing" in stderr, "the unknown type is named in a warning"

    types = {"/fluoro/image": Image, "/fluoro/exposure": TimeReference, "/extra/chatter": String}

    def by_topic(path):
        # compare messages, not bytes: Fast DDS pads the CDR payload it delivers to 4 bytes
        out: dict[str, list] = {}
        for m in BagReader(path).messages(exclude="/alien"):
            out.setdefault(m.topic, []).append(deserialize_message(m.data, types[m.topic]))
        return out

    assert by_topic(out) == by_topic(bag)


def test_cli_info_recover_record(ctx, bag, tmp_path, capsys):
    assert bag_main(["info", str(bag)]) == 0
    text = capsys.readouterr().out
    assert "alien_msgs/msg/Thing" in text and f"Count: {N}" in text and "Duration:" in text
    assert bag_main(["info", str(bag), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["message_count"] == 4 * N and info["complete"]

    cut = tmp_path / "cut.mcap"
    cut.write_bytes(bag.read_bytes()[: bag.stat().st_size // 2])
    assert bag_main(["recover", str(cut), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert not res["complete"] and res["output"].endswith("cut.recovered.mcap")
    assert 0 < res["messages"] < 4 * N and res["chunks_ok"] > 0
    assert BagReader(res["output"]).topics

    out = tmp_path / "rec.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-m", "fluo_mocap_bringup.cli", "bag", "record", "-o", str(out), "/fluoro/exposure",
         "--max-duration", "4", "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=dict(os.environ))
    node = rclpy.create_node("pub", context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    try:
        pub = node.create_publisher(TimeReference, "/fluoro/exposure", qos_for("/fluoro/exposure"))
        assert spin_until(ex, lambda: pub.get_subscription_count() > 0, 20.0)
        time.sleep(0.3)
        for i in range(10):
            pub.publish(TimeReference(source=str(i)))
            ex.spin_once(timeout_sec=0.01)
        stdout, stderr = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
        ex.remove_node(node)
        node.destroy_node()
    assert proc.returncode == 0, stderr.decode(errors="replace")
    assert json.loads(stdout)["topics"] == {"/fluoro/exposure": 10}
    assert BagReader(out).topics["/fluoro/exposure"].count == 10

    # errors: one line from the dispatcher, exit code 2
    r = subprocess.run([sys.executable, "-m", "fluo_mocap_bringup.cli", "bag", "info", str(tmp_path / "nope.mcap")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "nope.mcap" in r.stderr
