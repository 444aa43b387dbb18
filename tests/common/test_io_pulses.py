"""Exposure-pulse detection: synthetic pulses with finite rise time and noise, the fixture, bad channels."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import REPO_ROOT, shared_file

from fluo_common.io.c3d import read_c3d
from fluo_common.io.pulses import detect_pulses, pulse_levels, pulse_times_from_c3d

FIXTURE = REPO_ROOT / "bags" / "fixtures" / "tiny_walk.c3d"

#: recovered edge times must be within this fraction of a sample of the true 50 % crossing
TOL_SAMPLES = 0.1


def _pulse_train(edges_s, *, rate_hz=1000.0, seconds=3.0, rise_s=0.002, width_s=0.008, amp=5.0, base=0.3,
                 noise=0.03, seed=0):
    """Trapezoidal pulses whose rising edge crosses 50 % exactly at each of ``edges_s``."""
    t = np.arange(int(seconds * rate_hz)) / rate_hz
    x = np.zeros_like(t)
    for s in edges_s:
        x += np.clip((t - s) / rise_s + 0.5, 0, 1) - np.clip((t - s - width_s) / rise_s + 0.5, 0, 1)
    rng = np.random.default_rng(seed)
    return base + amp * x + rng.normal(0, noise, t.size)


def _edges(seed=0, n=40, fps=15.0, start=0.05):
    rng = np.random.default_rng(100 + seed)
    return start + np.arange(n) / fps + rng.uniform(0, 1e-3, n)  # sub-sample offsets everywhere


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("rate_hz", [1000.0, 2000.0])
def test_sub_sample_accuracy_with_rise_time_and_noise(seed, rate_hz):
    edges = _edges(seed)
    x = _pulse_train(edges, rate_hz=rate_hz, seed=seed)
    got = detect_pulses(x, rate_hz)
    assert got.dtype == np.int64
    assert got.size == edges.size
    err_samples = (got - np.round(edges * 1e9)) * rate_hz / 1e9
    assert np.abs(err_samples).max() < TOL_SAMPLES, err_samples


def test_t0_offset_is_exact_in_int64():
    edges = _edges()
    x = _pulse_train(edges)
    t0 = 1_715_941_800_123_456_789  # an epoch-scale start: no float rounding may touch it
    a = detect_pulses(x, 1000.0)
    b = detect_pulses(x, 1000.0, t0)
    assert np.array_equal(b - a, np.full(a.size, t0, dtype=np.int64))


def test_explicit_thresholds_and_levels():
    edges = _edges()
    x = _pulse_train(edges, amp=5.0, base=0.3)
    lo, hi, noise = pulse_levels(x)
    assert lo == pytest.approx(0.3, abs=0.02) and hi == pytest.approx(5.3, abs=0.02)
    assert noise == pytest.approx(0.03, rel=0.2)
    got = detect_pulses(x, 1000.0, high=3.8, low=1.8)  # mid level 2.8 = the 50 % level
    err = (got - np.round(edges * 1e9)) * 1000.0 / 1e9
    assert got.size == edges.size and np.abs(err).max() < TOL_SAMPLES


def test_negative_polarity():
    edges = _edges()
    x = _pulse_train(edges)
    got = detect_pulses(-x, 1000.0, polarity="negative")
    err = (got - np.round(edges * 1e9)) * 1000.0 / 1e9
    assert got.size == edges.size and np.abs(err).max() < TOL_SAMPLES


def test_hysteresis_ignores_noise_around_one_threshold():
    edges = _edges(n=10)
    x = _pulse_train(edges, noise=0.0)
    # ringing on the plateau dipping through the 50 % level but not below the low threshold
    for s in edges:
        k = round((s + 0.004) * 1000)
        x[k] = 2.4
    assert detect_pulses(x, 1000.0, min_spacing_s=0.0).size == edges.size


def test_min_spacing_drops_bounces():
    edges = _edges(n=10)
    bounce = edges + 0.012  # a second edge 12 ms after each real one (contact bounce)
    x = _pulse_train(np.sort(np.r_[edges, bounce]), width_s=0.004, noise=0.0)
    assert detect_pulses(x, 1000.0, min_spacing_s=0.0).size == 20
    got = detect_pulses(x, 1000.0)  # default 20 ms
    assert got.size == 10
    assert np.abs((got - np.round(edges * 1e9)) / 1e6).max() < 0.1


def test_signal_starting_inside_a_pulse_has_no_edge_for_it():
    edges = _edges(n=5)
    x = _pulse_train(np.r_[-0.003, edges], noise=0.0)  # already high at sample 0
    assert detect_pulses(x, 1000.0).size == 5


def test_active_low_without_polarity_gets_a_hint():
    x = _pulse_train(_edges(n=10))
    with pytest.raises(ValueError, match="polarity='negative'"):
        detect_pulses(-x, 1000.0)


def test_flat_channel_refused():
    with pytest.raises(ValueError, match="flat channel"):
        detect_pulses(np.full(1000, 0.7), 1000.0)


def test_noise_only_channel_refused():
    noise = np.random.default_rng(3).normal(0, 1, 5000)
    with pytest.raises(ValueError, match="flat channel: no pulse level stands out"):
        detect_pulses(noise, 1000.0)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"high": 3.0}, "both high and low"),
        ({"high": 1.0, "low": 2.0}, "must exceed"),
        ({"polarity": "up"}, "polarity must be one of positive, negative"),
        ({"min_spacing_s": -1.0}, "min_spacing_s"),
    ],
)
def test_bad_arguments(kwargs, match):
    x = _pulse_train(_edges(n=3))
    with pytest.raises(ValueError, match=match):
        detect_pulses(x, 1000.0, **kwargs)


def test_bad_signals():
    with pytest.raises(ValueError, match="rate_hz"):
        detect_pulses(np.arange(10.0), 0.0)
    with pytest.raises(ValueError, match="one-dimensional"):
        detect_pulses(np.zeros((3, 3)), 1000.0)
    with pytest.raises(ValueError, match="NaN"):
        detect_pulses(np.array([0.0, np.nan, 1.0]), 1000.0)


# --- from C3D ----------------------------------------------------------------------------------------------


def test_fixture_pulses_on_mocap_clock():
    tr = read_c3d(FIXTURE)
    got = pulse_times_from_c3d(tr, "XRAY_SYNC")
    truth = np.round((2.53 + np.arange(22) / 15.0) * 1e9).astype(np.int64)  # make_fixtures.py
    assert got.size == 22
    assert np.abs(got - truth).max() < TOL_SAMPLES * 1e6  # 1 kHz analog: a sample is 1 ms
    assert got[0] >= tr.frame_times_ns()[0] and got[-1] <= tr.frame_times_ns()[-1]


def test_unknown_pulse_channel_lists_channels():
    tr = read_c3d(FIXTURE)
    with pytest.raises(KeyError) as exc:
        pulse_times_from_c3d(tr, "SYNC")
    assert "no analog channel 'SYNC'" in str(exc.value)
    assert "XRAY_SYNC, FZ1" in str(exc.value)


def test_real_file_channels(shared_data):
    tr = read_c3d(shared_file(shared_data, "c3d/pyCGM_Movement_trial.c3d"))
    with pytest.raises(KeyError, match=r"Force\.Fx1"):
        pulse_times_from_c3d(tr, "XRAY_SYNC")
    # a real channel without pulses is refused with the file and the channel named
    with pytest.raises(ValueError, match=r"pyCGM_Movement_trial\.c3d: analog channel 'Raw.Pin 1': flat"):
        pulse_times_from_c3d(tr, "Raw.Pin 1")
