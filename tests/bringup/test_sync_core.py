"""The ROS-free pairing core, fed sequences by hand (as message_filters' own tests do)."""

from __future__ import annotations

import numpy as np
import pytest

from fluo_mocap_bringup.sync import (
    MarkerBuffer,
    Paired,
    PulseImageSynchronizer,
    SyncConfig,
    UnpairedImage,
    UnpairedPulse,
    estimate_frame_period_ns,
    pair_offline,
    result_from_events,
)

PERIOD_NS = 66_666_667  # 15 Hz
OFFSET_TOL_MS = 0.02  # clock offset estimate vs truth: measured 0.0042 ms (clean), <= 0.011 ms (seeds 0-5)
DRIFT_TOL_PPM = 5.0  # clock drift vs truth (same convention, t_m = (1 + drift) t_f): measured 3.27 ppm (clean)


def make_sequence(
    n=60, *, seed=0, offset_s=3.2, drift_ppm=80.0, jitter_ns=50_000, drop_pulses=(), extra=0,
    drop_frames=(), t0_f_ns=0,
):
    """Images on the fluoroscope clock, pulses on the MoCap clock, and the true pairing."""
    rng = np.random.default_rng(seed)
    t_f_all = t0_f_ns + np.arange(n, dtype=np.int64) * PERIOD_NS
    t_m_true = np.round(offset_s * 1e9 + (1 + drift_ppm * 1e-6) * t_f_all).astype(np.int64)
    pulses = [(int(t + rng.normal(0, jitter_ns)), k) for k, t in enumerate(t_m_true) if k not in drop_pulses]
    lo, hi = t_m_true[0], t_m_true[-1]
    for _ in range(extra):
        pulses.append((int(rng.uniform(lo, hi)), -1))
    pulses.sort()
    pulse_t = np.array([p[0] for p in pulses], dtype=np.int64)
    frame_of_pulse = [p[1] for p in pulses]
    keep = [k for k in range(n) if k not in drop_frames]
    truth = {}
    for j, k in enumerate(frame_of_pulse):
        if k >= 0 and k in keep:
            truth[k] = j
    return np.array(keep), t_f_all[keep], pulse_t, truth


def check_truth(res, indices, truth):
    pm = res.pair_map()
    assert pm == truth
    assert not set(pm) & {u.image_index for u in res.unpaired_images}
    assert set(pm) | {u.image_index for u in res.unpaired_images} == set(indices.tolist())


def test_clean_sequence_pairs_everything_and_estimates_the_clock():
    idx, t_f, t_p, truth = make_sequence(90)
    res = pair_offline(idx, t_f, t_p)
    check_truth(res, idx, truth)
    assert not res.unpaired_images and not res.unpaired_pulses
    assert res.clock.offset_ms == pytest.approx(3200.0, abs=OFFSET_TOL_MS)
    assert res.clock.drift_ppm == pytest.approx(80.0, abs=DRIFT_TOL_PPM)
    assert not res.ambiguous


@pytest.mark.parametrize("seed", range(6))
def test_dropped_and_spurious_pulses_and_dropped_frames(seed):
    rng = np.random.default_rng(100 + seed)
    n = 120
    drops = set(rng.choice(np.arange(1, n), 6, replace=False).tolist())
    frames = set(rng.choice(np.arange(1, n), 4, replace=False).tolist())
    idx, t_f, t_p, truth = make_sequence(n, seed=seed, drop_pulses=drops, extra=6, drop_frames=frames,
                                         offset_s=-1.5 + seed, drift_ppm=-100 + 40 * seed)
    res = pair_offline(idx, t_f, t_p)
    check_truth(res, idx, truth)
    unpaired_imgs = {u.image_index for u in res.unpaired_images}
    assert unpaired_imgs == (drops - frames)  # every image whose pulse was dropped is reported
    # every pulse is either paired or reported
    paired_pulses = {p.pulse_index for p in res.pairs}
    assert paired_pulses | {u.pulse_index for u in res.unpaired_pulses} == set(range(t_p.size))
    assert not paired_pulses & {u.pulse_index for u in res.unpaired_pulses}
    assert len(res.unpaired_pulses) == 6 + len(frames - drops)  # spurious + pulses of dropped frames
    assert res.clock.offset_ms == pytest.approx((-1.5 + seed) * 1000, abs=OFFSET_TOL_MS)
    # 120 frames: measured 0.20, 0.07, 0.20, 0.99, 1.22, 0.72 ppm off (seeds 0-5)
    assert res.clock.drift_ppm == pytest.approx(-100 + 40 * seed, abs=2.0)


