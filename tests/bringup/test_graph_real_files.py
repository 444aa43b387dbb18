"""A session of other people's files through the whole graph (issue 17): `fluo run` with every default node.

The session: the pyCGM walking trial (Vicon Nexus, 120 Hz, 323 frames from frame 694; no exposure pulse
channel, as no public C3D has one), the real JPEG XA cine (96 frames of 512 x 512, FrameTime 33 ms; no SID,
no pixel spacing: the session gives nominal ones), the TLEM2 femur mesh as the bone model, and a pulse CSV
(``files.pulses``) with one exposure per cine frame, 33 ms apart, the first 50 ms after the C3D's first
frame. The cine lasts longer than the C3D (96 x 33 ms = 3.17 s against 2.69 s): the last 16 exposures fall
after the last MoCap frame, so their frames are paired with their pulses but carry no marker (the sync's
rule: a marker is never extrapolated), and ``fluo info`` warns about them beforehand. No calibration: the
calibration node says so and publishes nothing, the initializer holds every frame for want of a camera,
the registration never gets an initial pose or calibrated intrinsics; the segmentation (classical
baseline) masks every frame it receives.

Every frame is paired with its own exposure, none lost. This session showed what the phantoms did not: a
30 Hz cine of 512 x 512 frames sends up to 45 images in a ``--fast`` credit window (1.25 s of 120 Hz MoCap),
more than the image reader's history of 30 then: 0 to 15 of 96 images were lost between the fluoroscopy
replay and the sync, and a 48-deep segmentation queue overflowed by 4 with ``--processes``
(``fluo_common.ros.qos.IMAGE_BURST_DEPTH`` and ``fluo_segment.plugin.GRAPH_QUEUE_SIZE`` since). Real time
in one process still loses a few images at the sync (3-7 of 96 measured, counted as ``sync inputs`` and
exit status 1), a stall not yet understood; this test runs ``--fast``.
"""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from _graph_helpers import domain_id
from conftest import shared_file

pytestmark = pytest.mark.ros

C3D = "c3d/pyCGM_Movement_trial.c3d"
CINE = "dicom/XA_multiframe_96f_jpeg_rubo_0002.dcm"
FEMUR = "bone/femur_r_TLEM2.stl"
#: the first exposure, after the C3D's first frame (s)
FIRST_EXPOSURE_AFTER_S = 0.05

SESSION_YAML = """\
format: fluo-session/1
kind: walk
subject: PYCGM01
trial: movement
leg: left
view: lateral
sid_mm: 1000.0            # nominal: the cine does not say
pixel_spacing_mm: 0.3     # nominal: the cine does not say
files:
  c3d: trial.c3d
  fluoro: cine.dcm
  bone: femur.stl
  pulses: pulses.csv      # exposure times on the MoCap clock, instead of an analog channel
"""


@pytest.fixture(scope="module")
def real_session(shared_data, tmp_path_factory):
    from fluo_common.io.c3d import read_c3d
    from fluo_common.io.dicom import read_fluoro

    d = tmp_path_factory.mktemp("real") / "movement"
    d.mkdir()
    for rel, name in ((C3D, "trial.c3d"), (CINE, "cine.dcm"), (FEMUR, "femur.stl")):
        shutil.copy(shared_file(shared_data, rel), d / name)
    trial, cine = read_c3d(d / "trial.c3d"), read_fluoro(d / "cine.dcm")
    t0_s = trial.frame_times_ns()[0] / 1e9
    times_s = t0_s + FIRST_EXPOSURE_AFTER_S + np.arange(cine.n_frames) * (cine.frame_time_ms / 1000.0)
    (d / "pulses.csv").write_text("frame,time_s\n" + "".join(f"{i + 1},{t:.6f}\n" for i, t in enumerate(times_s)))
    (d / "session.yaml").write_text(SESSION_YAML)
    return d


