"""Supervision of ``fluo run --processes`` under SIGKILL (issue 15), real rclpy and Fast DDS.

A node process is killed mid-run (after it has published its first outputs, seen by this test's own
subscription): a consumer role is restarted, rejoins and serves the rest of the stream; the summary lists the
exit and the restart, and the frames it reports lost are exactly the frames without an output. A replay is
restarted and resumes where its predecessor stopped: every frame is paired once. A restarted sync locks its clock
anew; the frames its predecessor held are named as lost. With ``--no-respawn`` the run ends early, with its
summary written and exit status 1.
"""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from pathlib import Path

import pytest
from _graph_helpers import LIGHT_REGISTRATION, domain_id
from _segment_helpers import make_calibrated_phantoms

pytestmark = pytest.mark.ros


@pytest.fixture(scope="module")
def walk(tmp_path_factory):
    root = tmp_path_factory.mktemp("supervise")
    (s,) = make_calibrated_phantoms([(root / "walk", ["--seed", "5", "--scale", "0.125", "--seconds", "4.0"])])
    return s


def _children(module: str) -> list[int]:
    """pids of this process's children running ``python -m module``."""
    me = os.getpid()
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
            ppid = int(stat.rsplit(")", 1)[1].split()[1])
            cmd = (d / "cmdline").read_bytes().split(b"\0")
        except (OSError, ValueError, IndexError):
            continue
        if ppid == me and module.encode() in cmd:
            out.append(int(d.name))
    return out


class _Killer:
    """Kill the process of ``module`` once ``topic`` has carried ``after`` messages (or, with ``topic`` None,
    ``delay_s`` after the process appeared), or once ``also`` = (topic, type, n) has carried n messages."""

    def __init__(self, domain: int, module: str, topic: str | None, msg_type, after: int = 2, delay_s: float = 0.0,
                 also: tuple | None = None):
        self.killed: list[int] = []
        self.seen = 0
        self.seen_also = 0
        self._also = also
        self._stop = threading.Event()
        self._args = (domain, module, topic, msg_type, after, delay_s)
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor

        from fluo_common.ros.qos import deep_qos

        domain, module, topic, msg_type, after, delay_s = self._args
        ctx = rclpy.Context()
        rclpy.init(context=ctx, domain_id=domain)
        node = rclpy.create_node("fault_injector", context=ctx)
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(node)
        if topic is not None:
            def count(_msg):
                self.seen += 1
            node.create_subscription(msg_type, topic, count, deep_qos(topic, 64), raw=True)
        if self._also is not None:
            def count_also(_msg):
                self.seen_also += 1
            node.create_subscription(self._also[1], self._also[0], count_also, deep_qos(self._also[0], 64), raw=True)
        t_seen = None
        deadline = time.monotonic() + 240
        try:
            while not self._stop.is_set() and time.monotonic() < deadline and not self.killed:
                ex.spin_once(timeout_sec=0.02)
                pids = _children(module)
                if not pids:
                    continue
                t_seen = t_seen or time.monotonic()
                due = self.seen >= after if topic is not None else time.monotonic() - t_seen >= delay_s
                due = due or (self._also is not None and self.seen_also >= self._also[2])
                if due:
                    for pid in pids:
                        os.kill(pid, signal.SIGKILL)
                    self.killed = pids
        finally:
            node.destroy_node()
            ctx.try_shutdown()

    def join(self):
        self._stop.set()
        self._thread.join(10)


def _run(walk, tmp_path, killer_args, *extra, registration=LIGHT_REGISTRATION, speed=("--fast",), also=None):
    from fluo_mocap_bringup.ros.runner import main

    dom = domain_id()
    killer = _Killer(dom, *killer_args, also=also)
    out = tmp_path / "summary.json"
    rc = main([str(walk), "--quiet", "--processes", *speed, "--domain-id", str(dom), "--summary-json", str(out),
               "--timeout", "240", *registration, *extra])
    killer.join()
    assert killer.killed, "the fault was not injected (the node never published)"
    summary = json.loads(out.read_text())
    sup = summary.get("supervision", {})
    sync = summary.get("nodes", {}).get("sync", {})
    print("supervision:", json.dumps({"exits": sup.get("exits"), "restarts": sup.get("restarts"),
                                      "lost_frames": sup.get("lost_frames"), "dropped": summary.get("dropped"),
                                      "wall_s": summary.get("wall_s"),
                                      "sync_held_s": sync.get("held_for_restart_s")}))  # the figures (pytest -s)
    return rc, summary


