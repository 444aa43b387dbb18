"""Benchmark: the whole graph in ``fluo run --fast`` against its slowest stage working alone (issue 15),
``runs/bench/pipeline.json``.

A 10 s calibrated phantom walk (scale 0.25, 324x332 frames, 150 exposures) runs through every default node
with ``--fast --record``: every paired frame must get a ``/segment/mask`` and an ``/init/pose`` (or the
initializer's stated reason), with 0 drops, and the registration, the slowest stage, paces the replay
(backpressure). Then that stage works alone on the same frames: the registration stream core
(:class:`fluo_register.stream.RegisterStream`, what the node runs on its worker) registers every frame
with the same images, the initial poses and the calibrated camera read back from the run's bag, with the
node's graph configuration, one after the other, on the same machine.

Goal (issue 15), a ratio of two timings of this run: pipeline efficiency = the stage's time alone / the
graph's replay span (wall time after start-up) >= EFFICIENCY_MIN = 0.9: the graph goes (nearly) as fast
as its slowest stage can. The summary's own ``bottleneck_utilisation`` (the stage's working time in the
graph over the same span) is recorded beside it and asserted (> 0.9). The graph runs in one process first
(recorded, for the inputs of the stage alone), then GRAPH_RUNS times with ``--processes``, and the stage
works alone before, between and after those runs: each ``--processes`` run is judged against the mean of
the stage's runs alone just before and after it, and the goal on the median of those ratios. The speed of
these shared machines drifts by more than the goal's margin (the stage alone took 87.7 s and 116.7 s on the
same frames 18 minutes apart, 85.6, 89.7 and 94.7 s within one benchmark run), so an unbracketed ratio measured
the machine as much as the graph (0.864 and 0.877 in two earlier runs). The one-process figure is reported
beside it (its nodes share one GIL). Where the goal is not met the JSON says so and the test is an expected
failure with that sentence. Measured on the 2-core machine, bracketed: 0.964 and 1.035 (median 1.0) with
``--processes``, 0.725 in one process; then, with the one-process run's 1 ms switch interval
(``runner.inprocess.SWITCH_INTERVAL_S``), 0.968 and 0.889 (median 0.929), 0.967 in one process; with the
graph's registration uncapped (its search's defaults, 2026-12-24), 0.953 and 0.944 (median 0.949), 0.943 in
one process; with the search's depth prior and six-DoF restarts, 0.885 and 0.925 (median 0.905), 0.911 in one
process. Every
run checks that each paired frame got its outputs or a stated reason (the runner's ``unanswered_frames`` is
empty): an earlier ``--processes`` run lost its first 5 frames to the initializer unannounced, before
``ready`` covered both ends of every link.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from _goal import say, verdict
from _graph_helpers import BENCH, run
from _machine import describe_machine
from _segment_helpers import make_calibrated_phantoms

pytestmark = [pytest.mark.bench, pytest.mark.ros, pytest.mark.timeout(3600)]
EFFICIENCY_MIN = 0.9
GRAPH_RUNS = 2  # --processes runs, each between two runs of the stage alone
SECONDS = 10.0


def _alone(session: Path, bag: Path) -> dict:
    """The registration stage alone on the frames of the run: seconds and frames."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    from fluo_common.io.dicom import read_fluoro
    from fluo_common.ros.messages import camera_info_to_intrinsics, pose_msg_to_transform
    from fluo_common.session import load_session
    from fluo_common.transforms import RigidTransform
    from fluo_register.model import session_model
    from fluo_register.optimise import RegisterConfig
    from fluo_register.plugin import REGISTRATION_ROLE
    from fluo_register.stream import RegisterStream

    store = get_typestore(Stores.ROS2_JAZZY)
    inits: dict[int, RigidTransform] = {}
    K = None
    with AnyReader([bag], default_typestore=store) as reader:
        conns = [c for c in reader.connections if c.topic in ("/init/pose", "/calib/camera_info")]
        for conn, _, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.topic == "/calib/camera_info":
                K = camera_info_to_intrinsics(msg)
                continue
            T, _, index = pose_msg_to_transform(msg, child_frame="bone")
            inits[int(index)] = T
    assert K is not None, "the bag has no /calib/camera_info"
    s = load_session(session)
    series = read_fluoro(s.fluoro_path)
    pos = {int(k): i for i, k in enumerate(series.acquisition_indices)}
    # the node's configuration: RegisterConfig's defaults with what the graph's role sets of its fields
    fields = {f.name for f in dataclasses.fields(RegisterConfig)}
    config = RegisterConfig(**{k: v for k, v in REGISTRATION_ROLE.params.items() if k in fields})
    sm = session_model(s, config.metric)
    stream = RegisterStream(sm.model, config, T_bone_from_model=sm.T_bone_from_model)
    stream.set_intrinsics(K)
    jobs = []
    for index, T in sorted(inits.items()):
        jobs += stream.add_image(index, 0, series.frame(pos[index]))
        jobs += stream.add_init(index, T)
    stream.registrar_for(jobs[0].image.shape)  # built (and the renderer compiled) before the clock starts
    t0 = time.perf_counter()
    for job in jobs:
        stream.run(job)
    return {"frames": len(jobs), "seconds": time.perf_counter() - t0}


