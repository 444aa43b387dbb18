"""The whole graph with the registration node (issue 14): every paired frame that has an initial pose gets a
``/register/pose`` and a ``/register/overlay``, recorded in the bag; the others are listed with the reason."""

from __future__ import annotations

import pytest
from _graph_helpers import run
from _segment_helpers import make_calibrated_phantoms

pytestmark = pytest.mark.ros


@pytest.fixture(scope="module")
def walk(tmp_path_factory):
    root = tmp_path_factory.mktemp("reg_graph")
    (s,) = make_calibrated_phantoms([(root / "walk", ["--seed", "5", "--scale", "0.125", "--seconds", "1.0"])])
    return s


@pytest.mark.timeout(600)
def test_every_frame_with_an_initial_pose_is_registered_and_recorded(walk, tmp_path):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    bag = tmp_path / "run.mcap"
    out = run(walk, tmp_path, "--fast", "--record", str(bag), "--timeout", "500")
    topics = out["topics"]
    reg = out["nodes"]["registration"]
    assert topics["/init/pose"] > 0
    assert topics["/register/pose"] == topics["/register/overlay"] == topics["/init/pose"]
    assert reg["registered"] == reg["published"] == topics["/init/pose"] and reg["dropped"] == 0
    assert reg["failed"] == 0 and reg["discarded_at_exit"] == 0
    # --fast backpressure (issue 15): the slow stages hold the replay back instead of dropping frames (on
    # this 1 s walk the replay's own window covers most of it: it held back 0.004 s; on a 2 s walk, 27-31 s)
    mocap = out["nodes"]["mocap_replay"]
    assert mocap["backlog_by"] == {"segmentation": 4, "initializer": 1, "registration": 2, "recorder": 24}
    assert out["dropped"] == 0 and topics["/segment/mask"] == topics["/sync/image"]
    assert out["bottleneck"] == "registration"
    # the registration worked most of the span. A timing ratio, so the bound is loose: measured 0.874 alone,
    # 0.749 in a clean-clone CI run on 2 shared cores, 0.93 on a 2 s walk; the benchmark checks the goal (0.9)
    assert out["bottleneck_utilisation"] > 0.6
    # the frames without an initial pose are named, with what they waited for
    assert len(reg["never_ready"]) == topics["/sync/image"] - topics["/init/pose"]
    assert all(w["waiting_for"] == ["initial pose (/init/pose)"] for w in reg["never_ready"])
    # the recording, read back by an independent reader: one registered pose per initial pose, same index
    store = get_typestore(Stores.ROS2_JAZZY)
    ids: dict[str, list[str]] = {"/init/pose": [], "/register/pose": []}
    with AnyReader([bag], default_typestore=store) as reader:
        conns = [c for c in reader.connections if c.topic in ids]
        for conn, _, raw in reader.messages(connections=conns):
            ids[conn.topic].append(reader.deserialize(raw, conn.msgtype).header.frame_id)
    assert sorted(ids["/register/pose"]) == sorted(ids["/init/pose"]) and len(ids["/init/pose"]) > 0
    assert all(f.startswith("cam#") for f in ids["/register/pose"])


@pytest.mark.timeout(600)
def test_corrected_starts_in_the_graph_follow_the_earlier_good_frames(walk, tmp_path):
    """``--param registration.start=corrected``: a frame starts corrected once CORRECTION["min_pairs"] earlier
    frames registered "good" (stream.corrected_start), from its initial pose before; every initial pose is
    still registered and published."""
    from fluo_register.stream import CORRECTION

    out = run(walk, tmp_path, "--fast", "--nodes", "mocap_replay,fluoro_replay,sync,calibration,initializer,"
              "registration", "--param", "registration.start=corrected", "--timeout", "500")
    reg = out["nodes"]["registration"]
    assert reg["start"] == "corrected"
    assert reg["registered"] == reg["published"] == out["topics"]["/init/pose"] > 0 and reg["dropped"] == 0
    good = 0
    for f in sorted(reg["frames"], key=lambda f: f["index"]):
        assert f["start"] == ("corrected" if good >= CORRECTION["min_pairs"] else "init"), (f, good)
        good += f["ok"] and f["quality"] in CORRECTION["quality"]
    assert sum(f["start"] == "corrected" for f in reg["frames"]) > 0, reg["frames"]
