"""Replay nodes: the schedule core, each node alone in its own process, bad inputs."""

from __future__ import annotations

import shutil
import subprocess
import sys
import time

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


# ---------------------------------------------------------------- ROS
@pytest.fixture(scope="module")
def walk(tmp_path_factory):
    return phantom(tmp_path_factory.mktemp("nodes") / "walk", seed=5)


@pytest.mark.ros
def test_each_node_alone_in_its_own_process(walk, tmp_path):
    """Console-script entry points, one process each, meeting over DDS; the test listens."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import Image

    import fluo_common.ros  # noqa: F401
    from fluo_common.ros.qos import qos_for

    dom = domain_id()
    env = {**__import__("os").environ, "ROS_DOMAIN_ID": str(dom)}
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=dom)
    node = rclpy.create_node("listener", context=ctx)
    got = []
    node.create_subscription(Image, "/sync/image", lambda m: got.append(m.header.frame_id), qos_for("/sync/image"))
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    base = ["--ros-args", "-p", f"session:={walk}", "-p", "use_sim_time:=true"]
    procs = [
        subprocess.Popen([shutil.which("sync_node") or sys.executable, *base,
                          "-p", f"summary_json:={tmp_path / 'sync.json'}"], env=env),
        subprocess.Popen([sys.executable, "-m", "fluo_mocap_bringup.nodes.fluoro_replay_node", *base], env=env),
        subprocess.Popen([shutil.which("mocap_replay_node") or sys.executable, *base,
                          "-p", "wait_for:=fluoro_replay,sync", "-p", "start_delay_s:=1.0"], env=env),
    ]
    truth, _ = truth_pairs(walk)
    try:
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
    from fluo_mocap_bringup.io.dicom import read_fluoro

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