def _mode(out: dict, alone: dict) -> dict:
    """The figures of one graph run, its efficiency against ``alone["seconds"]``."""
    topics = out["topics"]
    reg = out["nodes"]["registration"]
    span = out["wall_s"] - (out["startup_s"] or 0.0)
    return {"efficiency": alone["seconds"] / span if span > 0 else None, "graph_span_s": span,
            "startup_s": out["startup_s"], "wall_s": out["wall_s"], "bottleneck": out["bottleneck"],
            "bottleneck_busy_s": out.get("bottleneck_busy_s"), "bottleneck_utilisation": out["bottleneck_utilisation"],
            "dropped": out["dropped"], "dropped_detail": out["dropped_detail"],
            "topics": {k: v for k, v in topics.items() if v}, "n_pairs": out["n_pairs"],
            "init_refused": len(out["nodes"]["initializer"].get("answered_frames") or {}),
            "init_counts": out["nodes"]["initializer"].get("counts"),
            # every frame a node's input carried without its output or a stated reason (lost; fluo run exits 1)
            "unanswered_frames": out.get("unanswered_frames"),
            "registration": {k: reg.get(k) for k in ("registered", "published", "failed", "s_per_frame",
                                                     "max_queue", "discarded_at_exit")},
            "registration_failures": [f for f in reg.get("frames", []) if not f["ok"]],
            "segmentation_max_queue": out["nodes"]["segmentation"].get("max_queue"),
            "backpressure_wait_s": out["nodes"]["mocap_replay"].get("backpressure_wait_s")}


def _check(m: dict) -> None:
    """Every paired frame: a mask, an initial pose or the initializer's stated refusal, a registered pose or
    a failure with its reason; 0 drops; the bottleneck worked nearly all of the span."""
    t = m["topics"]
    assert t["/sync/image"] == m["n_pairs"] == t["/segment/mask"]
    assert t["/init/pose"] + m["init_refused"] == m["n_pairs"], m["init_counts"]
    assert m["unanswered_frames"] == {}
    unregistered = m["registration_failures"]
    assert t.get("/register/pose", 0) + len(unregistered) == t["/init/pose"] and m["dropped"] == 0
    assert all(f["reason"] for f in unregistered)
    assert m["bottleneck"] == "registration" and m["bottleneck_utilisation"] > 0.9


def _bracketed(out: dict, before: dict, after: dict) -> dict:
    """A ``--processes`` run's figures, against the mean of the stage's runs alone just before and after it."""
    mean = {"frames": before["frames"], "seconds": 0.5 * (before["seconds"] + after["seconds"])}
    return {**_mode(out, mean), "alone_before_s": before["seconds"], "alone_after_s": after["seconds"]}


def test_bench_pipeline_efficiency(tmp_path, capfd):
    (session,) = make_calibrated_phantoms(
        [(tmp_path / "walk", ["--seed", "6", "--scale", "0.25", "--seconds", str(SECONDS)])], timeout_s=1800)
    bag = tmp_path / "run.mcap"
    first = run(session, tmp_path, "--fast", "--record", str(bag), "--timeout", "3000")
    # alone, graph, alone, graph, alone: each graph run is judged against the stage alone just before and
    # after it, so that a drift of the machine's speed between the runs falls on both sides of the ratio
    alones = [_alone(session, bag)]
    graphs = []
    for _ in range(GRAPH_RUNS):
        graphs.append(run(session, tmp_path, "--fast", "--processes", "--timeout", "3000"))
        alones.append(_alone(session, bag))
    runs = [_bracketed(g, alones[k], alones[k + 1]) for k, g in enumerate(graphs)]
    efficiency = float(np.median([r["efficiency"] for r in runs]))
    modes = {"in_process": _mode(first, alones[0]), "processes": runs[0] | {"efficiency_median": efficiency}}
    judged = verdict("pipeline --fast --processes", f"{SECONDS:g} s calibrated phantom walk, every default node, "
                     "one process per node: the slowest stage's time alone on the same frames (the mean of its "
                     "runs alone just before and after) / the graph's replay span >= "
                     f"{EFFICIENCY_MIN:g}, median of {GRAPH_RUNS} graph runs; 0 drops", efficiency, EFFICIENCY_MIN,
                     below=False, what="registration alone / graph span (the pipeline efficiency, median)")
    one = verdict("pipeline --fast (one process)", "the same in one process (reported: its nodes share one GIL; "
                  "against the stage's first run alone, just after it)",
                  modes["in_process"]["efficiency"], EFFICIENCY_MIN, below=False,
                  what="registration alone / graph span")
    result = {**judged, "in_process": one, "alone": alones[0], "alone_runs_s": [a["seconds"] for a in alones],
              "processes_runs": runs, "modes": modes, "machine": describe_machine()}
    BENCH.mkdir(parents=True, exist_ok=True)
    path = BENCH / "pipeline.json"
    path.write_text(json.dumps(result, indent=2, default=float))
    lines = [judged["verdict"], one["verdict"],
             "  registration alone: " + ", ".join(f"{a['seconds']:.1f} s" for a in alones)
             + f" for {alones[0]['frames']} frames"]
    for name, m in [("in_process", modes["in_process"])] + [(f"processes #{k + 1}", r) for k, r in enumerate(runs)]:
        t = m["topics"]
        lines.append(f"  {name}: span {m['graph_span_s']:.1f} s (start-up {m['startup_s']} s), efficiency "
                     f"{m['efficiency']:.3f}, bottleneck {m['bottleneck']} busy "
                     f"{m['bottleneck_utilisation']}; /segment/mask {t['/segment/mask']} of {m['n_pairs']}, /init/pose "
                     f"{t['/init/pose']} (+{m['init_refused']} refused), /register/pose {t.get('/register/pose', 0)}, "
                     f"dropped {m['dropped']}")
    say(capfd, *lines, f"results: {path}")
    assert all(a["frames"] == modes["in_process"]["topics"]["/init/pose"] for a in alones)
    for m in [modes["in_process"], *runs]:
        _check(m)
    if not judged["goal_met"]:
        pytest.xfail(judged["verdict"])
