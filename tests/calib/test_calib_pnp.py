"""PnP extrinsics and effective focal length on seeded synthetic boxes (thesis 2.1.3)."""

from __future__ import annotations

import numpy as np
import pytest

from fluo_calib.intrinsics import estimate_focal_length, intrinsics_from_fluoro, updated_sid_mm
from fluo_calib.pnp import check_configuration, solve_pnp
from fluo_calib.synthetic import box_markers, camera
from fluo_common.camera import project_points

POS_TOL_MM = 1.0  # deep box, 0.5 px noise: measured 0.786, 0.282, 0.496 mm (seeds 0, 1, 2)
ROT_TOL_DEG = 0.1  # the same: measured 0.062, 0.020, 0.035 deg
NOISE_PX = 0.5
EXACT_MM = 1e-9  # noise-free solutions: measured <= 4.2e-11 mm


def _obs(depth_mm, seed=0, n=12, noise=NOISE_PX, sid_mm=1300.0):
    intr, T = camera(sid_mm=sid_mm)
    m = box_markers(T, depth_mm=depth_mm, n=n, seed=seed)
    labels = list(m)
    P = np.array([m[k] for k in labels])
    p = project_points(P, intr, T) + np.random.default_rng(seed + 100).normal(0, noise, (len(P), 2))
    return intr, T, labels, P, p


def _errors(T_est, T_true):
    pos = float(np.linalg.norm(T_est.inverse().t_mm - T_true.inverse().t_mm))
    return pos, T_est.distance_to(T_true)[1]


def test_noise_free_pnp_is_exact_and_in_thesis_frame():
    intr, T, labels, P, p = _obs(300.0, noise=0.0)
    r = solve_pnp(P, p, intr, labels=labels)
    assert r.ok and r.T_cam_from_mocap.to_frame == "cam" and r.T_cam_from_mocap.from_frame == "mocap"
    pos, rot = _errors(r.T_cam_from_mocap, T)
    assert pos < EXACT_MM and rot < 1e-6  # measured 3.4e-13 mm, 0 deg (arccos resolves ~1e-6 deg)
    assert r.max_px < 1e-9 and set(r.per_marker()) == set(labels)  # measured 1.5e-12 px


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_deep_box_with_noisy_annotations_within_acceptance(seed):
    intr, T, labels, P, p = _obs(300.0, seed=seed)
    r = solve_pnp(P, p, intr, labels=labels)
    pos, rot = _errors(r.T_cam_from_mocap, T)
    assert pos < POS_TOL_MM and rot < ROT_TOL_DEG
    assert 0.3 < r.mean_px < 1.0  # measured 0.504, 0.623, 0.637 px


def test_shallow_box_is_worse_than_deep_box():
    """The thesis' 5 cm box (4.1): depth and focal length trade off, the position error grows."""
    deep = [_errors(solve_pnp(P, p, intr).T_cam_from_mocap, T)[0] for intr, T, _, P, p in
            (_obs(300.0, seed=s) for s in range(5))]
    shallow = [_errors(solve_pnp(P, p, intr).T_cam_from_mocap, T)[0] for intr, T, _, P, p in
               (_obs(50.0, seed=s) for s in range(5))]
    assert np.mean(shallow) > 4 * np.mean(deep)  # measured 2.29 vs 0.432 mm: 5.3 times


def test_robust_pnp_survives_one_wrong_correspondence():
    intr, T, labels, P, p = _obs(300.0, seed=3)
    p = p.copy()
    p[[4, 7]] = p[[7, 4]]  # two labels swapped = two wrong correspondences from one mistake
    plain = solve_pnp(P, p, intr, labels=labels)
    robust = solve_pnp(P, p, intr, labels=labels, robust=True)
    assert _errors(plain.T_cam_from_mocap, T)[0] > 150.0  # measured 333 mm
    pos, rot = _errors(robust.T_cam_from_mocap, T)
    assert pos < 1.0 and rot < 0.025  # measured 0.488 mm, 0.011 deg
    assert set(robust.rejected) == {labels[4], labels[7]}
    assert robust.errors_px[4] > 450 and robust.errors_px[7] > 450  # the culprits: measured 909, 911 px


