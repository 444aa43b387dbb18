"""Where a restarted replay or sync resumes (issue 15): the runner's counts, the last progress report, the clock
(``fluo_mocap_bringup.ros.runner.supervise.resume_params``; ROS-free)."""

from __future__ import annotations

import struct

import pytest

from fluo_mocap_bringup.ros.progress import format_counts, parse_counts
from fluo_mocap_bringup.ros.runner.monitor import clock_ns_of_cdr
from fluo_mocap_bringup.ros.runner.supervise import resume_params


def test_counts_parameter_round_trips_and_bad_items_are_named():
    counts = {"/mocap/markers": 120, "/clock": 24}
    assert parse_counts(format_counts(counts)) == counts
    assert parse_counts("") == {}
    with pytest.raises(ValueError, match="'/clock:x'"):
        parse_counts("/mocap/markers:3,/clock:x")
    with pytest.raises(ValueError, match="N >= 0"):
        parse_counts("/clock:-1")


def test_mocap_replay_resumes_at_the_first_frame_the_runner_did_not_see():
    out = resume_params("mocap_replay", {"/mocap/markers": 137, "/clock": 28}, {}, 5_000_000_000)
    assert parse_counts(out["resume_counts"]) == {"/mocap/markers": 137, "/clock": 28}
    # without the markers counted, the runner cannot tell: no restart
    assert resume_params("mocap_replay", {}, {}, None, frozenset({"/mocap/markers", "/clock"})) is None


def test_fluoro_replay_takes_the_image_count_from_its_last_report_when_images_are_not_counted():
    fast_skip = frozenset({"/fluoro/image", "/sync/image"})
    out = resume_params("fluoro_replay", {"/fluoro/exposure": 12, "/fluoro/image": 0},
                        {"fluoro_replay": {"/fluoro/exposure": 11, "/fluoro/image": 10}}, 1_234, fast_skip)
    assert parse_counts(out["resume_counts"]) == {"/fluoro/exposure": 12, "/fluoro/image": 10}
    assert out["resume_clock_ns"] == 1_234
    # counted by the runner (real time): the larger of the two
    out = resume_params("fluoro_replay", {"/fluoro/exposure": 12, "/fluoro/image": 11},
                        {"fluoro_replay": {"/fluoro/exposure": 11, "/fluoro/image": 10}}, None)
    assert parse_counts(out["resume_counts"])["/fluoro/image"] == 11 and out["resume_clock_ns"] == -1
    # neither counted nor reported: refused
    assert resume_params("fluoro_replay", {"/fluoro/exposure": 3}, {}, None, fast_skip) is None


def test_sync_counts_its_inputs_from_what_the_replays_had_published():
    fast_skip = frozenset({"/fluoro/image", "/sync/image"})
    reports = {"fluoro_replay": {"/fluoro/exposure": 20, "/fluoro/image": 19}, "sync": {"/sync/image": 14}}
    out = resume_params("sync", {"/fluoro/exposure": 20, "/mocap/markers": 300}, reports, 3_000_000_000, fast_skip)
    assert parse_counts(out["resume_counts"]) == {"/fluoro/exposure": 20, "/fluoro/image": 19, "/mocap/markers": 300}
    assert out["resume_clock_ns"] == 3_000_000_000
    # the consumers do not resume a stream: no parameters for them
    assert resume_params("segmentation", {}, reports, None) is None


def test_clock_is_read_from_its_cdr_bytes():
    from builtin_interfaces.msg import Time
    from rclpy.serialization import serialize_message
    from rosgraph_msgs.msg import Clock

    raw = serialize_message(Clock(clock=Time(sec=12, nanosec=345_000_000)))  # what the monitor receives
    assert clock_ns_of_cdr(raw) == 12_345_000_000
    assert clock_ns_of_cdr(b"\x00\x01\x00\x00" + struct.pack("<iI", 7, 1)) == 7_000_000_001
    assert clock_ns_of_cdr(b"\x00\x00\x00\x00" + struct.pack(">iI", 2, 5)) == 2_000_000_005
    assert clock_ns_of_cdr(b"\x00\x01") is None
