"""The recorder's disk filling up (issue 15): ``fluo run --record`` in a process whose file size is limited
(RLIMIT_FSIZE, so a write past it fails with EFBIG as on a full disk) ends the recording with a clear error,
writes its summary, exits 1, and every complete chunk of the bag is readable by an independent reader."""

from __future__ import annotations

import json
import os
import resource
import signal
import subprocess
import sys

import pytest
from _graph_helpers import domain_id, phantom

pytestmark = pytest.mark.ros

LIMIT_BYTES = 3 << 20  # the bag's chunks are ~1 MB: a few are written before the limit


@pytest.fixture(scope="module")
def walk(tmp_path_factory):
    return phantom(tmp_path_factory.mktemp("diskfull") / "walk", seconds=3.0, seed=2)


def _limit_file_size():
    resource.setrlimit(resource.RLIMIT_FSIZE, (LIMIT_BYTES, LIMIT_BYTES))
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails (EFBIG) instead of killing


@pytest.mark.timeout(300)
def test_a_full_disk_ends_the_recording_with_an_error_and_readable_chunks(walk, tmp_path):
    bag = tmp_path / "run.mcap"
    summary = tmp_path / "summary.json"
    cmd = [sys.executable, "-m", "fluo_mocap_bringup.cli", "run", str(walk), "--quiet", "--fast",
           "--nodes", "mocap_replay,fluoro_replay,sync", "--record", str(bag), "--summary-json", str(summary),
           "--domain-id", str(domain_id()), "--timeout", "120"]
    p = subprocess.run(cmd, preexec_fn=_limit_file_size, capture_output=True, text=True, timeout=240,
                       env=dict(os.environ))
    assert p.returncode == 1, p.stderr[-2000:]
    out = json.loads(summary.read_text())
    rec = out["recording"]
    assert rec["error"] and "File too large" in rec["error"], rec["error"]
    assert rec["dropped_total"] > 0 and out["dropped"] >= rec["dropped_total"]
    assert "frame(s) lost" in p.stderr
    assert bag.stat().st_size <= LIMIT_BYTES
    # the complete chunks, read by the mcap library (not ours): messages up to the failed write
    from mcap.reader import NonSeekingReader

    n = 0
    with open(bag, "rb") as f:  # streamed: the file has no footer to seek to
        try:
            for _ in NonSeekingReader(f, validate_crcs=True).iter_messages(log_time_order=False):
                n += 1
        except Exception:  # the file ends where the disk did: after the last complete chunk
            pass
    assert n > 0
    assert n <= rec["messages"]
