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


@pytest.mark.parametrize("seed", [0, 1, 2, 5, 8, 11])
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
