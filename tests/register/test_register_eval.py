"""``fluo eval register`` (issue 14): the strategy x metric table from a phantom session's calibration, and
each miss attributed to the metric or to the search by scoring the result and the truth the same way."""

from __future__ import annotations

import json

import numpy as np
import pytest
from _segment_helpers import make_calibrated_phantoms


@pytest.fixture(scope="module")
def walk(tmp_path_factory):
    root = tmp_path_factory.mktemp("reg_eval")
    (s,) = make_calibrated_phantoms([(root / "walk", ["--seed", "5", "--scale", "0.125", "--seconds", "0.8"])])
    return s


@pytest.fixture(scope="module")
def evaluated(walk, tmp_path_factory):
    from fluo_register.evaluate import main

    out = tmp_path_factory.mktemp("reg_eval_out")
    rc = main([str(walk), "--frames", "2", "--strategies", "reference,mocap_normal", "--metrics", "ncc",
               "--reference-starts", "2", "--json", "--out", str(out / "report.json"), "--plots", str(out)])
    assert rc == 0
    return json.loads((out / "report.json").read_text()), out


@pytest.mark.timeout(400)
def test_the_table_has_every_cell_with_its_counts(evaluated):
    report, out = evaluated
    assert report["strategies"] == ["reference", "mocap_normal"] and report["metrics"] == ["ncc"]
    assert report["frames"] == 2 and report["camera"]["file"].endswith("calibration.yaml")
    ref, moc = report["table"]["reference"]["ncc"], report["table"]["mocap_normal"]["ncc"]
    assert ref["registrations"] == 4 and moc["registrations"] == 2
    rows = report["registrations"]
    assert len(rows) == 6 and all(r["ok"] for r in rows)
    for cell, strategy in ((ref, "reference"), (moc, "mocap_normal")):
        mine = [r for r in rows if r["strategy"] == strategy]
        misses = [r for r in mine if not r["success"]]
        assert cell["success_rate"] == pytest.approx(1 - len(misses) / len(mine), abs=1e-4)
        # the acceptance band, from the errors themselves: in-plane 0.5 mm, out-of-plane 3 mm, rotations 1 deg
        strict = [max(abs(e[0]), abs(e[2])) <= 0.5 and abs(e[1]) <= 3.0 and max(map(abs, e[3:])) <= 1.0
                  for e in (r["error_knee"] for r in mine)]
        assert [r["strict"] for r in mine] == strict
        assert all(r["success"] for r, st in zip(mine, strict, strict=True) if st)  # strict is inside success
        assert cell["strict_rate"] == pytest.approx(sum(strict) / len(mine), abs=1e-4)
        assert sum(cell["failure_cause"].values()) == len(misses)
        for q in ("good", "check", "poor"):  # the successes among the results flagged q
            flagged = [r for r in mine if r["quality"] == q]
            assert cell["quality"][q] == len(flagged) and cell["success_by_quality"][q] == sum(
                r["success"] for r in flagged)
        held = [r for r in mine if r["truth_in_bounds"]]
        assert cell["truth_in_bounds"] == len(held)
        assert cell["success_truth_in_bounds"] == sum(r["success"] for r in held)
    # a Reference start lies within 6.2 mm / 4.2 deg of the truth, inside the Normal box
    assert ref["truth_in_bounds"] == 4
    assert (out / "register_errors.png").stat().st_size > 0 and (out / "register_summary.png").stat().st_size > 0


@pytest.mark.timeout(400)
def test_every_miss_names_its_cause_from_the_two_scores(evaluated):
    report, _ = evaluated
    for r in report["registrations"]:
        if r["success"]:
            assert "failure_cause" not in r
            continue
        assert np.isfinite(r["result_score_fine"]) and np.isfinite(r["truth_score_fine"])
        expected = "metric" if r["result_score_fine"] <= r["truth_score_fine"] else "search"
        assert r["failure_cause"] == expected
        # the search's own fine score and the re-scored result are the same cost of the same pose
        assert r["result_score_fine"] == pytest.approx(r["score"], abs=0.02)



@pytest.fixture(scope="module")
def realistic_walk(tmp_path_factory):
    """A realistic phantom: its principal point is off the image centre, which the box calibration does
    not estimate."""
    root = tmp_path_factory.mktemp("reg_eval_realistic")
    (s,) = make_calibrated_phantoms([(root / "walk", ["--difficulty", "realistic", "--seed", "5", "--scale", "0.25",
                                                      "--seconds", "0.5", "--one-leg"])])
    return s


