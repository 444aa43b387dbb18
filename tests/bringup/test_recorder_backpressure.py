"""``fluo run --fast --record``: a slow recorder paces the replay instead of dropping (issue 15).

The recorder reports the image messages waiting for its writer thread on ``/fluo/progress``; the MoCap
replay holds back while more than ``RECORDER_BACKLOG_IMAGES`` wait. A 16 s full-resolution walk overflowed
the recorder's 512 MB queue by 75 messages before (``make bench``, ``test_bench_replay``). Here the writer is
slowed to 40 ms an image (a slow disk) on a small walk, real rclpy and Fast DDS, one process: every message
is recorded and the queue stays near the backlog, where without the pacing it held most of the run's images.
"""

from __future__ import annotations

import time

import pytest
from _graph_helpers import phantom, run

from fluo_mocap_bringup.plugin import RECORDER_BACKLOG_IMAGES

pytestmark = pytest.mark.ros


@pytest.mark.timeout(300)
def test_a_slow_recorder_holds_the_fast_replay_back_and_records_everything(tmp_path, monkeypatch):
    from mcap.reader import make_reader

    from fluo_mocap_bringup.bag.writer import BagWriter

    session = phantom(tmp_path / "walk", seed=2, seconds=6.0, scale=0.125)
    real_write = BagWriter.write
    image_topics = {"/fluoro/image", "/sync/image"}

    def slow_write(self, topic, data, *args, **kwargs):
        if topic in image_topics:
            time.sleep(0.04)
        return real_write(self, topic, data, *args, **kwargs)

    monkeypatch.setattr(BagWriter, "write", slow_write)
    bag = tmp_path / "run.mcap"
    out = run(session, tmp_path, "--nodes", "mocap_replay,fluoro_replay,sync", "--fast", "--record", str(bag))
    rec, mocap = out["recording"], out["nodes"]["mocap_replay"]
    n_images = out["topics"]["/fluoro/image"]
    assert n_images == 90 and out["n_pairs"] == 90
    assert rec["dropped_total"] == 0 and out["dropped"] == 0
    assert rec["topics"]["/fluoro/image"] == rec["topics"]["/sync/image"] == n_images
    assert mocap["backlog_by"]["recorder"] == RECORDER_BACKLOG_IMAGES
    # the replay waited for the recorder (180 images at 40 ms: 7.2 s of writing against a ~2 s replay)
    assert mocap["backpressure_wait_s"] > 2.0, mocap
    # the queue went over the backlog (the report that holds the replay) by at most what one credit window of
    # the replay had already released (1.5 s of frames: 45 images); unpaced, most of the 180 waited at once
    most = rec["max_queued_images"]  # counted at each enqueue
    print("most images queued:", most, "held back s:", mocap["backpressure_wait_s"])  # pytest -s
    assert RECORDER_BACKLOG_IMAGES < most <= RECORDER_BACKLOG_IMAGES + 45, most
    with open(bag, "rb") as f:  # read back by the mcap library's reader
        counts: dict[str, int] = {}
        for _schema, channel, _message in make_reader(f).iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
    assert counts["/fluoro/image"] == counts["/sync/image"] == n_images