def test_exposure_stamp_is_the_pulse_time():
    idx, t_f, t_p, _ = make_sequence(30)
    res = pair_offline(idx, t_f, t_p)
    for p in res.pairs:
        assert p.exposure_ns == t_p[p.pulse_index]
        assert abs(p.residual_ns) < 200_000  # jitter 50 us SD: measured 97 us at most


def _stream(idx, t_f, t_p, order, rng=None, config=None):
    sync = PulseImageSynchronizer(config)
    ev = []
    if order == "pulses_first":
        for j, t in enumerate(t_p):
            ev += sync.add_pulse(j, t)
        for i, t in zip(idx, t_f, strict=True):
            ev += sync.add_image(i, t)
    elif order == "images_first":
        for i, t in zip(idx, t_f, strict=True):
            ev += sync.add_image(i, t)
        for j, t in enumerate(t_p):
            ev += sync.add_pulse(j, t)
    else:  # interleaved by arrival time: random transport lags, images 0-80 ms late, each topic in order
        shift = t_p[0] - t_f[0]
        a_p = np.maximum.accumulate(t_p + rng.uniform(0, 5e6, t_p.size))
        a_i = np.maximum.accumulate(t_f + shift + rng.uniform(0, 8e7, t_f.size))
        arrivals = [(a, 1, j, t) for j, (a, t) in enumerate(zip(a_p, t_p, strict=True))]
        arrivals += [(a, 0, i, t) for a, i, t in zip(a_i, idx, t_f, strict=True)]
        arrivals.sort(key=lambda x: (x[0], x[1]))
        for _, kind, k, t in arrivals:
            ev += sync.add_pulse(k, t) if kind else sync.add_image(k, t)
    ev += sync.finish()
    return result_from_events(ev, sync), ev, sync


@pytest.mark.parametrize("order", ["pulses_first", "images_first", "interleaved"])
def test_streaming_gives_the_offline_result(order):
    rng = np.random.default_rng(7)
    idx, t_f, t_p, truth = make_sequence(100, seed=3, drop_pulses={11, 40, 41}, extra=5, drop_frames={20, 77})
    off = pair_offline(idx, t_f, t_p)
    # feeding every image before any pulse needs a look-ahead as long as the recording
    cfg = SyncConfig(max_pending_images=1000) if order == "images_first" else None
    res, ev, _ = _stream(idx, t_f, t_p, order, rng, cfg)
    assert res.pair_map() == off.pair_map() == truth
    assert [u.image_index for u in res.unpaired_images] == [u.image_index for u in off.unpaired_images]
    assert [u.pulse_index for u in res.unpaired_pulses] == [u.pulse_index for u in off.unpaired_pulses]
    # images are decided in acquisition order
    decided = [e.image_index for e in ev if isinstance(e, (Paired, UnpairedImage))]
    assert decided == sorted(decided)


def test_bounded_look_ahead_when_interleaved():
    rng = np.random.default_rng(1)
    idx, t_f, t_p, _ = make_sequence(200, seed=5)
    sync = PulseImageSynchronizer()
    shift = t_p[0] - t_f[0]
    a_i = np.maximum.accumulate(t_f + shift + rng.uniform(0, 2e7, t_f.size))
    arrivals = sorted([(t, 1, j, t) for j, t in enumerate(t_p)]
                      + [(a, 0, i, t) for a, i, t in zip(a_i, idx, t_f, strict=True)])
    max_pending = 0
    for _, kind, k, t in arrivals:
        sync.add_pulse(k, t) if kind else sync.add_image(k, t)
        if sync.locked:
            max_pending = max(max_pending, sync.pending_images)
    assert max_pending <= 2  # an image waits for the next pulse at most


