"""Pairing on phantom sessions read from their files (readers + the ROS-free pairing core), several seeds,
with 5 % dropped pulses, 5 % spurious pulses and 3 % dropped frames: every pair as the truth says, every
gap reported."""

from __future__ import annotations

import numpy as np
import pytest

from fluo_common.io.c3d import read_c3d
from fluo_common.io.dicom import read_fluoro
from fluo_common.io.pulses import pulse_times_from_c3d
from fluo_common.session import load_session
from fluo_common.truth import load_truth
from fluo_mocap_bringup.phantom.config import PhantomConfig
from fluo_mocap_bringup.phantom.generator import generate
from fluo_mocap_bringup.sync import pair_offline

# |estimated - true| clock drift (ppm) measured per seed: 4 s of pulses with 0.2 ms jitter fix the drift
# only to tens of ppm (the phantom's drift is 40 ppm)
DRIFT_ERROR_PPM = {0: 22.5, 1: 4.7, 2: 30.0, 5: 14.3, 8: 0.5, 11: 33.4}


@pytest.mark.parametrize("seed", sorted(DRIFT_ERROR_PPM))
def test_pairs_match_truth_with_drops_and_extras(tmp_path, seed):
    cfg = PhantomConfig(kind="walk", difficulty="easy", seconds=4.0, scale=0.05, seed=seed, drop_pulses=0.05,
                        extra_pulses=0.05, drop_frames=0.03, progress=False)
    generate(cfg, tmp_path / "walk")
    session = load_session(tmp_path / "walk")
    truth = load_truth(tmp_path / "walk")
    pulses = pulse_times_from_c3d(read_c3d(session.c3d_path), session.pulse_channel)
    fluoro = read_fluoro(session.fluoro_path)
    res = pair_offline(fluoro.acquisition_indices, fluoro.frame_times_ns, pulses)

    expected = {int(a): int(p) for a, p in zip(truth.frame_indices, truth.pulse_for_frame, strict=True) if p >= 0}
    assert res.pair_map() == expected
    # frames whose pulse was dropped are reported, never silently lost
    no_pulse = {int(a) for a, p in zip(truth.frame_indices, truth.pulse_for_frame, strict=True) if p < 0}
    assert {u.image_index for u in res.unpaired_images} == no_pulse
    # spurious pulses and pulses of dropped frames are reported as unpaired pulses
    used = set(expected.values())
    assert {u.pulse_index for u in res.unpaired_pulses} == set(range(len(pulses))) - used
    assert set(np.asarray(truth.spurious_pulses).tolist()) <= {u.pulse_index for u in res.unpaired_pulses}
    assert truth.info["drop_pulses"] == 3 and truth.info["extra_pulses"] == 3 and truth.info["drop_frames"] == 2
    # the clock: the phantom's fluoroscope runs (1 + d) times the MoCap rate, t_f = t0 + (1 + d) t_m + offset;
    # the pairing's model is t_m = offset + (1 + drift) t_f, so the true drift is 1 / (1 + d) - 1 = -d / (1 + d)
    d = truth.clock_drift_ppm * 1e-6
    assert truth.clock_drift_ppm == 40.0
    assert res.clock.drift_ppm == pytest.approx(-d / (1 + d) * 1e6, abs=1.5 * DRIFT_ERROR_PPM[seed] + 1.0)
    # every frame's stamp mapped to the MoCap clock lands on its true exposure plus the pulse latency
    # (measured within 0.020-0.086 ms)
    mapped = np.array([res.clock.to_mocap_ns(int(t)) for t in fluoro.frame_times_ns])
    err_ms = (mapped - truth.exposure_times_ns) / 1e6 - truth.info["pulse_latency_ms"]
    assert np.max(np.abs(err_ms)) < 0.15
