"""``fluo register`` (fluo_register.cli, fluo_register.inputs): one phantom frame, rendered at its true pose
(--no-optimise) and registered from a perturbed start; bad inputs give exit 2 naming the file and field.

The phantom's truth is the answer key: the tests take the start pose and the comparison from it and
write a calibration file from the true camera (what ``fluo calibrate`` would give); the CLI never reads it.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from fluo_register.cli import main
from fluo_register.inputs import POSE_FORMAT, read_camera, read_start_pose

#: IoU of the --no-optimise silhouette with the truth mask of frame 0: measured 0.846 (the truth mask also
#: holds the shaft beyond the NIfTI's proximal end, ~1400 px the model cannot explain)
IOU_MIN = 0.83
#: Fraction of the silhouette's pixels inside the truth mask: measured 0.990 (outline pixels)
PRECISION_MIN = 0.98
#: The optimising path from a start ~3 mm / ~3 deg off the truth. What this file holds is the CLI's
#: contract (a result inside the bounds, better than the start by its own metric, every statistic
#: written); the optimiser's accuracy is tests/register/test_optimise.py's. Measured with the default GC
#: search: in-plane error at the rotation centre 0.06 mm (start 2.5 mm), depth 0.51 mm, 974 evaluations
#: (NCC before it: 0.26 mm, 0.19 mm, 481 evaluations with the earlier 3 x 3 x 3 probe grid; the NED search
#: before that: 2.8 mm in-plane, 35 mm in depth).
IN_PLANE_MAX_MM = 0.5


@pytest.fixture(scope="module")
def phantom(tmp_path_factory):
    """A phantom walk session, its calibration file (true camera) and the true pose of frame 0."""
    from _segment_helpers import make_phantoms

    from fluo_calib.calibration_file import Calibration, save_calibration
    from fluo_common.truth import load_truth

    root = tmp_path_factory.mktemp("register_cli")
    (session,) = make_phantoms([(root / "s", {"seed": 3, "scale": 0.25, "seconds": 0.5})])
    truth = load_truth(session)
    cal = save_calibration(Calibration(truth.intrinsics, truth.T_cam_from_mocap, truth.sid_nominal_mm,
                                       truth.sid_true_mm, (1.28, 1.28)), root / "calibration.yaml")
    start = root / "true_pose.json"
    start.write_text(json.dumps({"T_cam_from_bone": truth.T_cam_from_bone[0].tolist()}))
    return {"session": session, "truth": truth, "camera": cal, "start": start, "root": root}


def _args(ph, *extra, start=None):
    s = ph["session"]
    return [str(s / "fluoro"), "--bone", str(s / "bone" / "femur.nii.gz"), "--camera", str(ph["camera"]),
            "--start", str(start or ph["start"]), *extra]


def test_help_teaches_with_examples(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for text in ("--no-optimise", "T_world_from_bone", "MayaCam", "--voxel-size-mm", "examples:", "exit status",
                 "MONOCHROME1", "--bone-kind ct"):
        assert text in out


def test_no_optimise_silhouette_matches_the_truth_mask(phantom, tmp_path, capsys):
    sil, ov, out = tmp_path / "sil.png", tmp_path / "ov.png", tmp_path / "pose.json"
    rc = main(_args(phantom, "--no-optimise", "--silhouette", str(sil), "--overlay", str(ov), "--out", str(out)))
    assert rc == 0, capsys.readouterr().err
    mask = np.asarray(Image.open(sil)) > 0
    truth = phantom["truth"].mask(0)
    assert mask.shape == truth.shape
    iou = (mask & truth).sum() / (mask | truth).sum()
    precision = (mask & truth).sum() / mask.sum()
    assert iou >= IOU_MIN, f"IoU {iou:.3f}"
    assert precision >= PRECISION_MIN, f"precision {precision:.3f}"
    rgb = np.asarray(Image.open(ov))
    assert rgb.shape == (*truth.shape, 3)
    assert np.any(np.all(rgb == (0, 230, 0), axis=-1))  # the pose's outline, in green
    data = json.loads(out.read_text())
    assert data["registration"] == {"optimised": False}
    assert data["silhouette_px"] == int(mask.sum())


def test_output_json_round_trips_as_a_start_pose(phantom, tmp_path, capsys):
    out = tmp_path / "pose.json"
    assert main(_args(phantom, "--no-optimise", "--out", str(out))) == 0, capsys.readouterr().err
    data = json.loads(out.read_text())
    assert data["format"] == POSE_FORMAT and data["units"] == "mm" and data["world_frame"] == "mocap"
    cam = read_camera(phantom["camera"])
    T_true = phantom["truth"].T_cam_from_bone_at(0)
    back = read_start_pose(out, cam)  # both fields present: T_world_from_bone is used
    assert back.source_field == "T_world_from_bone"
    dt, dr = back.T_cam_from_bone.distance_to(T_true)
    assert dt < 1e-9 and dr < 1e-5  # arccos resolves ~1e-6 deg near 0
    np.testing.assert_allclose(np.asarray(data["T_cam_from_bone"]), T_true.as_matrix(), atol=1e-12)
    T_world = np.asarray(data["T_world_from_bone"])
    np.testing.assert_allclose(cam.T_cam_from_world.as_matrix() @ T_world, T_true.as_matrix(), atol=1e-9)
    assert len(data["pose6"]["values"]) == 6 and data["pose6"]["order"]
    # the output is itself a start: a second --no-optimise run writes the same pose
    out2 = tmp_path / "pose2.json"
    assert main(_args(phantom, "--no-optimise", "--out", str(out2), start=out)) == 0
    np.testing.assert_allclose(np.asarray(json.loads(out2.read_text())["T_cam_from_bone"]), T_true.as_matrix(),
                               atol=1e-9)


def test_a_pose_in_the_lab_frame_renders_in_another_camera(phantom, tmp_path, capsys):
    """``T_world_from_bone`` is camera independent: a MayaCam file of the same camera (exported from the
    calibration) renders the same silhouette as the calibration file itself."""
    from fluo_calib.autoscoper import MayaCam, write_mayacam

    cam = read_camera(phantom["camera"])
    maya = write_mayacam(MayaCam(cam.intrinsics, cam.T_cam_from_world), tmp_path / "cam.txt")
    out = tmp_path / "pose.json"
    assert main(_args(phantom, "--no-optimise", "--out", str(out))) == 0
    world_only = tmp_path / "world.json"
    world_only.write_text(json.dumps({"T_world_from_bone": json.loads(out.read_text())["T_world_from_bone"]}))
    s1, s2 = tmp_path / "a.png", tmp_path / "b.png"
    assert main(_args(phantom, "--no-optimise", "--silhouette", str(s1))) == 0
    args = _args(phantom, "--no-optimise", "--silhouette", str(s2), start=world_only)
    args[args.index("--camera") + 1] = str(maya)
    assert main(args) == 0, capsys.readouterr().err
    np.testing.assert_array_equal(np.asarray(Image.open(s1)), np.asarray(Image.open(s2)))


def _error(capsys, argv) -> str:
    rc = main(argv)
    err = capsys.readouterr().err
    assert rc == 2, err
    assert err.startswith("fluo register: error: ")
    return err


def test_a_missing_camera_names_the_file(phantom, tmp_path, capsys):
    args = _args(phantom, "--no-optimise")
    args[args.index("--camera") + 1] = str(tmp_path / "nowhere.yaml")
    assert "nowhere.yaml: no such camera file" in _error(capsys, args)


def test_a_camera_of_neither_format_is_refused(phantom, tmp_path, capsys):
    bad = tmp_path / "cam.yaml"
    bad.write_text("hello: world\n")
    args = _args(phantom, "--no-optimise")
    args[args.index("--camera") + 1] = str(bad)
    assert "cam.yaml: neither a fluo calibration file" in _error(capsys, args)


def test_a_broken_calibration_field_is_named(phantom, tmp_path, capsys):
    text = Path(phantom["camera"]).read_text().replace("fx_px:", "fx_pix:")
    bad = tmp_path / "calibration.yaml"
    bad.write_text(text)
    args = _args(phantom, "--no-optimise")
    args[args.index("--camera") + 1] = str(bad)
    err = _error(capsys, args)
    assert "calibration.yaml" in err and "intrinsics.fx_px" in err


def test_an_image_of_another_size_is_an_error_naming_both_sizes(phantom, tmp_path, capsys):
    small = tmp_path / "small.png"
    Image.fromarray(np.full((100, 120), 128, np.uint8)).save(small)
    args = _args(phantom, "--no-optimise")
    args[0] = str(small)
    err = _error(capsys, args)
    assert "small.png" in err and "120x100" in err and "324x332" in err and "never rescaled" in err


@pytest.mark.parametrize(("content", "field", "message"), [
    ("not json", None, "is not valid JSON"),
    ("[1, 2]", None, "must be a JSON object"),
    ("{}", "T_cam_from_bone", "is missing"),
    ('{"T_cam_from_bone": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]}', "T_cam_from_bone", "must be a 4x4 matrix"),
    ('{"T_cam_from_bone": [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}', "T_cam_from_bone",
     "is not a rigid transform"),
    ('{"T_world_from_bone": "identity"}', "T_world_from_bone", "4x4 matrix"),
    ('{"units": "m", "T_cam_from_bone": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}', "units",
     "must be 'mm'"),
])
def test_a_bad_pose_json_names_the_file_and_field(phantom, tmp_path, capsys, content, field, message):
    bad = tmp_path / "start.json"
    bad.write_text(content)
    err = _error(capsys, _args(phantom, "--no-optimise", start=bad))
    assert "start.json" in err and message in err
    if field:
        assert f"field '{field}'" in err


def test_a_pose_that_puts_the_bone_out_of_view_is_refused(phantom, tmp_path, capsys):
    behind = tmp_path / "behind.json"
    behind.write_text(json.dumps({"T_cam_from_bone": np.diag([1.0, 1.0, 1.0, 1.0]).tolist()}))
    err = _error(capsys, _args(phantom, "--no-optimise", start=behind))
    assert "behind.json: field 'T_cam_from_bone'" in err and "outside" in err


def test_a_ct_without_its_kind_is_refused(phantom, tmp_path, capsys):
    import nibabel as nib

    ct = tmp_path / "ct.nii.gz"
    nib.save(nib.Nifti1Image(np.full((8, 8, 8), 1200, np.int16), np.eye(4)), ct)
    args = _args(phantom, "--no-optimise")
    args[args.index("--bone") + 1] = str(ct)
    err = _error(capsys, args)
    assert "ct.nii.gz: field 'bone kind'" in err and "--bone-kind ct" in err


def test_sm_needs_a_mask(phantom, capsys):
    assert "--metric sm" in _error(capsys, _args(phantom, "--metric", "sm"))
    assert "--metric sm" in _error(capsys, _args(phantom, "--metric", "ncc+sm"))  # in a sum too


def test_a_metric_sum_is_taken_and_an_unknown_metric_is_named(phantom, capsys):
    from fluo_register.cli import build_parser

    assert build_parser().parse_args(_args(phantom, "--metric", "ncc+ned")).metric == "ncc+ned"
    with pytest.raises(SystemExit):
        build_parser().parse_args(_args(phantom, "--metric", "ncc+nce"))
    err = capsys.readouterr().err
    assert "unknown metric 'ncc+nce'" in err and "wems, ned, sm, ncc" in err


def test_registration_from_a_perturbed_start(phantom, tmp_path, capsys):
    """The optimising path: start 3 mm / 3 deg off the truth; the result is written with its statistics
    and lands near the truth in the image plane."""
    from fluo_register.inputs import read_bone_model
    from fluo_register.optimise import BOUNDS, RegisterConfig, perturb

    s = phantom["session"]
    model, _ = read_bone_model(s / "bone" / "femur.nii.gz")
    T_true = phantom["truth"].T_cam_from_bone_at(0)
    start = tmp_path / "start.json"
    T_start = perturb(T_true, [2.0, 1.5, -1.5, 2.0, -1.5, 1.5], model.centre_mm)
    start.write_text(json.dumps({"T_cam_from_bone": T_start.as_matrix().tolist()}))
    out, ov = tmp_path / "reg.json", tmp_path / "reg.png"
    rc = main(_args(phantom, "--out", str(out), "--overlay", str(ov), start=start))
    assert rc == 0, capsys.readouterr().err
    data = json.loads(out.read_text())
    reg = data["registration"]
    assert reg["optimised"] and reg["ok"] and reg["metric"] == RegisterConfig.metric and reg["bounds"] == "normal"
    assert reg["n_evals"] > 0 and reg["time_s"] > 0 and reg["quality"] in ("good", "check", "poor")
    assert reg["metric_pixel_mm"] == pytest.approx(1.28)  # the calibration file's pixel spacing
    assert isinstance(reg["on_bound"], list) and "score" in reg and "quality_basis" in reg
    assert reg["score"] <= reg["quality_basis"]["start_score"]
    x = np.array([reg["x_mm_deg"][k] for k in ("tx", "ty", "tz", "rx", "ry", "rz")])
    assert np.all(np.abs(x) <= BOUNDS["normal"].as_array() + 1e-9)
    T = read_start_pose(out, read_camera(phantom["camera"])).T_cam_from_bone
    np.testing.assert_allclose(T.as_matrix(), perturb(T_start, x, model.centre_mm).as_matrix(), atol=1e-3)
    d = T.apply(model.centre_mm) - T_true.apply(model.centre_mm)
    print(f"\nin-plane {np.hypot(d[0], d[2]):.2f} mm, depth {d[1]:+.2f} mm, {reg['n_evals']} evaluations")
    assert np.hypot(d[0], d[2]) <= IN_PLANE_MAX_MM, f"in-plane error {d}"
    rgb = np.asarray(Image.open(ov))
    assert np.any(np.all(rgb == (255, 0, 255), axis=-1))  # the start's outline, in magenta