def test_watermark_decides_without_waiting_for_the_next_pulse():
    idx, t_f, t_p, _ = make_sequence(40)
    sync = PulseImageSynchronizer()
    for j in range(30):
        sync.add_pulse(j, t_p[j])
    for i in range(30):
        sync.add_image(idx[i], t_f[i])
    assert sync.locked and sync.pending_images == 1  # the last one waits for the next pulse
    ev = sync.advance(int(t_p[29]) + PERIOD_NS // 2)
    assert [type(e) for e in ev] == [Paired] and ev[0].image_index == 29


def test_no_pulses_reports_every_image_with_a_reason():
    idx, t_f, _, _ = make_sequence(50)
    res = pair_offline(idx, t_f, [])
    assert not res.ok and not res.pairs
    assert [u.image_index for u in res.unpaired_images] == idx.tolist()
    assert "pulse" in res.unpaired_images[-1].reason


def test_no_pulses_streaming_is_bounded():
    idx, t_f, _, _ = make_sequence(100)
    sync = PulseImageSynchronizer(SyncConfig(max_pending_images=10))
    ev = []
    for i, t in zip(idx, t_f, strict=True):
        ev += sync.add_image(i, t)
        assert sync.pending_images <= 10
    ev += sync.finish()
    assert sorted(e.image_index for e in ev) == idx.tolist()
    assert all(isinstance(e, UnpairedImage) for e in ev)


# pairs made (all of them wrong) from 5 random pulses, as measured per seed
SPURIOUS_PAIRS = {0: 5, 1: 2, 2: 4, 3: 3, 4: 3, 5: 3}


@pytest.mark.parametrize("seed", sorted(SPURIOUS_PAIRS))
def test_only_spurious_pulses_never_pair_everything(seed):
    idx, t_f, _, _ = make_sequence(40)
    rng = np.random.default_rng(seed)
    t_p = np.sort(rng.uniform(0, 40 * PERIOD_NS, 5)).astype(np.int64)
    res = pair_offline(idx, t_f, t_p)
    assert len(res.pairs) <= SPURIOUS_PAIRS[seed]
    assert len(res.pairs) + len(res.unpaired_images) == 40
    assert res.ambiguous  # measured for every seed: such pairs are flagged


def test_first_pulse_dropped_is_flagged_ambiguous():
    idx, t_f, t_p, _ = make_sequence(40, jitter_ns=0, drop_pulses={0})
    res = pair_offline(idx, t_f, t_p)
    assert res.ambiguous


def test_duplicate_and_out_of_order_images_are_reported():
    sync = PulseImageSynchronizer()
    sync.add_image(5, 1000)
    ev = sync.add_image(5, 2000)
    assert isinstance(ev[0], UnpairedImage) and "duplicate" in ev[0].reason
    ev = sync.add_image(6, 500)
    assert isinstance(ev[0], UnpairedImage) and "stamp" in ev[0].reason


def test_late_pulse_is_reported_not_lost():
    idx, t_f, t_p, _ = make_sequence(30)
    sync = PulseImageSynchronizer()
    ev = []
    for j in range(30):
        if j != 12:
            ev += sync.add_pulse(j, t_p[j])
    for i, t in zip(idx, t_f, strict=True):
        ev += sync.add_image(i, t)
    ev += sync.add_pulse(12, t_p[12])
    ev += sync.finish()
    late = [e for e in ev if isinstance(e, UnpairedPulse) and e.pulse_index == 12]
    assert late and "after" in late[0].reason and sync.n_late_pulses == 1
    assert any(isinstance(e, UnpairedImage) and e.image_index == 12 for e in ev)


def test_fixed_period_and_config_validation():
    idx, t_f, t_p, truth = make_sequence(30)
    assert pair_offline(idx, t_f, t_p, config=SyncConfig(frame_period_ns=PERIOD_NS)).pair_map() == truth
    for bad in ({"tolerance_fraction": 0.6}, {"lock_images": 1}, {"frame_period_ns": 0},
                {"max_pending_images": 0}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            SyncConfig(**bad)


def test_estimate_frame_period_with_gaps():
    assert estimate_frame_period_ns(np.array([0, 1, 3, 4]), np.array([0, 10, 30, 40])) == 10
    assert estimate_frame_period_ns(np.array([3]), np.array([0])) is None


# ---------------------------------------------------------------- markers
def _walk_markers(buf, t_ns, occluded=lambda k: False):
    for k, t in enumerate(t_ns):
        d = {"A": np.array([t / 1e6, 2 * t / 1e6, -1.0])}
        if not occluded(k):
            d["B"] = np.array([1.0, 1.0, t / 1e6])
        buf.add(int(t), d)


def test_markers_are_interpolated_to_the_instant_not_the_nearest_frame():
    buf = MarkerBuffer()
    t = np.arange(0, 100) * 10_000_000
    _walk_markers(buf, t)
    m = buf.at(123_456_789)
    np.testing.assert_allclose(m["A"], [123.456789, 246.913578, -1.0], atol=1e-9)
    np.testing.assert_allclose(m["B"], [1.0, 1.0, 123.456789], atol=1e-9)
    np.testing.assert_allclose(buf.at(int(t[5]))["A"], [50.0, 100.0, -1.0])


def test_markers_never_cross_a_long_occlusion():
    buf = MarkerBuffer(max_gap_ns=30_000_000)
    t = np.arange(0, 100) * 10_000_000
    _walk_markers(buf, t, occluded=lambda k: k in (20, 21) or 50 <= k < 55)
    short = buf.at(205_000_000)  # gap 190..220 ms = 30 ms: interpolated
    np.testing.assert_allclose(short["B"], [1.0, 1.0, 205.0])
    long_ = buf.at(515_000_000)  # gap 490..550 ms = 60 ms: absent
    assert "B" not in long_ and "A" in long_
    # newest frame 990 ms, every marker seen in it: any instant up to it is decided
    assert buf.covers(990_000_000) and not buf.covers(991_000_000)


def test_marker_buffer_waits_only_for_a_marker_not_seen_again():
    buf = MarkerBuffer(max_gap_ns=30_000_000)
    for t in (0, 10_000_000):
        buf.add(t, {"A": np.zeros(3), "B": np.ones(3)})
    assert buf.covers(5_000_000) and not buf.covers(15_000_000)  # both seen at 10 ms: no wait
    buf.add(20_000_000, {"A": np.zeros(3)})  # B occluded at 20 ms: it may come back by 40 ms
    assert not buf.covers(15_000_000)
    buf.add(30_000_000, {"A": np.zeros(3), "B": np.ones(3)})  # back at 30 ms: 15 ms is decided
    assert buf.covers(15_000_000) and "B" in buf.at(15_000_000)
    buf.add(40_000_000, {"A": np.zeros(3)})
    assert not buf.covers(35_000_000)
    buf.add(70_000_000, {"A": np.zeros(3)})  # newest >= 35 + 30 ms: decided without B (gap 30 -> ?)
    assert buf.covers(35_000_000) and "B" not in buf.at(35_000_000)


def test_marker_buffer_forgets_old_frames_and_ignores_nan():
    buf = MarkerBuffer(keep_ns=100_000_000)
    for k in range(50):
        buf.add(k * 10_000_000, {"A": np.array([k, 0.0, 0.0]), "C": np.array([np.nan, 0, 0])})
    assert len(buf) == 11
    assert "C" not in buf.at(450_000_000)
    with pytest.raises(ValueError, match="max_gap_ns"):
        MarkerBuffer(max_gap_ns=0)


def test_dropped_first_frames_leave_their_pulses_unpaired():
    # the acquisition indices say exposures 0 and 1 happened: their pulses are not the next images'
    idx, t_f, t_p, truth = make_sequence(40, drop_frames={0, 1}, seed=4)
    res = pair_offline(idx, t_f, t_p)
    assert res.pair_map() == truth
    assert [u.pulse_index for u in res.unpaired_pulses] == [0, 1]
    assert not res.ambiguous


def test_dropped_last_pulse_pairs_the_rest():
    idx, t_f, t_p, truth = make_sequence(40, drop_pulses={39}, jitter_ns=0)
    res = pair_offline(idx, t_f, t_p)
    assert res.pair_map() == truth
    assert [u.image_index for u in res.unpaired_images] == [39]
