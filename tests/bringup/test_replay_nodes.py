"""Replay nodes: the schedule core, each node alone in its own process, bad inputs."""

from __future__ import annotations

import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from _graph_helpers import domain_id, phantom, run, truth_pairs

from fluo_mocap_bringup.replay import FluoroSchedule, Pacer, due_until, image_schedule_ns

GRAPH = "mocap_replay,fluoro_replay,sync"


# ---------------------------------------------------------------- core, no ROS
def test_image_schedule_anchors_on_the_first_pulse():
    t_f = np.array([5_000, 71_667, 205_000])
    np.testing.assert_array_equal(image_schedule_ns(t_f, 1_000_000, latency_ns=10), [1_000_010, 1_066_677,
                                                                                   1_200_010])
    s = FluoroSchedule.build([], t_f, fallback_anchor_ns=7)
    assert s.image_send_ns[0] == 7 and s.end_ns == 7 + 200_000


def test_due_until_and_pacer():
    t = np.array([10, 20, 30])
    assert due_until(t, 0, 5) == 0 and due_until(t, 0, 20) == 2 and due_until(t, 3, 0) == 3
    p = Pacer(1_000, rate=2.0)
    p.start(wall_s=100.0)
    assert p.now_ns(100.5) == 1_000 + 1_000_000_000
    assert p.wall_at(1_000 + 2_000_000_000) == pytest.approx(101.0)
    with pytest.raises(ValueError, match="rate"):
        Pacer(0, rate=0)


# ---------------------------------------------------------------- serialised fast paths (reference: rclpy)
def _random_markers(rng, n):
    labels = [f"{'LR'[i % 2]}{'ABCDEFGHIJ'[: 1 + i % 7]}{i}" for i in range(n)]
    return {lb: (rng.normal(size=3) * 800.0 if rng.random() > 0.2 else np.array([np.nan, 1.0, 2.0]))
            for lb in labels}


def test_markers_to_cdr_is_the_message_rclpy_would_send():
    from rclpy.serialization import deserialize_message, serialize_message
    from visualization_msgs.msg import MarkerArray

    from fluo_common.ros.messages import markers_to_cdr, markers_to_msg

    rng = np.random.default_rng(7)
    for k in range(40):
        mk = _random_markers(rng, int(rng.integers(0, 45)))
        stamp, index = int(rng.integers(0, 10**12)), (None if k % 3 == 0 else int(rng.integers(0, 10**6)))
        ours = deserialize_message(markers_to_cdr(mk, stamp, index=index), MarkerArray)
        # float32 colours: compare with rclpy's own round trip of the reference message
        ref = deserialize_message(serialize_message(markers_to_msg(mk, stamp, index=index)), MarkerArray)
        assert ours == ref, k


def test_marker_cdr_layouts_are_reused_only_where_they_fit():
    """A stream repeats its layout: the encoder's template and the decoder's kept layout serve every
    frame; a message of the same length laid out otherwise (other labels, a DELETE) is parsed in full."""
    from rclpy.serialization import deserialize_message, serialize_message
    from visualization_msgs.msg import Marker, MarkerArray

    import fluo_common.ros.messages as messages
    from fluo_common.ros.messages import markers_from_cdr, markers_to_cdr, markers_to_msg, msg_to_markers

    def same(a, b):
        return a[1:] == b[1:] and list(a[0]) == list(b[0]) and all(np.array_equal(a[0][k], b[0][k]) for k in a[0])

    rng = np.random.default_rng(9)
    labels = ["LASI", "RASI", "LTHI", "LKNE", "LTHAD"]
    before = messages._encoder_layout.cache_info().hits
    for k in range(30):
        mk = {lb: rng.normal(size=3) * 500 for lb in labels}
        if k % 10 == 3:
            mk["LKNE"] = np.array([np.nan, 0.0, 0.0])  # occluded: another template
        stamp, index = 10**9 + k * 10**7, 100 + k  # index: the same number of digits
        data = markers_to_cdr(mk, stamp, index=index)
        ref = markers_to_msg(mk, stamp, index=index)
        assert deserialize_message(data, MarkerArray) == deserialize_message(serialize_message(ref), MarkerArray)
        assert same(markers_from_cdr(data), msg_to_markers(ref)), k
    assert messages._encoder_layout.cache_info().hits - before >= 25
    # same length, other labels (one letter changed) and a DELETE in place of an ADD
    mk = {lb: rng.normal(size=3) * 500 for lb in labels}
    base = markers_to_cdr(mk, 10**9, index=100)
    other = markers_to_cdr({lb.replace("A", "Z"): v for lb, v in mk.items()}, 10**9, index=100)
    assert len(other) == len(base)
    assert list(markers_from_cdr(base)[0]) == labels
    assert len(base) in messages._DECODER_LAYOUTS  # kept for this length
    assert list(markers_from_cdr(other)[0]) == [lb.replace("A", "Z") for lb in labels]
    msg = markers_to_msg(mk, 10**9, index=100)
    msg.markers[2].action = Marker.DELETE
    got = markers_from_cdr(serialize_message(msg))
    assert same(got, msg_to_markers(msg)) and "LTHI" not in got[0]