@pytest.mark.timeout(400)
def test_the_answer_key_is_the_truth_in_the_lab_frame_and_the_calibration_floor_is_reported(realistic_walk):
    """The registration works in the calibrated camera; the truth is in the true one. Carried through
    the lab frame, the true pose projects in the calibrated camera close to where the true camera saw it;
    read as is, it is off by the calibration's principal-point error (the in-plane error the evaluation
    used to put on every frame); the projection-equivalent pose (a perfect registration) projects there
    exactly, and its distance from the answer key is the reported floor. Measured (seed 5, scale 0.25, two
    frames): 0.055 and 0.049 px carried, 1.17 px as is, 0.0016 and 0.0017 px for the projection-equivalent
    pose."""
    from fluo_common.camera import project_points
    from fluo_common.io.volume import read_volume
    from fluo_common.session import load_session
    from fluo_common.truth import load_truth
    from fluo_init.evaluate import lab_initial_poses
    from fluo_register.evaluate import _projection_equivalent, _truth_for_comparison
    from fluo_register.render import RenderModel

    session = load_session(realistic_walk)
    lab = lab_initial_poses(session)
    truth = load_truth(realistic_walk)
    acq = [int(k) for k in truth.frame_indices[:2]]
    K_true = truth.intrinsics
    K = lab.intrinsics
    if K.width_px != K_true.width_px:
        K = K.scaled(K_true.width_px / K.width_px)
    assert abs(K.cx_px - K_true.cx_px) + abs(K.cy_px - K_true.cy_px) > 0.5  # the case this is about
    vol = read_volume(session.bone_path)
    pts = vol.voxel_to_bone(np.argwhere(vol.data > 0.5)[::50].astype(float))
    centre = RenderModel.from_volume(vol).centre_mm
    key, camera_frame = _truth_for_comparison(session, acq, lab.T_cam_from_mocap, K, pts, centre)
    carried, as_is, best = [], [], []
    for i, k in enumerate(acq):
        raw = truth.T_cam_from_bone_at(i)
        seen = project_points(pts, K_true, raw)
        for out, T in ((carried, key[k]), (as_is, raw), (best, _projection_equivalent(pts, K_true, raw, K, key[k]))):
            out.append(float(np.mean(np.linalg.norm(project_points(pts, K, T) - seen, axis=1))))
    assert max(carried) < 0.08 and min(as_is) > 1.0 and max(best) < 0.005, (carried, as_is, best)
    assert camera_frame["error_vs_truth_mm"] > 0
    floor, read_as_is = camera_frame["floor_knee"], camera_frame["as_is_knee"]
    assert set(floor) == set(read_as_is) == {"x", "y", "z", "rx", "ry", "rz"}
    assert np.hypot(read_as_is["x"], read_as_is["z"]) > 3 * np.hypot(floor["x"], floor["z"]), camera_frame
    assert abs(camera_frame["focal_error_percent"]) < 0.01  # no SID error on this phantom


#: A perfect registration's depth error from the kept nominal SID, at most over the test walk's frames:
#: 1.362 mm measured (mean -0.49), in-plane at most 0.10 mm.
FLOOR_DEPTH_MM = 1.5


@pytest.fixture(scope="module")
def sid_error_walk(tmp_path_factory):
    """A realistic phantom whose true SID is 3 % longer than the nominal one its DICOM gives; its shallow
    calibration box does not estimate the focal length, so the lab's camera keeps the nominal SID."""
    root = tmp_path_factory.mktemp("reg_eval_sid")
    (s,) = make_calibrated_phantoms([(root / "walk", ["--difficulty", "realistic", "--seed", "5", "--scale", "0.25",
                                                      "--seconds", "0.5", "--one-leg", "--sid-error-pct", "3"])])
    return s


