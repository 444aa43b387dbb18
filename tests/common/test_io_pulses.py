"""Exposure-pulse detection: synthetic pulses with finite rise time and noise, the fixture, bad channels."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import REPO_ROOT, shared_file

from fluo_common.io.c3d import read_c3d
from fluo_common.io.pulses import (
    PulseCsvError,
    detect_pulses,
    pulse_levels,
    pulse_times_from_c3d,
    read_pulse_csv,
    session_pulse_times,
)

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


# --- a pulse CSV file (files.pulses) and the session's source -----------------------------------------------


def _csv(tmp_path, text: str):
    p = tmp_path / "pulses.csv"
    p.write_text(text)
    return p


def test_pulse_csv_reads_seconds_to_exact_ns(tmp_path):
    p = _csv(tmp_path, "# exposure log of the X-ray system\nframe,time_s,note\n1,2.530000001,first\n"
                       "2, 2.596667 ,\n\n3,1234567.123456789,x\n")
    got = read_pulse_csv(p)
    assert got.dtype == np.int64
    assert got.tolist() == [2_530_000_001, 2_596_667_000, 1_234_567_123_456_789]


@pytest.mark.parametrize(
    ("text", "line", "message"),
    [
        ("time_s\n2.5\nabc\n", 3, "time_s must be a finite number of seconds, got 'abc'"),
        ("time_s\n2.5\nnan\n", 3, "got 'nan'"),
        ("time_s,frame\n2.5,1\n,2\n", 3, "got ''"),
        ("frame,t\n1,2.5\n", 1, "the header row must name a column 'time_s'"),
        ("time_s\n2.5\n2.6\n2.55\n", 4, "2.55 is earlier than the time on line 3"),
        ("time_s\n2.5\n2.5\n", 3, "2.5 repeats the time on line 2"),
    ],
)
def test_bad_pulse_csv_names_the_file_and_the_line(tmp_path, text, line, message):
    p = _csv(tmp_path, text)
    with pytest.raises(PulseCsvError) as exc:
        read_pulse_csv(p)
    assert isinstance(exc.value, ValueError)
    assert f"{p}: line {line}: " in str(exc.value) and message in str(exc.value), str(exc.value)


def test_empty_pulse_csv_refused(tmp_path):
    with pytest.raises(PulseCsvError, match="empty pulse file"):
        read_pulse_csv(_csv(tmp_path, "\n# nothing\n"))
    with pytest.raises(PulseCsvError, match="no exposure times below the header row"):
        read_pulse_csv(_csv(tmp_path, "time_s\n"))
    with pytest.raises(PulseCsvError, match="cannot read the pulse file"):
        read_pulse_csv(tmp_path / "absent.csv")


def _session(tmp_path, **fields):
    import yaml

    from fluo_common.session import load_session

    raw = yaml.safe_load((REPO_ROOT / "bags" / "fixtures" / "session" / "session.yaml").read_text())
    raw["files"] = {k: str((REPO_ROOT / "bags" / "fixtures" / "session" / v).resolve())
                    for k, v in raw["files"].items()}
    for key, value in fields.items():
        if key == "pulses":
            del raw["pulse_channel"]
            raw["files"]["pulses"] = value
        else:
            raw[key] = value
    (tmp_path / "session.yaml").write_text(yaml.safe_dump(raw))
    return load_session(tmp_path)


def test_session_pulse_times_from_either_source(tmp_path):
    tr = read_c3d(FIXTURE)
    from_channel = session_pulse_times(_session(tmp_path), tr)
    assert np.array_equal(from_channel, pulse_times_from_c3d(tr, "XRAY_SYNC"))
    assert np.array_equal(session_pulse_times(_session(tmp_path)), from_channel)  # reads the C3D itself
    _csv(tmp_path, "time_s\n" + "".join(f"{t / 1e9:.9f}\n" for t in from_channel))
    s = _session(tmp_path, pulses="pulses.csv")
    assert np.array_equal(session_pulse_times(s, tr), from_channel)
    with pytest.raises(ValueError, match="a polarity applies to an analog pulse channel only"):
        session_pulse_times(s, tr, polarity="negative")
    # an explicit channel overrides the file (fluo info --pulse-channel)
    assert np.array_equal(session_pulse_times(s, tr, channel="XRAY_SYNC"), from_channel)


def test_session_pulse_polarity_reaches_the_detector(tmp_path):
    tr = read_c3d(FIXTURE)
    inverted = tr.analog_channel("XRAY_SYNC")
    inverted = float(inverted.max()) - inverted
    s = _session(tmp_path, pulse_polarity="negative")
    want = pulse_times_from_c3d(tr, "XRAY_SYNC")
    got = detect_pulses(inverted, float(tr.analog_rate_hz), int(tr.analog_times_ns()[0]), polarity=s.pulse_polarity)
    assert np.array_equal(got, want)
    assert s.pulse_source == "C3D channel 'XRAY_SYNC' (negative)"
    # the fixture's active-high pulses read as active-low: refused, not the pulses' ends 8 ms late
    with pytest.raises(ValueError, match=r"tiny_walk\.c3d: analog channel 'XRAY_SYNC': the signal is at its "
                                         r"pulse level for \d+ % .* set polarity='positive'"):
        session_pulse_times(s, tr)


def test_wrong_polarity_is_refused_not_shifted_by_the_pulse_width():
    x = _pulse_train(_edges(n=20), width_s=0.008)
    with pytest.raises(ValueError, match="set polarity='negative'"):
        detect_pulses(float(x.max()) - x, 1000.0)
    with pytest.raises(ValueError, match="set polarity='positive'"):
        detect_pulses(x, 1000.0, polarity="negative")
    # given thresholds are taken as they are
    assert detect_pulses(x, 1000.0, polarity="negative", high=2.0, low=4.0).size == 20