def test_markers_from_cdr_matches_msg_to_markers_on_any_marker_array():
    from geometry_msgs.msg import Point
    from rclpy.serialization import serialize_message
    from visualization_msgs.msg import Marker, MarkerArray, UVCoordinate

    from fluo_common.ros.messages import markers_from_cdr, markers_to_cdr, markers_to_msg, msg_to_markers

    def same(a, b):
        return a[1:] == b[1:] and list(a[0]) == list(b[0]) and all(np.array_equal(a[0][k], b[0][k]) for k in a[0])

    rng = np.random.default_rng(8)
    for k in range(20):
        mk = _random_markers(rng, int(rng.integers(0, 40)))
        msg = markers_to_msg(mk, 5_000_000_123 + k, index=k)
        ref = msg_to_markers(msg)
        assert same(markers_from_cdr(serialize_message(msg)), ref)  # rclpy's bytes (padding not zeroed)
        assert same(markers_from_cdr(markers_to_cdr(mk, 5_000_000_123 + k, index=k)), ref)
    # every variable-length field filled, a DELETE among the ADDs, a non-ASCII label
    a = Marker(ns="a", text="hello", points=[Point(x=1.0), Point(y=2.0)])
    a.pose.position.x = 0.5
    a.header.frame_id = "mocap#3"
    b = Marker(ns="bé", action=Marker.DELETE)
    c = Marker(ns="c", uv_coordinates=[UVCoordinate(u=1.0)], mesh_resource="package://x")
    c.mesh_file.data = [1, 2, 3]
    c.texture.data = [7] * 5
    c.texture.format = "png"
    c.pose.position.z = 2.0
    c.header.stamp.sec = 3
    odd = MarkerArray(markers=[a, b, c])
    assert same(markers_from_cdr(serialize_message(odd)), msg_to_markers(odd))
    assert markers_from_cdr(serialize_message(MarkerArray())) == ({}, None, None)
    twice = MarkerArray(markers=[Marker(ns="x"), Marker(ns="x")])
    with pytest.raises(ValueError, match="twice"):
        markers_from_cdr(serialize_message(twice))
    with pytest.raises(ValueError, match="malformed"):
        markers_from_cdr(serialize_message(odd)[:60])


def test_image_cdr_round_trip_and_restamp():
    from rclpy.serialization import deserialize_message, serialize_message
    from sensor_msgs.msg import Image

    from fluo_common.ros.messages import image_cdr_header, image_cdr_restamp, image_to_cdr, image_to_msg, msg_to_image

    rng = np.random.default_rng(9)
    for shape, dt in (((5, 7), np.uint16), ((3, 4), np.uint8), ((2, 1), np.uint8), ((64, 48), np.uint16)):
        a = rng.integers(0, 4000, size=shape).astype(dt)
        for frame, index in (("xray_detector", 3), ("x", None), ("abcdefg", 123456)):
            data = image_to_cdr(a, 123_456_789_012, frame=frame, index=index)
            ref = image_to_msg(a, 123_456_789_012, frame=frame, index=index)
            assert deserialize_message(data, Image) == ref
            assert image_cdr_header(data)[:2] == (123_456_789_012, ref.header.frame_id)
            for src in (data, serialize_message(ref)):
                # bytes: filled by memmove without the GIL; anything else: joined; the same message
                fast = image_cdr_restamp(src, 99, "xray_detector#77")
                assert type(fast) is bytes and fast == image_cdr_restamp(memoryview(src), 99, "xray_detector#77")
                out = deserialize_message(fast, Image)
                assert out.header.frame_id == "xray_detector#77" and out.header.stamp.nanosec == 99
                assert (out.encoding, out.height, out.width, out.step) == (ref.encoding, ref.height, ref.width,
                                                                          ref.step)
                np.testing.assert_array_equal(msg_to_image(out)[0], a)
    with pytest.raises(ValueError):
        image_cdr_header(b"\x00\x00\x00\x00" + bytes(20))  # big-endian / not ours