@pytest.mark.timeout(400)
def test_a_focal_error_is_scored_in_the_lab_frame_and_its_depth_share_reported_apart(sid_error_walk):
    """Issue 14: with ``--sid-error-pct`` the evaluation scores against the truth honestly and reports
    the depth error the focal error causes on its own. The box calibration keeps the nominal SID (focal
    -2.91 %) and its PnP moves the camera ~31 mm along the beam to fit the box; read in that camera the
    true pose would be ~32 mm off in depth, while a perfect registration's pose (the floor) is within
    tenths of a millimetre of the lab-frame truth near the box's depth. Measured (seed 5, 2 s walk, 20
    frames): floor depth -0.20 mm mean, 1.36 mm at most, as-is +31.85 mm; the registrations from MoCap
    starts 19 of 20, as without the error; this test's 0.5 s walk: floor depth -0.49 mm mean, 1.36 at most
    (docs/registration.md, "A focal-length error")."""
    from fluo_common.io.volume import read_volume
    from fluo_common.session import load_session
    from fluo_common.truth import load_truth
    from fluo_init.evaluate import lab_initial_poses
    from fluo_register.evaluate import _truth_for_comparison
    from fluo_register.render import RenderModel

    session = load_session(sid_error_walk)
    lab = lab_initial_poses(session)
    truth = load_truth(sid_error_walk)
    acq = [int(k) for k in truth.frame_indices]
    K = lab.intrinsics
    if K.width_px != truth.intrinsics.width_px:
        K = K.scaled(truth.intrinsics.width_px / K.width_px)
    vol = read_volume(session.bone_path)
    pts = vol.voxel_to_bone(np.argwhere(vol.data > 0.5)[::50].astype(float))
    _, camera_frame = _truth_for_comparison(session, acq, lab.T_cam_from_mocap, K, pts,
                                            RenderModel.from_volume(vol).centre_mm)
    assert camera_frame["focal_error_percent"] == pytest.approx(-100 * 0.03 / 1.03, abs=0.05), camera_frame
    assert camera_frame["error_vs_truth_mm"] > 20.0  # the camera moved to absorb the focal error
    assert camera_frame["as_is_knee"]["y"] > 20.0, camera_frame
    floor = camera_frame["floor_knee_max_abs"]
    assert floor["y"] < FLOOR_DEPTH_MM and max(floor["x"], floor["z"]) < 0.15, camera_frame


@pytest.fixture(scope="module")
def realistic_walk_two_legs(tmp_path_factory):
    root = tmp_path_factory.mktemp("reg_eval_guard")
    (s,) = make_calibrated_phantoms([(root / "walk", ["--difficulty", "realistic", "--seed", "5", "--scale", "0.25",
                                                      "--seconds", "1.0"])])
    return s


@pytest.mark.timeout(600)
def test_reference_accuracy_on_a_realistic_phantom_holds(realistic_walk_two_legs):
    """A guard on the search's accuracy (issue 14), NCC from the thesis's Reference starts, 4 frames x 3
    starts of a realistic phantom (both legs, cables, exposure blur), scored in the lab frame. Measured
    with this round's search: success 3/12, mean |error| x 1.15, z 0.34, depth 4.09 mm, rx 1.06 deg; the
    previous search (bounded six-DoF Powell, no probes) on the same starts: 1/12, x 2.70, z 3.37, depth
    11.9 mm, rx 5.8 deg. The bounds sit a little past the measured values (the search is deterministic,
    but a path of local line searches can move with the last bits of a floating-point sum)."""
    from fluo_register.evaluate import evaluate_session

    report, _ = evaluate_session(realistic_walk_two_legs, strategies=("reference",), metrics=("ncc",), frames=4,
                                 reference_starts=3, seed=0, progress=False)
    cell = report["table"]["reference"]["ncc"]
    e = cell["mean_abs_error_knee"]
    assert cell["registrations"] == 12
    assert cell["success_rate"] >= 2 / 12, cell
    assert e["x"] <= 1.5 and e["z"] <= 0.6 and e["y"] <= 5.5 and e["rx"] <= 1.5, e


