"""Start-up of the graph (issue 15): no step waits for a timeout because a node has nothing to say, and no
node misses the start because it is slow to build.

Before: a session without a calibration took 33.8 s of wall time for 3.3 s of CPU (the calibration node,
declared a MoCap reader, never subscribed, and the MoCap replay waited 30 s for it); and the segmentation
and registration nodes, which take seconds to build (a model, a CT and the renderer's compilation), could
miss every frame of a short ``--fast`` replay (seen: 0 of 30 segmented). Now every node says ``ready`` on
``/fluo/progress`` once built (:mod:`fluo_common.ros.ready`) and the MoCap replay waits for all of them.
"""

from __future__ import annotations

import pytest
from _graph_helpers import phantom, run

pytestmark = pytest.mark.ros


@pytest.fixture(scope="module")
def uncalibrated(tmp_path_factory):
    return phantom(tmp_path_factory.mktemp("startup") / "walk", seconds=1.5, seed=3)


@pytest.mark.timeout(300)
def test_a_session_without_calibration_starts_at_once_and_every_frame_is_segmented(uncalibrated, tmp_path):
    out = run(uncalibrated, tmp_path, "--fast")
    # measured 1.8 s to the first MoCap frame (2-core machine, loaded) and 4.2 s in all; before, 33.8 s
    assert out["startup_s"] is not None and out["startup_s"] < 8.0
    assert out["wall_s"] < 20.0
    cal = out["nodes"]["calibration"]
    assert cal["published"] == {"/calib/camera_info": 0, "/calib/camera": 0}
    assert any("no calibration" in p for p in cal["problems"])
    topics = out["topics"]
    assert topics["/sync/image"] == out["n_pairs"] > 0
    # the segmentation node was built after the replays and still saw every frame
    assert topics["/segment/mask"] == topics["/sync/image"]
    assert out["nodes"]["segmentation"]["received"] == topics["/sync/image"]
    assert out["dropped"] == 0


@pytest.mark.timeout(300)
def test_the_replay_waits_for_every_role_of_the_run(uncalibrated, tmp_path):
    from fluo_common.plugins import roles as discovered
    from fluo_mocap_bringup.ros.runner import RunConfig
    from fluo_mocap_bringup.ros.runner.params import node_params
    from fluo_mocap_bringup.ros.runner.roles import select_roles

    config = RunConfig(session=uncalibrated, fast=True)
    roles, _ = select_roles(config)
    waits = node_params("mocap_replay", roles, config, processes=False, tmp=None)["wait_for"].split(",")
    assert waits[0] == "runner" and sorted(waits[1:]) == sorted(r for r in roles if r != "mocap_replay")
    assert set(roles) <= set(discovered())