def test_runner_fast_settings_and_dds_profile(tmp_path, monkeypatch):
    from fluo_mocap_bringup.ros import runner

    for v in ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE"):
        monkeypatch.delenv(v, raising=False)
    env = runner.dds_env(tmp_path)
    xml = (tmp_path / "fastdds_profile.xml").read_text()
    assert env == {"FASTRTPS_DEFAULT_PROFILES_FILE": str(tmp_path / "fastdds_profile.xml")}
    assert "<segment_size>67108864</segment_size>" in xml and "heartbeatPeriod" in xml
    monkeypatch.setenv("FASTRTPS_DEFAULT_PROFILES_FILE", "/elsewhere.xml")
    assert runner.dds_env(tmp_path) == {}  # the user's profile wins
    assert runner.malloc_env()["MALLOC_MMAP_THRESHOLD_"] == str(32 << 20)
    from fluo_common.plugins import roles as discovered_roles
    from fluo_mocap_bringup.ros.runner.params import node_params

    config = runner.RunConfig.from_args(runner.build_parser().parse_args(["S", "--fast"]))
    registry = discovered_roles()
    roles = {r: registry[r].spec for r in ("mocap_replay", "fluoro_replay", "sync", "segmentation")}
    p = node_params("mocap_replay", roles, config, processes=False, tmp=None)
    assert p["window_frames"] == runner.FAST_WINDOW_FRAMES and p["clock_every"] == runner.FAST_CLOCK_EVERY
    assert p["use_sim_time"] is False and p["pace_by"] == "fluoro_replay,sync"
    assert p["min_subscribers"] == 2  # the runner's counter and the sync
    assert node_params("sync", roles, config, processes=False, tmp=None)["use_sim_time"] is True
    assert node_params("segmentation", roles, config, processes=False, tmp=None)["queue_size"] >= 25
    assert config.not_monitored == {"/fluoro/image", "/sync/image"}
    real_time = runner.RunConfig.from_args(runner.build_parser().parse_args(["S"]))
    assert real_time.not_monitored == frozenset()  # real time: all
    with pytest.raises(ValueError, match="--rate"):
        runner.RunConfig.from_args(runner.build_parser().parse_args(["S", "--rate", "0"]))


def test_run_param_flag_reads_ros_values_and_refuses_what_it_cannot_pass():
    from fluo_common.plugins import roles as discovered_roles
    from fluo_mocap_bringup.ros import runner
    from fluo_mocap_bringup.ros.runner.config import parse_param
    from fluo_mocap_bringup.ros.runner.params import check_params, node_params, ros_value

    assert parse_param("registration.fine_restarts=0") == ("registration", "fine_restarts", 0)
    assert parse_param("registration.metric = wems") == ("registration", "metric", "wems")
    assert parse_param("registration.depth_along_ray=false") == ("registration", "depth_along_ray", False)
    assert parse_param("registration.depth_starts_mm=[-10, 10.5]") == ("registration", "depth_starts_mm",
                                                                        (-10.0, 10.5))
    assert parse_param("segmentation.model=a=b") == ("segmentation", "model", "a=b")  # the first "=" splits
    assert ros_value((-10.0, 10.5)) == "[-10.0, 10.5]" and ros_value(("a", "b")) == "[a, b]"
    # YAML 1.1's other booleans stay strings here, and are quoted for rcl, which would read them as booleans
    assert parse_param("initializer.bias_mode=off") == ("initializer", "bias_mode", "off")
    assert parse_param("registration.metric=yes")[2] == "yes" and parse_param("a.b=True")[2] is True
    assert ros_value("off") == "'off'" and ros_value("1.0") == "'1.0'" and ros_value("") == "''"
    for bad, why in [("registration.metric", "ROLE.NAME=VALUE"), ("metric=wems", "ROLE.NAME=VALUE"),
                     ("registration.metric=", "ROLE.NAME=VALUE"), ("registration.x={a: 1}", "no ROS parameter"),
                     ("registration.x=[1, a]", "one type")]:
        with pytest.raises(ValueError, match=why):
            parse_param(bad)
    args = ["S", "--fast", "--param", "registration.fine_restarts=0", "--param", "registration.fine_restarts=1"]
    config = runner.RunConfig.from_args(runner.build_parser().parse_args(args))
    registry = discovered_roles()
    roles = {r: registry[r].spec for r in ("sync", "registration")}
    check_params(roles, config)
    p = node_params("registration", roles, config, processes=True, tmp=None)
    assert p["fine_restarts"] == 1 and p["queue_size"] == roles["registration"].params["queue_size"]  # last wins
    assert "fine_restarts" not in node_params("sync", roles, config, processes=True, tmp=None)
    for extra, why in [("segmentation.threads=1", "role 'segmentation' is not in this run; its roles: sync, "
                                                  "registration"),
                       ("registration.session=x", "fluo run sets 'session' of the registration node itself"),
                       ("registration.summary_json=x", "sets 'summary_json'")]:
        bad = runner.RunConfig.from_args(runner.build_parser().parse_args(["S", "--processes", "--param", extra]))
        with pytest.raises(ValueError, match=why):
            check_params(roles, bad)
    # a role's own spec parameter (the registration's queue) may be given
    mine = runner.RunConfig.from_args(runner.build_parser().parse_args(["S", "--param", "registration.queue_size=9"]))
    assert node_params("registration", roles, mine, processes=False, tmp=None)["queue_size"] == 9


