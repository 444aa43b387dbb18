"""Recorder throughput against a bare mcap writer on the same frames (``make bench``).

Goal (issue 4): the recorder reaches at least 0.8 of a bare ``mcap.writer.Writer`` (chunked, CRC, no
compression) and at least 5x the 51.6 MB/s acquisition rate (1296x1328 mono16 at 15 Hz).

Judged (issue 13): the first goal is a ratio of two throughputs measured in the same run on the same
frames and folder, so it holds on any machine and is asserted (``goal``, ``ratio``, ``goal_met`` in the
JSON). The second compares with fixed physics (the acquisition rate) and so also with this machine's
disk: it is reported (``acquisition``, with the bare writer's own multiple beside it) and said plainly
when not met, not asserted.

Measured paths, all on the same serialized 3.44 MB frames written to the same folder:

- ``bare``: ``mcap.writer.Writer.add_message`` in a loop, then ``finish``;
- ``bag_writer``: :class:`BagWriter` (what the recorder writes with: split checks, flush policy);
- ``recorder``: :class:`RecorderNode`'s receive path fed directly (callback -> bounded queue ->
  writer thread -> file), i.e. everything the recorder adds, without DDS transport;
- ``recorder_dds``: a publisher in the same process -> Fast DDS -> raw subscription -> file (this
  one is bounded by DDS transport on this machine, reported for context).

Writes ``runs/bench/recorder.json``.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np
import pytest
from _goal import say, verdict
from _machine import describe_machine

from fluo_common.domains import TEST_DOMAINS, pick_domain_id

os.environ.setdefault("ROS_DOMAIN_ID", str(pick_domain_id(TEST_DOMAINS, 31)))
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

pytestmark = pytest.mark.bench

ROWS, COLS, N_FRAMES, ACQ_MB_S = 1328, 1296, 40, 51.6
RATIO_VS_BARE_MIN, TIMES_ACQUISITION_MIN = 0.8, 5.0
REPEATS = 5  # interleaved; best of each (one of 3 fell to 0.66 once beside a busy process, 0.95-1.03 else)
OUT = Path(__file__).resolve().parents[2] / "runs" / "bench" / "recorder.json"


def _frames():
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import Image

    import fluo_common.ros  # noqa: F401

    rng = np.random.default_rng(0)
    out = []
    for i in range(4):  # 4 distinct noisy 12-bit frames, reused
        m = Image()
        m.header.frame_id = f"xray_detector#{i}"
        m.height, m.width, m.encoding, m.step = ROWS, COLS, "mono16", COLS * 2
        m.data = rng.integers(0, 4096, (ROWS, COLS), dtype=np.uint16).tobytes()
        out.append(serialize_message(m))
    return out


def _mbps(nbytes: int, seconds: float) -> float:
    return nbytes / 1e6 / seconds


def _bare(path: Path, frames) -> float:
    from mcap.writer import CompressionType, Writer

    t = time.perf_counter()
    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.NONE, enable_crcs=True)
        w.start(profile="ros2")
        sid = w.register_schema("sensor_msgs/msg/Image", "ros2msg", b"")
        cid = w.register_channel("/fluoro/image", "cdr", sid)
        for i in range(N_FRAMES):
            w.add_message(cid, i, frames[i % len(frames)], i)
        w.finish()
    return time.perf_counter() - t


def _bag_writer(path: Path, frames, schema: str) -> float:
    from fluo_mocap_bringup.bag.writer import BagWriter

    t = time.perf_counter()
    w = BagWriter(path)
    w.add_topic("/fluoro/image", "sensor_msgs/msg/Image", schema)
    for i in range(N_FRAMES):
        w.write("/fluoro/image", frames[i % len(frames)], i, i)
    w.close()
    return time.perf_counter() - t


def _recorder(ctx, path: Path, frames, *, dds: bool) -> tuple[float, dict]:
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import Image

    from fluo_common.ros.qos import qos_for
    from fluo_mocap_bringup.ros.recorder import RecorderNode

    rec = RecorderNode(context=ctx, parameter_overrides=[
        Parameter("output", value=str(path)),
        Parameter("topics", Parameter.Type.STRING_ARRAY, ["/fluoro/image"])])
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(rec)
    src = rclpy.create_node("bench_src", context=ctx)
    ex.add_node(src)
    try:
        if not dds:
            t = time.perf_counter()
            for i in range(N_FRAMES):
                rec._on_message("/fluoro/image", frames[i % len(frames)],
                                {"source_timestamp": i + 1, "received_timestamp": i + 1})
            summary = rec.close()
            return time.perf_counter() - t, summary
        pub = src.create_publisher(Image, "/fluoro/image", qos_for("/fluoro/image"))
        t_end = time.monotonic() + 10
        while pub.get_subscription_count() == 0 and time.monotonic() < t_end:
            ex.spin_once(timeout_sec=0.05)
        time.sleep(0.3)
        t = time.perf_counter()
        for i in range(N_FRAMES):  # paced by the executor: publish, then let the recorder take it
            pub.publish(frames[i % len(frames)])
            while rec.summary()["received"].get("/fluoro/image", 0) < i + 1 and time.perf_counter() - t < 60:
                ex.spin_once(timeout_sec=0.01)
        summary = rec.close()
        return time.perf_counter() - t, summary
    finally:
        ex.remove_node(rec)
        ex.remove_node(src)
        rec.destroy_node()
        src.destroy_node()


def test_bench_recorder_vs_bare_writer(tmp_path, capfd):
    import rclpy

    from fluo_mocap_bringup.bag.schema import msg_definition, share_dirs_from_env

    frames = _frames()
    schema = msg_definition("sensor_msgs/msg/Image", share_dirs_from_env())
    nbytes = N_FRAMES * len(frames[0])
    runs: dict[str, list[float]] = {"bare": [], "bag_writer": [], "recorder": []}
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx)
    try:
        for rep in range(REPEATS):  # interleaved repetitions; the best of each is reported (shared cores)
            runs["bare"].append(_bare(tmp_path / f"bare{rep}.mcap", frames))
            runs["bag_writer"].append(_bag_writer(tmp_path / f"bw{rep}.mcap", frames, schema))
            secs, summary = _recorder(ctx, tmp_path / f"rec{rep}.mcap", frames, dds=False)
            assert summary["topics"] == {"/fluoro/image": N_FRAMES} and summary["dropped_total"] == 0
            runs["recorder"].append(secs)
            for p in tmp_path.glob("*.mcap"):
                p.unlink()
        secs_dds, summary_dds = _recorder(ctx, tmp_path / "dds.mcap", frames, dds=True)
    finally:
        rclpy.shutdown(context=ctx)
    best = {k: min(v) for k, v in runs.items()}
    mbps = {k: _mbps(nbytes, s) for k, s in best.items()}
    mbps["recorder_dds"] = _mbps(summary_dds["payload_bytes"], secs_dds)
    ratio = mbps["recorder"] / mbps["bare"]
    judged = verdict("recorder", f"recorder throughput >= {RATIO_VS_BARE_MIN:g} x a bare mcap writer's, same frames, "
                     "same run (issue 4)", ratio, RATIO_VS_BARE_MIN, below=False,
                     what="recorder / bare mcap writer throughput")
    acq = verdict("recorder vs acquisition", f"recorder throughput >= {TIMES_ACQUISITION_MIN:g} x the "
                  f"{ACQ_MB_S} MB/s acquisition rate (1296x1328 mono16 at 15 Hz; issue 4)",
                  mbps["recorder"] / ACQ_MB_S, TIMES_ACQUISITION_MIN, below=False,
                  what="recorder throughput / acquisition rate")
    acq["bare_writer_times_acquisition"] = mbps["bare"] / ACQ_MB_S  # what this machine's disk allows at all
    result = {
        **judged,
        "acquisition": acq,
        "machine": describe_machine(),
        "frame_bytes": len(frames[0]),
        "frames": N_FRAMES,
        "repetitions": REPEATS,
        "seconds_best": best,
        "seconds_all": runs,
        "mb_per_s": mbps,
        "ratio_recorder_vs_bare": ratio,
        "ratio_bag_writer_vs_bare": mbps["bag_writer"] / mbps["bare"],
        "ratio_recorder_vs_acquisition": mbps["recorder"] / ACQ_MB_S,
        "recorder_dds_frames": summary_dds["topics"].get("/fluoro/image", 0),
    }
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(result, indent=2))
    print(json.dumps(result, indent=2))
    say(capfd, judged["verdict"], acq["verdict"].rstrip(".")
        + f" (the bare writer alone: {acq['bare_writer_times_acquisition']:.3g} x).", f"results: {OUT}")
    assert summary_dds["topics"].get("/fluoro/image", 0) == N_FRAMES
    assert judged["goal_met"], judged["verdict"]