@pytest.mark.timeout(400)
def test_exposure_smears_each_frame_by_its_mocap_motion(walk, tmp_path):
    """``--exposure-ms``: each frame's smear is its rotation centre's image velocity at the MoCap initial poses
    of its neighbours times the exposure (none below MetricConfig.smear_min_px, 2.5 px)."""
    from fluo_register.evaluate import main

    out = tmp_path / "smear.json"
    assert main([str(walk), "--frames", "3", "--strategies", "mocap_normal", "--metrics", "ncc", "--json",
                 "--exposure-ms", "60", "--out", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["exposure_ms"] == 60
    smears = [np.hypot(*r["smear_px"]) for r in report["registrations"]]
    assert len(smears) == 3 and all(s == 0 or s >= 2.5 for s in smears) and max(smears) > 0, smears
    assert main([str(walk), "--frames", "1", "--exposure-ms", "-1"]) == 2


@pytest.mark.timeout(400)
def test_reference_depth_from_the_mocap_pose_is_an_option_and_is_reported(walk, tmp_path):
    """``--reference-depth mocap``: the Reference registrations' depth prior pulls toward the frame's MoCap
    initial pose (``Registrar.register(depth_prior_from=...)``, tested in test_optimise); the default is the
    start's, the thesis's protocol, and the report says which."""
    from fluo_register.evaluate import evaluate_session

    common = dict(strategies=("reference",), metrics=("ncc",), frames=1, reference_starts=1, progress=False)
    start, rows_s = evaluate_session(walk, **common)
    mocap, rows_m = evaluate_session(walk, reference_depth="mocap", **common)
    assert start["reference_depth"] == "start" and mocap["reference_depth"] == "mocap"
    assert rows_s[0]["start_error_knee"] == rows_m[0]["start_error_knee"]  # the same start, another prior
    with pytest.raises(ValueError, match="--reference-depth"):
        evaluate_session(walk, reference_depth="truth", **common)


def test_the_corrected_start_leaves_its_own_frame_out_and_learns_from_good_results_only():
    """``mocap_corrected`` (stream.corrected_start): frame k's start is its initial pose corrected by the
    median rigid offset of the OTHER frames' first-pass results flagged good; with fewer than
    CORRECTION["min_pairs"] of them it is the initial pose itself."""
    from fluo_common.frames import BONE, CAM
    from fluo_common.transforms import RigidTransform
    from fluo_register.stream import CORRECTION, corrected_start

    C = RigidTransform.from_rotvec(np.radians([-7.0, -4.0, 0.0]), [9.0, 0.0, -2.0], to_frame=BONE, from_frame=BONE)
    truth = {k: RigidTransform.from_rotvec([0.0, 0.0, 1.5 + 0.02 * k], [5.0 * k, 1050.0, -30.0], to_frame=CAM,
                                           from_frame=BONE) for k in range(6)}
    init = {k: T @ C.inverse() for k, T in truth.items()}
    bad = RigidTransform.from_rotvec([0.0, 0.0, 0.0], [0.0, 40.0, 0.0], to_frame=BONE, from_frame=BONE)
    # frame 0's own result is far off, and so is frame 5's, flagged "check": neither may move the correction
    first = {k: (init[k], truth[k] @ bad if k in (0, 5) else truth[k], "check" if k == 5 else "good")
             for k in truth}
    T0, n = corrected_start(first, 0, init[0])
    assert n == 4  # frames 1-4: frame 0 is its own, frame 5 not good
    dt, dr = T0.distance_to(truth[0])
    assert dt < 1e-6 and dr < 1e-4  # arccos near a trace of 3 resolves about 1e-6 deg
    _, n1 = corrected_start(first, 1, init[1])
    assert n1 == 4  # frames 0, 2, 3, 4: frame 0's wrong result is one of four, and the median holds
    assert corrected_start(first, 1, init[1])[0].distance_to(truth[1])[0] < 1e-6
    few = {k: v for k, v in first.items() if k < CORRECTION["min_pairs"]}
    T_few, n_few = corrected_start(few, 0, init[0])
    assert n_few == CORRECTION["min_pairs"] - 1 and T_few is init[0]


@pytest.mark.timeout(400)
def test_mocap_corrected_runs_its_first_pass_and_reports_its_pairs(walk):
    """The second pass's rows carry how many first-pass results corrected each start; the first pass
    (MoCap-Normal) runs, and is noted, when it was not asked for."""
    from fluo_register.evaluate import evaluate_session
    from fluo_register.stream import CORRECTION

    report, rows = evaluate_session(walk, strategies=("mocap_corrected",), metrics=("ncc",), frames=4,
                                    progress=False)
    assert "mocap_normal run as the first pass of mocap_corrected" in report["notes"]
    first = {r["index"]: r for r in rows if r["strategy"] == "mocap_normal"}
    second = [r for r in rows if r["strategy"] == "mocap_corrected"]
    assert len(first) == 4 and [r["index"] for r in second] == sorted(first)
    for r in second:
        good_others = sum(q["quality"] in CORRECTION["quality"] for j, q in first.items() if j != r["index"])
        assert r["correction_pairs"] == good_others
        same = r["start_error_knee"] == first[r["index"]]["start_error_knee"]
        assert same is (good_others < CORRECTION["min_pairs"])
    assert report["table"]["mocap_corrected"]["ncc"]["registrations"] == 4


def test_a_recording_is_scored_against_the_same_answer_key(walk, tmp_path):
    """``--bag``: the graph's /register/pose scored with the evaluation's answer key and bands, the /init/pose
    it started from beside it; a frame with an initial pose and no registered pose is named. Here the bag
    holds the answer key itself as frame 0's registered pose (error 0), it moved 2 mm along x as frame 1's
    (a miss) and nothing for frame 2; the initial poses are the lab's MoCap poses."""
    from rclpy.serialization import serialize_message

    import fluo_common.ros  # noqa: F401  (AMENT_PREFIX_PATH for the message definitions)
    from fluo_common.io.volume import read_volume
    from fluo_common.ros.messages import transform_to_pose_msg
    from fluo_common.session import load_session
    from fluo_init.evaluate import lab_initial_poses
    from fluo_mocap_bringup.bag.schema import msg_definition, share_dirs_from_env
    from fluo_mocap_bringup.bag.writer import BagWriter, WriterConfig
    from fluo_register.evaluate import _errors, _truth_for_comparison, main
    from fluo_register.optimise import perturb
    from fluo_register.render import RenderModel

    session = load_session(walk)
    lab = lab_initial_poses(session)
    acq = [int(k) for k, e in zip(lab.acquisition_indices, lab.estimates, strict=True) if e.ok][:3]
    init = {int(k): e.T_cam_from_bone for k, e in zip(lab.acquisition_indices, lab.estimates, strict=True)}
    vol = read_volume(session.bone_path)
    centre = RenderModel.from_volume(vol).centre_mm
    pts = vol.voxel_to_bone(np.argwhere(vol.data > 0.5)[::50].astype(float))
    from fluo_common.io.dicom import read_fluoro

    series = read_fluoro(session.fluoro_path)
    K = lab.intrinsics.scaled(series.columns / lab.intrinsics.width_px)
    key, _ = _truth_for_comparison(session, acq, lab.T_cam_from_mocap, K, pts, centre)
    bag = tmp_path / "run.mcap"
    w = BagWriter(bag, WriterConfig())
    t = "geometry_msgs/msg/PoseStamped"
    for topic in ("/init/pose", "/register/pose"):
        w.add_topic(topic, t, msg_definition(t, share_dirs_from_env()))
    registered = {acq[0]: key[acq[0]], acq[1]: perturb(key[acq[1]], [2.0, 0, 0, 0, 0, 0], centre)}
    for k in acq:
        stamp = 1_000_000_000 + k * 66_666_667
        w.write("/init/pose", serialize_message(transform_to_pose_msg(init[k], stamp, index=k)), stamp)
        if k in registered:
            w.write("/register/pose", serialize_message(transform_to_pose_msg(registered[k], stamp, index=k)), stamp)
    w.close()
    out = tmp_path / "graph.json"
    assert main([str(walk), "--bag", str(bag), "--json", "--out", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["registered"] == 2 and report["initial_poses"] == 3
    assert report["not_registered"] == [acq[2]] and report["misses"] == [acq[1]]
    f0, f1 = report["frames"]
    assert max(map(abs, f0["error_knee"])) < 1e-3 and f0["success"] and f0["strict"]
    assert f1["error_knee"][0] == pytest.approx(2.0, abs=1e-3) and not f1["success"]
    assert report["register"]["success_rate"] == 0.5 and report["register"]["strict_rate"] == 0.5
    for f in (f0, f1):  # the initial poses' errors as the evaluation computes them
        expected = _errors(init[f["index"]], key[f["index"]], centre)["knee"]
        np.testing.assert_allclose(f["init_error_knee"], expected, atol=1e-3)
    empty = tmp_path / "empty.mcap"
    w = BagWriter(empty, WriterConfig())
    w.add_topic("/init/pose", t, msg_definition(t, share_dirs_from_env()))
    w.close()
    assert main([str(walk), "--bag", str(empty)]) == 2


@pytest.mark.timeout(400)
def test_the_depth_scan_starts_at_the_answer_key_and_reports_where_the_image_puts_depth(walk, tmp_path):
    """``--depth-scan``: per frame, the metric along the viewing ray at the answer key with the other five
    DoFs re-optimised; the minimum at offset 0 is at most the truth's own score (the search starts there),
    the vertex is the least-squares parabola's through the five minima, and the summary counts the rows."""
    from fluo_common.io.dicom import read_fluoro
    from fluo_common.session import load_session
    from fluo_init.evaluate import lab_initial_poses
    from fluo_register.evaluate import (
        DEPTH_SCAN_MM,
        _comparison_geometry,
        _truth_for_comparison,
        main,
        session_model,
    )
    from fluo_register.optimise import RegisterConfig, Registrar
    from fluo_register.stream import frame_metric_config

    out = tmp_path / "scan.json"
    assert main([str(walk), "--depth-scan", "--frames", "2", "--json", "--out", str(out)]) == 0  # gc, the default
    report = json.loads(out.read_text())
    rows = report["frames"]
    assert report["metric"] == "gc" and report["offsets_mm"] == list(DEPTH_SCAN_MM) and len(rows) == 2
    session = load_session(walk)
    lab = lab_initial_poses(session)
    series = read_fluoro(session.fluoro_path)
    pos = {int(k): i for i, k in enumerate(series.acquisition_indices)}
    acq = [r["index"] for r in rows]
    K, centre, points = _comparison_geometry(session, lab.intrinsics, series.frame(pos[acq[0]]).shape)
    key, _ = _truth_for_comparison(session, acq, lab.T_cam_from_mocap, K, points, centre)
    sm = session_model(session, "gc")
    reg = Registrar(sm.model, K, RegisterConfig(metric="gc"),
                    metric_config=frame_metric_config(float(np.mean(session.pixel_spacing_mm)), lab.intrinsics, K))
    for r in rows:
        truth_score = reg.score(reg.prepare(series.frame(pos[r["index"]])), sm.to_model(key[r["index"]]))
        assert r["costs"][2] <= truth_score + 1e-6, (r["costs"], truth_score)
        assert len(r["costs"]) == 5 and len(r["others"]) == 5 and all(len(o) == 5 for o in r["others"])
        a, b, _ = np.polyfit(DEPTH_SCAN_MM, r["costs"], 2)
        assert (r["vertex_mm"] is None) == (a <= 0)
        if a > 0:
            assert r["vertex_mm"] == pytest.approx(-b / (2 * a), abs=2e-3)
        assert not r["smeared"] and r["smear_px"] == [0.0, 0.0]
        assert r["best_offset_mm"] == DEPTH_SCAN_MM[int(np.argmin(r["costs"]))]
    s = report["summary"]
    assert s["all"]["n"] == 2 and s["sharp"]["n"] == 2 and s["smeared"]["n"] == 0
    assert s["all"]["no_minimum"] == sum(r["vertex_mm"] is None for r in rows)
    v = [r["vertex_mm"] for r in rows if r["vertex_mm"] is not None]
    if v:
        assert s["all"]["vertex_median_mm"] == pytest.approx(float(np.median(v)), abs=1e-3)
        assert s["all"]["within_3mm"] == sum(abs(x) <= 3.0 for x in v)
    assert main([str(walk), "--depth-scan", "--metrics", "sm", "--frames", "1"]) == 2


@pytest.mark.timeout(400)
def test_model_scale_scans_a_scaled_model_against_the_unscaled_answer_key(walk, tmp_path, capsys):
    """``--model-scale``: the depth scan (and the registrations) use the bone model that many times as large;
    the report and the table say so, and the vertex moves away from the source (a larger model looks
    nearer). Measured on this walk's first frame: -6.20 mm at 1, -0.96 mm at 1.005 (0.005 of the ~1,100 mm
    depth is 5.5 mm); a scale that is not positive is refused."""
    from fluo_register.evaluate import main

    vertex = {}
    for s in (1.0, 1.005):
        out = tmp_path / f"scan_{s}.json"
        assert main([str(walk), "--depth-scan", "--frames", "1", "--model-scale", str(s), "--out", str(out)]) == 0
        table = capsys.readouterr().out
        report = json.loads(out.read_text())
        assert report["model_scale"] == s
        assert ("scaled x1.005 (--model-scale)" in table) == (s != 1.0)
        vertex[s] = report["frames"][0]["vertex_mm"]
    assert vertex[1.005] - vertex[1.0] > 4.5, vertex  # measured 5.24
    assert main([str(walk), "--depth-scan", "--frames", "1", "--model-scale", "0"]) == 2
    assert "model scale must be a positive number" in capsys.readouterr().err