def test_executor_choice(monkeypatch):
    from rclpy.executors import SingleThreadedExecutor

    from fluo_common.ros.executors import EXECUTOR_ENV, executor_kind, make_executor

    monkeypatch.delenv(EXECUTOR_ENV, raising=False)
    assert executor_kind() == "events"
    monkeypatch.setenv(EXECUTOR_ENV, "single")
    assert executor_kind() == "single" and executor_kind("events") == "events"
    monkeypatch.setenv(EXECUTOR_ENV, "multi")
    with pytest.raises(ValueError, match="FLUO_EXECUTOR='multi'"):
        executor_kind()
    import rclpy

    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    try:
        assert isinstance(make_executor(ctx, "single"), SingleThreadedExecutor)
        ev = make_executor(ctx, "events")
        assert not isinstance(ev, SingleThreadedExecutor) and hasattr(ev, "spin_once")
        from fluo_mocap_bringup.ros.recorder import RecorderNode

        assert RecorderNode.EXECUTOR == "single"  # raw callbacks with message info: not on events
        assert isinstance(make_executor(ctx, "events", node=RecorderNode), SingleThreadedExecutor)
    finally:
        ctx.try_shutdown()


# ---------------------------------------------------------------- ROS
@pytest.fixture(scope="module")
def walk(tmp_path_factory):
    return phantom(tmp_path_factory.mktemp("nodes") / "walk", seed=5)


def _console_script(name: str, module: str) -> list[str]:
    """The installed console script (beside this interpreter: the venv need not be on PATH); a missing
    one is a broken install, not a reason to fall back (``module`` runs with ``python -m`` elsewhere)."""
    exe = shutil.which(name, path=str(Path(sys.executable).parent))
    assert exe is not None, f"console script {name} ({module}) is not installed next to {sys.executable}"
    return [exe]


