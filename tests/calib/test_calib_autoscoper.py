"""Real X-ray camera calibrations (Autoscoper / XMALab "MayaCam 2.0") to the project's camera model
and back, exactly."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import shared_file

from fluo_calib.autoscoper import MayaCam, format_mayacam, parse_mayacam, read_mayacam, write_mayacam
from fluo_common.camera import T_cam_from_cam_cv, project_points

FILES = ["xray/calibration/xr_calib_left_knee_cam01.txt", "xray/calibration/xr_calib_left_knee_cam02.txt"]


@pytest.mark.parametrize("rel", FILES)
def test_real_calibration_round_trip_is_exact(shared_data, tmp_path, rel):
    path = shared_file(shared_data, rel)
    cam = read_mayacam(path)
    assert cam.intrinsics.width_px == 1760 and cam.intrinsics.height_px == 1760
    assert cam.T_cam_from_world.to_frame == "cam" and cam.T_cam_from_world.from_frame == "mocap"
    # numbers back bit for bit, and the text too
    out = write_mayacam(cam, tmp_path / "back.txt")
    assert out.read_text() == path.read_text()
    back = read_mayacam(out)
    assert np.array_equal(back.intrinsics.K, cam.intrinsics.K)
    assert np.array_equal(back.T_cam_from_world.as_matrix(), cam.T_cam_from_world.as_matrix())
    lines = path.read_text().splitlines()
    R_file = np.array([[float(v) for v in ln.split(",")] for ln in lines[9:12]])
    assert np.array_equal(cam.T_cam_cv_from_world.R, R_file)


@pytest.mark.parametrize("rel", FILES)
def test_real_calibration_projects_like_opencv(shared_data, rel):
    import cv2

    cam = read_mayacam(shared_file(shared_data, rel))
    T_cv = cam.T_cam_cv_from_world
    # points 50 mm around the world origin (the calibration volume) land inside the 1760 px image
    P = np.array([[0.0, 0.0, 0.0], [50.0, 0.0, 0.0], [0.0, 50.0, 0.0], [0.0, 0.0, 50.0]])
    ours = project_points(P, cam.intrinsics, cam.T_cam_from_world)
    ref, _ = cv2.projectPoints(P, cv2.Rodrigues(T_cv.R)[0], T_cv.t_mm, cam.intrinsics.K, np.zeros(5))
    assert np.allclose(ours, ref.reshape(-1, 2), atol=1e-9)
    assert np.all((ours > 0) & (ours < 1760))
    # the source is ~1.4 m from the world origin, in front of it along the beam (thesis y axis)
    assert 1200 < np.linalg.norm(cam.source_position_mm) < 1600
    assert cam.T_cam_from_world.apply([0.0, 0.0, 0.0])[1] > 0


def test_parse_errors_name_the_section():
    with pytest.raises(ValueError, match="section 'translation' is missing"):
        parse_mayacam("image size\n10,10\n\ncamera matrix\n1,0,5\n0,1,5\n0,0,1\n\nrotation\n1,0,0\n0,1,0\n0,0,1\n")
    with pytest.raises(ValueError, match="expected 3 numbers"):
        parse_mayacam("image size\n10,10\ncamera matrix\n1,0\n0,1,5\n0,0,1\nrotation\n1,0,0\n0,1,0\n0,0,1\n"
                      "translation\n1\n2\n3\n")
    with pytest.raises(ValueError, match="not a MayaCam"):
        parse_mayacam("-737.5,-514.9,94.3\n89.7,-2.0,-55.2\n")


def test_synthetic_camera_round_trip():
    from fluo_calib.synthetic import camera

    intr, T = camera()
    cam = MayaCam(intr, T)
    back = parse_mayacam(format_mayacam(cam))
    assert np.array_equal(back.T_cam_from_world.as_matrix(), T.as_matrix())
    assert back.intrinsics == intr
    assert np.array_equal((T_cam_from_cam_cv().inverse() @ T).R, cam.T_cam_cv_from_world.R)