def test_robust_single_outlier():
    intr, T, labels, P, p = _obs(300.0, seed=4)
    p = p.copy()
    p[2] += [35.0, -20.0]
    r = solve_pnp(P, p, intr, labels=labels, robust=True)
    assert r.rejected == [labels[2]]
    pos, rot = _errors(r.T_cam_from_mocap, T)
    assert pos < 0.2 and rot < 0.02  # measured 0.106 mm, 0.0105 deg


def test_bad_inputs_are_refused_with_reasons():
    intr, T, _labels, P, p = _obs(300.0)
    r = solve_pnp(P[:3], p[:3], intr)
    assert not r.ok and "at least 4" in r.reason and r.T_cam_from_mocap is None
    line = P[0] + np.outer(np.linspace(0, 1, 6), [10.0, 20.0, 5.0])
    r = solve_pnp(line, project_points(line, intr, T), intr)
    assert not r.ok and "collinear" in r.reason
    Pn = P.copy()
    Pn[0, 0] = np.nan
    assert "NaN" in check_configuration(Pn)
    with pytest.raises(ValueError, match="shape"):
        solve_pnp(P, p[:5], intr)


def test_four_and_five_points_work():
    intr, T, _labels, P, p = _obs(300.0, noise=0.0)
    for n in (4, 5):
        r = solve_pnp(P[:n], p[:n], intr)
        assert r.ok and _errors(r.T_cam_from_mocap, T)[0] < EXACT_MM  # measured 1.3e-12, 5.7e-13 mm


def test_planar_box_works():
    intr, T = camera()
    m = box_markers(T, depth_mm=0.0, n=8)
    P = np.array(list(m.values()))
    r = solve_pnp(P, project_points(P, intr, T), intr)
    assert r.ok and _errors(r.T_cam_from_mocap, T)[0] < EXACT_MM  # measured 4.2e-11 mm


def test_focal_estimate_recovers_3_percent_sid_error_on_deep_box():
    true_sid = 1300.0
    intr, T, _labels, P, p = _obs(400.0, seed=5, sid_mm=true_sid)
    nominal = intr.with_sid(sid_mm=true_sid * 1.03, pixel_spacing_mm=0.3)
    start = solve_pnp(P, p, nominal)
    # with the wrong focal length the source distance is off by about the focal error
    assert _errors(start.T_cam_from_mocap, T)[0] > 15.0  # measured 22.0 mm
    fe = estimate_focal_length(P, p, nominal, start.T_cam_from_mocap)
    assert fe.ok, fe.reason
    # measured: focal length and SID 0.28 % short, relative error 0.0329, source 2.47 mm off
    assert abs(fe.f_px / intr.fx_px - 1) < 0.0045
    assert abs(fe.sid_mm(0.3) - true_sid) / true_sid < 0.0045
    assert fe.relative_error == pytest.approx(0.03, abs=0.0045)
    assert _errors(fe.T_cam_from_mocap, T)[0] < 4.0


def test_focal_estimate_refused_on_shallow_box():
    intr, _T, _labels, P, p = _obs(50.0, seed=5)
    nominal = intr.with_sid(sid_mm=1339.0, pixel_spacing_mm=0.3)
    fe = estimate_focal_length(P, p, nominal, solve_pnp(P, p, nominal).T_cam_from_mocap)
    assert not fe.ok and "depth" in fe.reason and fe.f_std_px / fe.f_px > 0.01  # measured 0.0162


def test_sid_models_and_dicom_intrinsics():
    assert updated_sid_mm(1200.0, calib_nominal_sid_mm=1300.0, calib_true_sid_mm=1339.0) == pytest.approx(1236.0)
    assert updated_sid_mm(1200.0, calib_nominal_sid_mm=1300.0, calib_true_sid_mm=1339.0,
                          model="offset") == pytest.approx(1239.0)
    with pytest.raises(ValueError, match="offset"):
        updated_sid_mm(1.0, calib_nominal_sid_mm=1.0, calib_true_sid_mm=1.0, model="x")

    class S:
        rows, columns, sid_mm, pixel_spacing_mm = 100, 120, None, (0.3, 0.3)

    with pytest.raises(ValueError, match="unknown SID"):
        intrinsics_from_fluoro(S())
    i = intrinsics_from_fluoro(S(), sid_mm=1200.0)
    assert i.fx_px == pytest.approx(4000.0) and i.cx_px == pytest.approx(59.5) and i.height_px == 100