@pytest.mark.ros
def test_each_node_alone_in_its_own_process(walk, tmp_path):
    """Console-script entry points, one process each, meeting over DDS; the test listens."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import Image

    import fluo_common.ros  # noqa: F401
    from fluo_common.ros.qos import deep_qos
    from fluo_mocap_bringup.ros.runner import dds_env

    dom = domain_id()
    # the Fast DDS profile `fluo run --processes` uses (0.1 s heartbeat: a sample lost during discovery
    # is repaired at once, not after 3 s), as a deployment of separate processes should
    env = {**__import__("os").environ, "ROS_DOMAIN_ID": str(dom), **dds_env(tmp_path)}
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=dom)
    node = rclpy.create_node("listener", context=ctx)
    got = []
    matched = []
    from rclpy.event_handler import SubscriptionEventCallbacks

    # deep: the sync releases the images held for its clock lock at once
    node.create_subscription(Image, "/sync/image", lambda m: got.append(m.header.frame_id),
                             deep_qos("/sync/image", 100),
                             event_callbacks=SubscriptionEventCallbacks(
                                 matched=lambda st: matched.append(st.current_count)))
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    base = ["--ros-args", "-p", f"session:={walk}", "-p", "use_sim_time:=true"]
    procs = [
        subprocess.Popen([*_console_script("sync_node", "fluo_mocap_bringup.nodes.sync_node"), *base,
                          "-p", f"summary_json:={tmp_path / 'sync.json'}"], env=env),
        subprocess.Popen([sys.executable, "-m", "fluo_mocap_bringup.nodes.fluoro_replay_node", *base], env=env),
    ]
    truth, _ = truth_pairs(walk)
    try:
        # the listener is no role the MoCap replay waits for: the clock starts only once it hears the sync
        deadline = time.monotonic() + 60
        while not (matched and matched[-1] > 0) and time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.1)
        assert matched and matched[-1] > 0, "the listener never matched the sync node's /sync/image"
        procs.append(subprocess.Popen(
            [*_console_script("mocap_replay_node", "fluo_mocap_bringup.nodes.mocap_replay_node"), *base,
             "-p", "wait_for:=fluoro_replay,sync", "-p", "start_delay_s:=1.0"], env=env))
        deadline = time.monotonic() + 60
        while len(got) < len(truth) and time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.1)
        t_end = time.monotonic() + 3.0  # the sync node finishes once both replays are done
        while time.monotonic() < t_end:
            ex.spin_once(timeout_sec=0.1)
    finally:
        for p in procs:
            p.send_signal(2)
        for p in procs:
            p.wait(timeout=20)
        ex.shutdown()
        node.destroy_node()
        ctx.try_shutdown()
    assert sorted(int(f.split("#")[1]) for f in got) == sorted(truth)
    import json

    summary = json.loads((tmp_path / "sync.json").read_text())
    assert {p[0]: p[1] for p in summary["pairs"]} == truth


@pytest.mark.ros
def test_a_misspelt_parameter_stops_the_node_alone_and_the_run_with_its_name(walk, tmp_path):
    from fluo_mocap_bringup.ros.runner import main

    env = {**__import__("os").environ, "ROS_DOMAIN_ID": str(domain_id())}
    r = subprocess.run([sys.executable, "-m", "fluo_mocap_bringup.nodes.sync_node", "--ros-args",
                        "-p", f"session:={walk}", "-p", "sumary_json:=x.json"], env=env, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2 and "sync: no parameter 'sumary_json' (given with -p" in r.stderr, r.stderr[-2000:]
    with pytest.raises(ValueError, match=r"sync: no parameter 'frame_period' \(given with --param sync\.NAME"):
        main([str(walk), "--quiet", "--fast", "--nodes", GRAPH, "--domain-id", str(domain_id()),
              "--param", "sync.frame_period=1"])


@pytest.mark.ros
def test_no_pulse_channel_is_reported_and_images_keep_flowing(walk, tmp_path):
    bad = tmp_path / "nopulse"
    shutil.copytree(walk, bad)
    y = yaml.safe_load((bad / "session.yaml").read_text())
    y["pulse_channel"] = "NO_SUCH_CHANNEL"
    (bad / "session.yaml").write_text(yaml.safe_dump(y))
    out = run(bad, tmp_path, "--nodes", GRAPH, "--fast")
    problems = out["nodes"]["fluoro_replay"]["problems"]
    assert any("NO_SUCH_CHANNEL" in p and "XRAY_SYNC" in p for p in problems)  # names it and what exists
    n_img = out["nodes"]["fluoro_replay"]["frames"]
    assert out["topics"]["/fluoro/image"] == n_img and out["topics"]["/fluoro/exposure"] == 0
    assert out["topics"]["/mocap/markers"] > 0
    assert out["n_pairs"] == 0 and len(out["unpaired_images"]) == n_img


@pytest.mark.ros
def test_dicom_folder_with_a_missing_frame(walk, tmp_path):
    from fluo_common.io.dicom import read_fluoro

    bad = tmp_path / "missing"
    shutil.copytree(walk, bad)
    series = read_fluoro(bad / "fluoro")
    victim = series.files[7]
    lost_index = int(series.acquisition_indices[7])
    victim.unlink()
    out = run(bad, tmp_path, "--nodes", GRAPH, "--fast")
    fr = out["nodes"]["fluoro_replay"]
    assert fr["missing_frames"] == [lost_index] and any("missing" in p for p in fr["problems"])
    truth, _ = truth_pairs(walk)
    lost_pulse = truth.pop(lost_index)
    assert {p[0]: p[1] for p in out["pairs"]} == truth  # the others still pair correctly
    assert lost_pulse in out["unpaired_pulses"]  # and the orphaned pulse is reported
    assert out["topics"]["/fluoro/image"] == series.n_frames - 1