@pytest.mark.timeout(400)
@pytest.mark.parametrize("role,module,topic,in_topic", [
    ("segmentation", "fluo_segment.nodes.segmentation_node", "/segment/mask", "/sync/image"),
    ("registration", "fluo_register.nodes.registration_node", "/register/pose", "/init/pose"),
    # the successor says ready only once its reader of /sync/markers is matched (fluo_common.ros.ready): before,
    # 1 run in 5 left 14 frames that the sync sent in the gap without a pose, a refusal or a loss
    ("initializer", "fluo_init.nodes.initializer_node", "/init/pose", "/sync/markers"),
])
def test_a_killed_consumer_is_restarted_and_its_lost_frames_are_exactly_those_without_output(
        walk, tmp_path, role, module, topic, in_topic):
    from geometry_msgs.msg import PoseStamped
    from sensor_msgs.msg import Image
    from visualization_msgs.msg import MarkerArray

    msg_type = Image if topic == "/segment/mask" else PoseStamped
    in_type = {"/sync/image": Image, "/sync/markers": MarkerArray}.get(in_topic, PoseStamped)
    # In real time, killed on its 2nd output or on the 30th of the 60 input frames, whichever comes first: so
    # that the kill lands mid-stream whatever the consumer's pace. With --fast all 60 frames had reached the
    # killed process in two runs (the initializer in a CI run: it finishes each frame on receipt, so nothing
    # held the replay back; the segmentation in a local run beside other work: its backlog was reported too
    # late), and the successor had nothing to serve.
    rc, out = _run(walk, tmp_path, (module, topic, msg_type, 2), speed=("--rate", "1.0"), also=(in_topic, in_type, 30))
    sup = out["supervision"]
    assert out["ended_early"] is None
    assert [e["role"] for e in sup["exits"]] == [role] and sup["exits"][0]["how"] == "killed by SIGKILL"
    assert [r["role"] for r in sup["restarts"]] == [role] and sup["restarts"][0]["attempt"] == 1
    node = out["nodes"][role]
    assert "error" not in node, node  # the restarted process wrote its summary at the end
    topics = out["topics"]
    lost = sup["lost_frames"][role]
    # every input frame got an output, is reported lost, or was refused for a stated reason by the successor
    # (the initializer: a frame without the thigh markers), none twice (the counts of the whole run)
    n_in = topics[in_topic]
    refused = len(node.get("answered_frames", {}))
    assert topics[topic] + len(lost) + refused == n_in, (topics[topic], lost, refused, n_in, {
        k: node.get(k) for k in ("counts", "pending", "camera", "frames_seen")})
    assert out["dropped_detail"].get(f"{role} (restart)", 0) == len(lost) and out["dropped"] == len(lost)
    assert rc == (1 if lost else 0)
    # the sync held its pairs while the role restarted (3.8 to 6.4 s in 6 runs; before 2026-12-25 the end of the
    # streams released them to nobody), and the restarted process served the rest of the stream
    assert out["nodes"]["sync"]["held_for_restart_s"] > 0
    served = node["published"] if "published" in node else node["counts"].get("published", 0)
    assert served > 0


@pytest.mark.timeout(400)
@pytest.mark.parametrize("role,module,topic,after", [
    ("mocap_replay", "fluo_mocap_bringup.nodes.mocap_replay_node", "/mocap/markers", 120),
    ("fluoro_replay", "fluo_mocap_bringup.nodes.fluoro_replay_node", "/fluoro/exposure", 12),
])
def test_a_killed_replay_resumes_where_it_stopped_and_every_frame_is_paired_once(walk, tmp_path, role, module,
                                                                                   topic, after):
    from sensor_msgs.msg import TimeReference
    from visualization_msgs.msg import MarkerArray

    from fluo_common.io.dicom import read_fluoro
    from fluo_common.session import load_session
    from fluo_mocap_bringup.ros.progress import parse_counts

    n_frames = read_fluoro(load_session(walk).fluoro_path).n_frames
    msg_type = MarkerArray if topic == "/mocap/markers" else TimeReference
    rc, out = _run(walk, tmp_path, (module, topic, msg_type, after))
    sup = out["supervision"]
    assert out["ended_early"] is None, out["ended_early"]
    assert [e["role"] for e in sup["exits"]] == [role] and sup["exits"][0]["how"] == "killed by SIGKILL"
    assert [r["role"] for r in sup["restarts"]] == [role]
    resumed = parse_counts(sup["restarts"][0]["resumed_with"]["resume_counts"])
    assert resumed[topic] >= after  # killed mid-stream: the successor started past the first frames
    node = out["nodes"][role]
    assert "error" not in node and node["resumed_from"] == resumed and node["done"] is True
    sync = out["nodes"]["sync"]
    # every image of the session paired exactly once: nothing skipped at the resume, nothing twice
    images = [p[0] for p in sync["pairs"]]
    assert sorted(images) == sorted(set(images)) and len(images) == n_frames, (len(images), n_frames)
    assert sync["unpaired_images"] == [] and sync["unpaired_pulses"] == [] and sync["dropped"] == 0
    assert sync["published"]["/sync/image"] == n_frames
    assert out["topics"]["/segment/mask"] == n_frames  # and the consumers saw each once
    assert sup["lost_frames"] == {} and out["dropped"] == 0 and rc == 0