@pytest.mark.timeout(180)
def test_real_files_replay_through_every_default_node(real_session, tmp_path):
    from fluo_common.io.c3d import read_c3d
    from fluo_common.io.pulses import session_pulse_times
    from fluo_common.session import load_session
    from fluo_mocap_bringup.cli.info import describe

    session = load_session(real_session)
    trial = read_c3d(session.c3d_path)
    exposures = session_pulse_times(session, trial)
    frame_ns = trial.frame_times_ns()
    assert (trial.point_rate_hz, trial.n_frames, trial.first_frame) == (120.0, 323, 694)
    assert exposures.size == 96
    inside = exposures <= frame_ns[-1]
    n_inside = int(inside.sum())
    assert n_inside == 80 and bool(inside[:n_inside].all())  # the last 16 exposures are after the C3D ends

    # fluo info says beforehand what the run will meet
    info = describe(real_session)
    assert info["pulses"]["source"] == "file" and info["pulses"]["count"] == 96
    assert info["files"]["fluoro"]["frames"] == 96 and info["files"]["c3d"]["point_rate_hz"] == 120.0
    assert any(w.startswith("16 of 96 exposure times in pulses.csv are outside the C3D's time range")
               for w in info["warnings"]), info["warnings"]

    out = _run(real_session, tmp_path)  # every default node, --fast
    assert out["roles"] == ["mocap_replay", "fluoro_replay", "sync", "calibration", "initializer", "segmentation",
                            "registration"]
    topics, lost = out["topics"], out["dropped_detail"]
    # the markers keep their own rate: every C3D frame, 1/120 s apart
    assert topics["/mocap/markers"] == trial.n_frames == 323
    mocap = out["nodes"]["mocap_replay"]
    assert mocap["frames"] == 323
    assert mocap["sim_duration_s"] == pytest.approx((323 - 1) / 120.0, abs=1e-6)
    # every exposure and every frame published; every frame paired with its own exposure (same index,
    # stamped with the CSV's time), reported unpaired, or counted lost on the way to the sync
    assert topics["/fluoro/image"] == topics["/fluoro/exposure"] == 96
    assert out["nodes"]["fluoro_replay"]["problems"] == []
    paired = [p[0] for p in out["pairs"]]
    assert all(p[1] == p[0] and p[2] == exposures[p[0]] for p in out["pairs"]), out["pairs"]
    assert lost == {} and out["dropped"] == 0  # nothing lost on the way (issue 17: 0-15 were, before)
    assert out["nodes"]["sync"]["received"]["/fluoro/image"] == 96
    assert sorted(paired) == list(range(96)) and out["unpaired_images"] == []
    assert not set(paired) & set(out["unpaired_images"])
    assert out["n_pairs"] == len(paired) > 0
    assert out["clock_offset_ms"] == pytest.approx((694 / 120.0 + FIRST_EXPOSURE_AFTER_S) * 1e3, abs=1e-3)
    assert out["clock_drift_ppm"] == pytest.approx(0.0, abs=1.0)
    # per topic: the pairs, a mask per pair (or counted lost); nothing from the stages that need a calibration
    assert topics["/sync/image"] == topics["/sync/markers"] == out["n_pairs"]
    assert topics["/segment/mask"] == out["n_pairs"] == 96
    assert topics["/fluoro/camera_info"] == 1
    for topic in ("/calib/camera_info", "/calib/camera", "/init/pose", "/register/pose", "/register/overlay"):
        assert topics[topic] == 0, topic
    assert out["dropped"] == sum(lost.values()) and out["executor_errors"] == []
    # the stated reasons
    cal = out["nodes"]["calibration"]
    assert any("no calibration (calibration.file in session.yaml)" in p for p in cal["problems"]), cal["problems"]
    init = out["nodes"]["initializer"]
    # the pairs after the C3D's end carry no marker and are refused; the others wait for a camera
    with_markers = sum(1 for i in paired if inside[i])
    assert init["camera"] is False and init["counts"]["frames_in"] == with_markers
    assert init["counts"].get("dropped_no_camera", 0) + init["pending"] == with_markers
    # every pair answered with its reason (issue 15: the runner counts a frame without one lost)
    reasons = init["answered_frames"]
    assert sorted(int(k) for k in reasons) == sorted(paired) and out["unanswered_frames"] == {}
    assert init["counts"]["refused"] == len(paired) - with_markers == 16
    assert all("no marker visible" in reasons[str(i)] for i in paired if not inside[i])
    reg = out["nodes"]["registration"]
    assert reg["images"] == out["n_pairs"] and reg["registered"] == 0
    assert [f["index"] for f in reg["never_ready"]] == sorted(paired)
    assert all("calibrated intrinsics (/calib/camera_info)" in f["waiting_for"] for f in reg["never_ready"])
    # measured 22-25 s of wall time on the 2-core development machine
    assert out["wall_s"] < 60.0
    print(f"real-file run: {topics['/mocap/markers']} marker frames at 120 Hz, {out['n_pairs']} of 96 frames paired, "
          f"{len(out['unpaired_images'])} unpaired, lost {lost or 'none'}; topics {topics}")


def _run(session, tmp) -> dict:
    """`fluo run SESSION --fast` in this process; exit status 1 exactly when frames were lost."""
    import json

    from fluo_mocap_bringup.ros.runner import main

    out = tmp / "summary.json"
    rc = main([str(session), "--quiet", "--fast", "--domain-id", str(domain_id()), "--summary-json", str(out),
               "--timeout", "120"])
    summary = json.loads(out.read_text())
    assert rc == (1 if summary["dropped"] else 0), (rc, summary["dropped_detail"])
    return summary
