"""Temporal-sync assessment (thesis 2.1.2) on a synthetic pendulum with known timing."""

from __future__ import annotations

import numpy as np
import pytest

from fluo_calib.projection import projection_check
from fluo_calib.synthetic import camera, render_beads
from fluo_calib.temporal import (
    cross_correlate,
    fit_exposure_offset,
    normalise,
    pair_frames_to_pulses,
    timing_statistics,
    track_marker,
)
from fluo_common.camera import project_points
from fluo_common.markers import markers_at

MS = 1_000_000
OFFSET_TOL_MS = 0.3  # exposure offset fit: measured 0.236 ms mean error, tau off by 0.230 ms (jitter 0.2 ms SD)


def _pendulum(t_s):
    """Marker path (mm, MoCap frame): 650 mm pendulum swinging along x about a pivot at z = 1150."""
    th = np.radians(12.0) * np.cos(2 * np.pi * 0.62 * t_s + 0.4)
    return np.column_stack([650 * np.sin(th), 0 * th, 1150 - 650 * np.cos(th)])


def _session(latency_ms=0.5, jitter_ms=0.2, drift_ppm=40.0, n=60, seed=0):
    rng = np.random.default_rng(seed)
    mocap_t = np.arange(0, int((n / 15 + 1.0) * 100)) * 10 * MS + 3_000 * MS
    exp_t = mocap_t[0] + 400 * MS + np.round(np.arange(n) * (1e9 / 15)).astype(np.int64)
    pulses = exp_t + int(latency_ms * MS) + np.round(rng.normal(0, jitter_ms, n) * MS).astype(np.int64)
    fluoro_t = 10**15 + np.round((exp_t - exp_t[0]) * (1 + drift_ppm * 1e-6)).astype(np.int64)
    z_mocap = _pendulum((mocap_t - mocap_t[0]) / 1e9)
    z_exp = _pendulum((exp_t - mocap_t[0]) / 1e9)
    return mocap_t, exp_t, pulses, fluoro_t, z_mocap, z_exp


def test_pairing_survives_dropped_and_spurious_pulses_and_frames():
    _mocap_t, _exp_t, pulses, fluoro_t, *_ = _session()
    keep_p = np.ones(pulses.size, bool)
    keep_p[[0, 17]] = False  # the first pulse and another one dropped
    p = np.sort(np.concatenate([pulses[keep_p], [pulses[30] + 31 * MS]]))  # one spurious pulse
    keep_f = np.ones(fluoro_t.size, bool)
    keep_f[40] = False  # one frame dropped
    pf = pair_frames_to_pulses(fluoro_t[keep_f], p)
    fi = np.flatnonzero(keep_f)
    for k, i in enumerate(fi):
        if i in (0, 17):
            assert pf[k] == -1
        else:
            assert p[pf[k]] == pulses[i]


def test_timing_statistics_match_the_construction():
    _mocap_t, _exp_t, pulses, fluoro_t, *_ = _session(jitter_ms=0.0, drift_ppm=100.0)
    pf = pair_frames_to_pulses(fluoro_t, pulses)
    st = timing_statistics(fluoro_t, pulses, pf)
    # differences grow linearly with the drift: 100 ppm over 59/15 s = 0.39 ms at the end; a ramp over
    # k = 0..59 frames has mean 59/2 and SD sqrt(60 * 61 / 12) steps of 100 ppm / 15 s (measured to within
    # 1e-8 ms; the stamps are integer ns)
    step_ms = 100e-6 / 15 * 1e3
    assert st["timing_max_ms"] == pytest.approx(step_ms * 59, abs=1e-5)
    assert st["timing_mean_ms"] == pytest.approx(step_ms * 59 / 2, abs=1e-5)
    assert st["timing_signed_mean_ms"] == pytest.approx(-step_ms * 59 / 2, abs=1e-5)
    assert st["timing_sd_ms"] == pytest.approx(step_ms * np.sqrt(60 * 61 / 12), abs=1e-5)
    assert st["pairs"] == pulses.size
    with pytest.raises(ValueError, match="two frames"):
        timing_statistics(fluoro_t, pulses, -np.ones(pulses.size, int))


def test_cross_correlation_peaks_at_the_true_lag():
    mocap_t, exp_t, _pulses, _fluoro_t, z_mocap, _z_exp = _session(latency_ms=0.0, jitter_ms=0.0)
    for shift_ms in (0.0, 20.0, -30.0):
        # images taken shift_ms after their pulses
        h = _pendulum((exp_t + int(shift_ms * MS) - mocap_t[0]) / 1e9)[:, 2] * 2.0 + 5.0
        xc = cross_correlate(exp_t, h, mocap_t, z_mocap[:, 2])
        assert xc.peak_lag_ms == pytest.approx(shift_ms, abs=0.03)  # measured within 0.015 ms
        assert xc.peak_r > 0.999999 and xc.lags_ms.min() == -50 and xc.lags_ms.max() == 50  # measured 1 - 4e-8
    assert np.allclose(normalise(np.array([2.0, 4.0, 3.0])), [0, 1, 0.5])


def test_exposure_offset_fit_is_sub_millisecond():
    mocap_t, exp_t, pulses, _fluoro_t, z_mocap, z_exp = _session(latency_ms=0.5, jitter_ms=0.2)
    rng = np.random.default_rng(1)
    h = -(z_exp[:, 2] * 3.1 + rng.normal(0, 0.2, z_exp.shape[0]))  # image heights, opposite sign: fitted away
    tau, _rms = fit_exposure_offset(pulses, h, mocap_t, z_mocap[:, 2])
    est = pulses + round(tau * MS)
    assert np.mean(np.abs(est - exp_t)) / MS < OFFSET_TOL_MS
    assert tau == pytest.approx(-0.5, abs=OFFSET_TOL_MS)


def test_track_marker_and_projection_check_on_rendered_frames():
    intr, T = camera(width_px=512, height_px=512)
    aim = T.inverse().apply([0.0, 800.0, 0.0])
    t = np.arange(8) / 15.0
    path = aim + (_pendulum(t) - [0.0, 0.0, 500.0]) * 0.2
    frames = [render_beads(p[None], intr, T, seed=i) for i, p in enumerate(path)]
    tr = track_marker(frames, min_radius_px=6, max_radius_px=40)
    uv = project_points(path, intr, T)
    assert tr.found.all() and np.max(np.linalg.norm(tr.centres_px - uv, axis=1)) < 0.04  # measured 0.020
    assert np.allclose(tr.heights_px, -tr.centres_px[:, 1])
    # projection check: MoCap at 100 Hz, frames at their exposure instants
    mt = np.round(np.arange(0, 0.6, 0.01) * 1e9).astype(np.int64)
    traj = aim + (_pendulum(mt / 1e9) - [0.0, 0.0, 500.0]) * 0.2
    et = np.round(t * 1e9).astype(np.int64)
    assert np.allclose(markers_at(mt, traj[:, None], et)[:, 0], path, atol=0.008)  # measured 0.0036 mm
    rep = projection_check(lambda i: frames[i], range(8), range(8), et, mt, {"PEND": traj}, intr, T,
                           pixel_spacing_mm=0.3, sid_mm=1300.0)
    s = rep.summary()
    assert s["frames"] == 8 and s["error_px_mean"] < 0.025 and s["error_px_max"] < 0.04  # measured 0.0124, 0.0223
    assert s["error_mm_mean"] == pytest.approx(0.3 * s["error_px_mean"])
    assert s["error_mm_object_mean"] < s["error_mm_mean"]