# In the slow tests since 2026-12-24 (issue 15 is blocked; the account of a killed sync is not yet reliable): the
# kill on the 3rd mask failed one CI run (all 60 images were paired before it); the kill on the 10th image passed
# 5 local runs and failed one CI run, with frames counted lost that the successor had paired (its first
# /sync/markers, sent before its "ready", not seen by the runner: not understood). A sync that held its pairs
# until "ready" (tried, not kept) failed 3 of 10 local runs, twice the same way and once with no pair from the
# predecessor.
@pytest.mark.slow
@pytest.mark.timeout(400)
def test_a_killed_sync_is_restarted_locks_anew_and_the_frames_it_lost_are_named(walk, tmp_path):
    from sensor_msgs.msg import Image

    from fluo_common.io.dicom import read_fluoro
    from fluo_common.session import load_session

    n_frames = read_fluoro(load_session(walk).fluoro_path).n_frames
    # killed on the 10th of the replay's 60 images, i.e. anywhere in the sync's loop (a kill on its own
    # /sync/markers would always land between two of its publish calls) and mid-stream: the replay runs at most
    # its credit window (1.5 s of frames) ahead of the sync; in five runs the successor resumed at image 34 to 45.
    # A kill on the 3rd mask
    # depended on the consumers' pace: in one CI run the registration process was not yet built, nothing held
    # the replay back, and all 60 images were paired before that mask (the successor had nothing to do)
    rc, out = _run(walk, tmp_path, ("fluo_mocap_bringup.nodes.sync_node", "/fluoro/image", Image, 10))
    sup = out["supervision"]
    assert out["ended_early"] is None, out["ended_early"]
    assert [e["role"] for e in sup["exits"]] == ["sync"] and sup["exits"][0]["how"] == "killed by SIGKILL"
    assert [r["role"] for r in sup["restarts"]] == ["sync"] and "resume_counts" in sup["restarts"][0]["resumed_with"]
    sync = out["nodes"]["sync"]
    assert "error" not in sync and sync["done"] is True and sync["resumed_from"]
    lost = sup["lost_frames"]["sync"]
    mine = {p[0] for p in sync["pairs"]}  # the restarted process's pairs
    assert not (set(lost) & mine) and not (set(lost) & set(sync["unpaired_images"]))
    # every image of the session is paired (by either process: /sync/markers goes out with each pair), lost and
    # named, or unpaired with a reason by the successor; no image twice
    paired = out["topics"]["/sync/markers"]
    assert paired + len(lost) + len(sync["unpaired_images"]) == n_frames, (paired, lost, sync["unpaired_images"])
    assert len(mine) > 0 and paired > len(mine)  # both processes paired frames
    # the consumers served every pair; a kill between a pair's two publish calls (the image goes first) leaves one
    # image without its markers, counted lost, that the segmentation still masked (one CI run: 46 masks, 45 pairs)
    assert paired <= out["topics"]["/segment/mask"] <= paired + 1
    assert out["dropped_detail"].get("sync (restart)", 0) == len(lost)
    assert rc == (1 if out["dropped"] else 0)


@pytest.mark.timeout(400)
def test_a_killed_calibration_is_restarted_and_publishes_the_camera_again(walk, tmp_path):
    from geometry_msgs.msg import TransformStamped

    rc, out = _run(walk, tmp_path, ("fluo_calib.nodes.calibration_node", "/calib/camera", TransformStamped, 1))
    sup = out["supervision"]
    assert out["ended_early"] is None, out["ended_early"]
    assert [e["role"] for e in sup["exits"]] == ["calibration"] and [r["role"] for r in sup["restarts"]] == [
        "calibration"]
    cal = out["nodes"]["calibration"]  # the successor's summary
    assert "error" not in cal and cal["published"]["/calib/camera"] >= 1  # it published the camera again
    # (the runner counts the successor's latched camera only if the run lasts until it has matched it)
    assert out["topics"]["/calib/camera"] >= 1
    # the camera is latched: no frame waits for it in vain, nothing is lost
    assert "calibration" not in sup["lost_frames"] and out["dropped"] == 0 and rc == 0
    assert out["topics"]["/segment/mask"] == out["topics"]["/sync/markers"]


@pytest.mark.timeout(300)
def test_no_respawn_fails_fast_on_a_consumer(walk, tmp_path):
    from geometry_msgs.msg import PoseStamped

    rc, out = _run(walk, tmp_path, ("fluo_init.nodes.initializer_node", "/init/pose", PoseStamped, 2), "--no-respawn")
    assert rc == 1 and "--no-respawn" in out["ended_early"]
    assert out["supervision"]["restarts"] == [] and out["supervision"]["exits"][0]["role"] == "initializer"
