"""The real wrist case: Autoscoper's distal radius CT, radiograph .0099 and camera cam01 through
``fluo register`` (docs/registration.md, "The wrist case").

The hand-aligned start pose is ``tests/register/data/wrist_radius_start.json``; the image, the CT and the
camera stay in ``../shared/data`` (skipped with the reason when absent, failed under ``CI=true``).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import shared_file
from PIL import Image
from scipy.spatial.transform import Rotation

from fluo_register.cli import main

DATA = Path(__file__).parent / "data"
START = DATA / "wrist_radius_start.json"
IMAGE = "xray/wrist/xr_rad_uln_cam01_UND.0099.tif"
CT = "xray/wrist_volumes/rad_dcm_cropped.tif"
CAMERA = "xray/calibration/xr_calib_wrist_cam01.txt"
#: Autoscoper's sample wrist configuration ("VoxelSize 0.39625 0.39625 0.625", "VolumeFlip 0 0 0").
VOXEL_MM = ("0.39625", "0.39625", "0.625")
#: The CT stores HU + 1024 (12 bits, 0..4095; soft tissue already masked to 0): water is 1024, and only
#: bone's attenuation above water makes the radiograph's contrast (docs/registration.md).
CT_THRESHOLD = "1024"
#: Metric pixel size used by every wrist run, so that their costs compare (the CLI's rule, 1.3 depth / f
#: rounded, gives 0.22 at the hand start).
PIXEL_MM = "0.22"

#: The start pose's silhouette: measured 36,345 px of the 1760 x 1760 image.
SILHOUETTE_PX = (33_000, 40_000)
#: Bone is darker than the soft tissue around it: mean grey in a 12 px ring around the start silhouette
#: minus the mean inside, measured 18.2 (uint8); 3.6 and 11.1 with the bone moved 5 mm left / right.
DARKER_BY_MIN = 15.0


@pytest.fixture(scope="module")
def wrist(shared_data):
    return {"image": shared_file(shared_data, IMAGE), "ct": shared_file(shared_data, CT),
            "camera": shared_file(shared_data, CAMERA)}


def _args(w, start, *extra):
    return [str(w["image"]), "--bone", str(w["ct"]), "--voxel-size-mm", *VOXEL_MM, "--bone-kind", "ct",
            "--threshold", CT_THRESHOLD, "--camera", str(w["camera"]), "--start", str(start), *extra]


def _hand_pose(h: dict) -> np.ndarray:
    """The documented hand alignment (docs/registration.md, "The wrist case", step 5) as a 4x4.

    The CT's shaft axis ``A`` (proximal) goes to image-down (camera -z) with the bone's i axis kept as
    close to camera x as that allows; the bone turns ``roll`` about ``A`` first; the shaft point ``C``
    goes to the image point ``(u, v)`` at depth ``depth`` (camera y).
    """
    fx, fy, cx, cy = 6167.35342293, 6165.63244754, 803.741292437, 865.698104164  # the camera file's K
    A = np.asarray(h["shaft_axis_bone"], float)
    A /= np.linalg.norm(A)
    C = np.asarray(h["shaft_point_bone_mm"], float)
    e1 = np.array([1.0, 0.0, 0.0]) - A[0] * A
    e1 /= np.linalg.norm(e1)
    align = np.diag([1.0, -1.0, -1.0]) @ np.column_stack([e1, np.cross(A, e1), A]).T
    R = (Rotation.from_euler("y", h["tilt_in_plane_deg"], degrees=True).as_matrix()
         @ Rotation.from_euler("x", h["tilt_out_of_plane_deg"], degrees=True).as_matrix() @ align
         @ Rotation.from_rotvec(np.radians(h["roll_about_shaft_deg"]) * A).as_matrix())
    (u, v), d = h["shaft_point_image_px"], h["depth_mm"]
    M = np.eye(4)
    M[:3, :3] = R
    M[:3, 3] = np.array([(u - cx) * d / fx, d, -(v - cy) * d / fy]) - R @ C
    return M


def test_start_pose_file_is_the_documented_hand_alignment(wrist):
    from fluo_register.inputs import read_camera

    data = json.loads(START.read_text())
    M = np.asarray(data["T_cam_from_bone"])
    np.testing.assert_allclose(M, _hand_pose(data["hand_alignment"]), atol=1e-6)
    cam = read_camera(wrist["camera"])
    np.testing.assert_allclose(cam.T_cam_from_world.as_matrix() @ np.asarray(data["T_world_from_bone"]), M,
                               atol=1e-6)


def test_radiograph_is_used_as_stored(wrist):
    from fluo_register.inputs import read_radiograph

    r = read_radiograph(wrist["image"])
    assert r.storage == "BlackIsZero" and not r.inverted and r.shape == (1760, 1760)
    # white (255) unexposed-by-tissue background inside the field of view, bone darker
    assert np.median(r.pixels) > 200
    flipped = read_radiograph(wrist["image"], invert=True)
    assert flipped.inverted
    np.testing.assert_array_equal(flipped.pixels, 255.0 - r.pixels)


def test_hand_start_renders_over_the_dark_radius(wrist, tmp_path, capsys):
    sil, ov, out = tmp_path / "sil.png", tmp_path / "ov.png", tmp_path / "pose.json"
    rc = main(_args(wrist, START, "--no-optimise", "--silhouette", str(sil), "--overlay", str(ov), "--crop",
                    "--out", str(out)))
    assert rc == 0, capsys.readouterr().err
    mask = np.asarray(Image.open(sil)) > 0
    assert mask.shape == (1760, 1760)
    assert SILHOUETTE_PX[0] <= mask.sum() <= SILHOUETTE_PX[1], mask.sum()
    img = np.asarray(Image.open(wrist["image"]), dtype=float)
    assert _darker_by(img, mask) >= DARKER_BY_MIN
    data = json.loads(out.read_text())
    assert data["world_frame"] == "world" and data["start"]["field"] == "T_world_from_bone"
    assert data["bone"]["shape"] == [68, 86, 128] and data["bone"]["kind"] == "ct"
    rgb = np.asarray(Image.open(ov))
    assert rgb.ndim == 3 and rgb.shape[0] < 1760  # cropped to the bone's surroundings


def _darker_by(img: np.ndarray, mask: np.ndarray) -> float:
    from scipy import ndimage

    ring = ndimage.binary_dilation(mask, iterations=12) & ~mask
    return float(img[ring].mean() - img[mask].mean())


def test_hand_start_is_where_the_bone_is_darkest_across(wrist):
    """The horizontal placement (the best-defined part of the hand alignment): moving the bone 5 mm to
    either side makes its silhouette less dark against its surroundings."""
    from fluo_register.inputs import read_bone_model, read_camera, read_start_pose
    from fluo_register.optimise import perturb
    from fluo_register.overlay import silhouette_mask

    cam = read_camera(wrist["camera"])
    model, _ = read_bone_model(wrist["ct"], kind="ct", threshold=float(CT_THRESHOLD),
                               voxel_size_mm=tuple(float(v) for v in VOXEL_MM))
    T = read_start_pose(START, cam).T_cam_from_bone
    img = np.asarray(Image.open(wrist["image"]), dtype=float)
    at = _darker_by(img, silhouette_mask(model, T, cam.intrinsics))
    for dx in (-5.0, 5.0):
        moved = perturb(T, [dx, 0, 0, 0, 0, 0], model.centre_mm)
        assert _darker_by(img, silhouette_mask(model, moved, cam.intrinsics)) < at - 5.0, dx


#: Perturbations of the reference pose, uniform in +-5 mm (camera axes) and +-4 deg (bone axes), seed 14.
N_STARTS = 5
#: "Back to the same pose": the bone's voxels reproject within this mean distance of the reference's
#: (1 px = 0.17 mm at the radius), the rotation within 1.2 deg, the rotation centre's depth within 3.5 mm:
#: just past what was measured (below), well inside the thesis's success band (2 deg).
CONVERGED_REPROJ_PX = 1.0
CONVERGED_ROTATION_DEG = 1.2
CONVERGED_DEPTH_MM = 3.5


#: The settings of the convergence run (docs/registration.md, "The wrist case"): gradient correlation and four
#: tilt kicks of 3 deg (five searches a run). With NCC and no kicks 2 of 5 starts converged (3.2-5.6 deg
#: off: a valley in the out-of-plane tilts); with NCC and the kicks 5 of 5 within 1.62 deg; with GC and the
#: kicks 5 of 5 within 0.72 deg (0.1-0.5 px, depth within 2.4 mm; 150-200 s a run on one core).
CONVERGENCE_ARGS = ("--metric", "gc", "--tilt-kick-deg", "3")


@pytest.mark.slow
@pytest.mark.timeout(3600)
def test_registration_converges_from_perturbed_starts(wrist, tmp_path, capsys):
    """Register from the hand start (the reference), then from five starts within +-5 mm / +-4 deg of it;
    every run must come back to the reference (measured: 0.1-0.5 px, 0.15-0.72 deg, depth within 2.4 mm)."""
    from fluo_common.camera import project_points
    from fluo_register.inputs import read_bone_model, read_camera, read_start_pose, write_json
    from fluo_register.optimise import perturb

    cam = read_camera(wrist["camera"])
    model, _ = read_bone_model(wrist["ct"], kind="ct", threshold=float(CT_THRESHOLD),
                               voxel_size_mm=tuple(float(v) for v in VOXEL_MM))
    ref_json = tmp_path / "ref.json"
    assert main(_args(wrist, START, "--pixel-mm", PIXEL_MM, *CONVERGENCE_ARGS, "--out", str(ref_json))) == 0
    ref = read_start_pose(ref_json, cam).T_cam_from_bone
    pts = model.levels[2].points_mm
    uv_ref = project_points(pts, cam.intrinsics, ref)
    rng = np.random.default_rng(14)
    xs = np.hstack([rng.uniform(-5, 5, (N_STARTS, 3)), rng.uniform(-4, 4, (N_STARTS, 3))])
    misses = []
    for k, x in enumerate(xs):
        start = write_json(tmp_path / f"start{k}.json",
                           {"T_cam_from_bone": perturb(ref, x, model.centre_mm).as_matrix().tolist()})
        out = tmp_path / f"out{k}.json"
        assert main(_args(wrist, start, "--pixel-mm", PIXEL_MM, *CONVERGENCE_ARGS, "--out", str(out))) == 0, \
            capsys.readouterr().err
        T = read_start_pose(out, cam).T_cam_from_bone
        depth = (T.apply(model.centre_mm) - ref.apply(model.centre_mm))[1]
        reproj = float(np.linalg.norm(project_points(pts, cam.intrinsics, T) - uv_ref, axis=1).mean())
        rot = T.distance_to(ref)[1]
        if reproj > CONVERGED_REPROJ_PX or rot > CONVERGED_ROTATION_DEG or abs(depth) > CONVERGED_DEPTH_MM:
            misses.append(f"start {k}: {reproj:.1f} px, {rot:.1f} deg, depth {depth:+.1f} mm")
    assert not misses, "; ".join(misses)
