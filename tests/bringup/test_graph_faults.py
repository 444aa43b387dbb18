"""Fault injection in the replay graph (issue 15), real rclpy and Fast DDS: a corrupt DICOM frame in the
middle of a session is reported and the rest replays; an unrelated publisher of other types on our topic
names, on the same ROS domain, changes nothing."""

from __future__ import annotations

import shutil
import threading
import time

import pytest
from _graph_helpers import domain_id, phantom, run, truth_pairs

pytestmark = pytest.mark.ros

GRAPH = "mocap_replay,fluoro_replay,sync"


@pytest.fixture(scope="module")
def walk(tmp_path_factory):
    return phantom(tmp_path_factory.mktemp("faults") / "walk", seconds=1.5, seed=4)


@pytest.mark.timeout(300)
def test_a_corrupt_frame_mid_replay_is_reported_and_the_rest_replays(walk, tmp_path):
    session = tmp_path / "walk"
    shutil.copytree(walk, session)
    files = sorted((session / "fluoro").glob("*.dcm"))
    victim = files[len(files) // 2]
    victim.write_bytes(victim.read_bytes()[:-300])  # truncated pixel data
    truth, unpaired = truth_pairs(walk)
    out = run(session, tmp_path, "--nodes", GRAPH, "--fast")
    fl = out["nodes"]["fluoro_replay"]
    assert len(fl["skipped_files"]) == 1 and victim.name in fl["skipped_files"][0]
    assert "truncated" in fl["skipped_files"][0]
    assert any(victim.name in p for p in fl["problems"])
    assert out["topics"]["/fluoro/image"] == len(files) - 1
    # the frame of the corrupt file is missing (its pulse unpaired); every other pair is right
    from fluo_common.io.dicom import read_fluoro

    lost_index = int(read_fluoro(walk / "fluoro").acquisition_indices[len(files) // 2])
    pairs = {p[0]: p[1] for p in out["pairs"]}
    assert lost_index not in pairs
    assert pairs == {k: v for k, v in truth.items() if k != lost_index}
    assert truth[lost_index] in out["unpaired_pulses"]
    assert out["unpaired_images"] == unpaired  # the skipped file is no image at all, not an unpaired one
    assert out["dropped"] == 0


@pytest.mark.timeout(300)
def test_foreign_types_on_our_topic_names_change_nothing(walk, tmp_path):
    import rclpy
    from std_msgs.msg import String

    dom = domain_id()
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=dom)
    node = rclpy.create_node("foreign_publisher", context=ctx)
    pubs = [node.create_publisher(String, t, 10) for t in ("/mocap/markers", "/fluoro/image", "/sync/image",
                                                             "/fluoro/exposure")]
    stop = threading.Event()

    def spam():
        n = 0
        while not stop.is_set():
            for p in pubs:
                p.publish(String(data=f"not ours {n}"))
            n += 1
            time.sleep(0.01)

    th = threading.Thread(target=spam, daemon=True)
    th.start()
    try:
        from fluo_mocap_bringup.ros.runner import main

        out_path = tmp_path / "summary.json"
        rc = main([str(walk), "--quiet", "--nodes", GRAPH, "--fast", "--domain-id", str(dom),
                   "--summary-json", str(out_path), "--timeout", "120"])
    finally:
        stop.set()
        th.join(5)
        node.destroy_node()
        ctx.try_shutdown()
    import json

    out = json.loads(out_path.read_text())
    truth, unpaired = truth_pairs(walk)
    assert rc == 0
    assert {p[0]: p[1] for p in out["pairs"]} == truth and out["unpaired_images"] == unpaired
    assert out["nodes"]["sync"]["bad_messages"] == 0 and out["dropped"] == 0
    assert out["topics"]["/mocap/markers"] == out["nodes"]["mocap_replay"]["published"]["/mocap/markers"]
