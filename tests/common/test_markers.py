"""The one marker-interpolation rule (fluo_common.markers) and the sync's streaming MarkerBuffer."""

from __future__ import annotations

import numpy as np
import pytest

from fluo_common.markers import DEFAULT_MAX_GAP_NS, marker_dicts, markers_at, window_bounds
from fluo_mocap_bringup.sync import MarkerBuffer

PERIOD_NS = 10_000_000  # 100 Hz
T0_NS = 1_700_000_000_000_000_000  # epoch-sized stamps: no precision lost
#: Tolerance of a polynomial reproduced exactly by the rule (float rounding only), mm.
EXACT_MM = 1e-9


def _recording(n=60, *, t0=T0_NS, n_markers=3):
    t = t0 + np.arange(n, dtype=np.int64) * PERIOD_NS
    s = (t - t0) / 1e9
    pts = np.stack([
        np.stack([100 * s, 2.0 + 0 * s, -50 * s], -1),  # linear
        np.stack([300 * s**2 - 40 * s**3, 10 * s**3, 5 + s], -1),  # cubic
        np.stack([np.sin(7 * s) * 100, np.cos(5 * s) * 80, 3 * s], -1),  # smooth, not a polynomial
    ][:n_markers], axis=1)
    return t, pts


def test_exact_at_sample_instants():
    t, pts = _recording()
    pts[10, 2] = np.nan  # an occluded neighbour does not change a visible sample
    v = markers_at(t, pts, t)
    ok = np.isfinite(pts).all(axis=2)
    np.testing.assert_array_equal(v[ok], pts[ok])


def test_linear_is_exact_on_straight_lines_and_close_on_gait_curves():
    t, pts = _recording()
    q = t[1:-3] + 3_456_789
    s = (q - T0_NS) / 1e9
    v = markers_at(t, pts, q)
    np.testing.assert_allclose(v[:, 0], np.stack([100 * s, 2.0 + 0 * s, -50 * s], -1), atol=EXACT_MM)
    # the chord error of a smooth curve is at most h^2 |x''| / 8: (10 ms)^2 * 4900 mm/s^2 / 8 = 0.061 mm
    true = np.stack([np.sin(7 * s) * 100, np.cos(5 * s) * 80, 3 * s], -1)
    err = np.abs(v[:, 2] - true).max()
    assert 0.02 < err < 0.062
    # and the value is the chord between the two frames that bracket the instant
    i = np.searchsorted(t, q) - 1
    w = ((q - t[i]) / (t[i + 1] - t[i]))[:, None]
    np.testing.assert_allclose(v[:, 1], (1 - w) * pts[i, 1] + w * pts[i + 1, 1], atol=EXACT_MM)


def test_uneven_spacing_interpolates_on_the_actual_frame_times():
    t, pts = _recording()
    keep = np.ones(t.size, bool)
    keep[[7, 20, 21]] = False  # dropped MoCap frames: spacings of 20 and 30 ms
    q = np.arange(t[1], t[-3], 7_000_001)
    s = (q - T0_NS) / 1e9
    v = markers_at(t[keep], pts[keep], q)
    np.testing.assert_allclose(v[:, 0], np.stack([100 * s, 2.0 + 0 * s, -50 * s], -1), atol=EXACT_MM)


def test_occlusion_is_bridged_within_the_gap():
    t, pts = _recording()
    pts[20, 1] = np.nan  # frame 20 occluded: chord 19 -> 21 (20 ms)
    q = np.array([t[19] + 4_000_000, t[20], t[20] + 5_000_000])
    v = markers_at(t, pts, q)[:, 1]
    w = (q - t[19]) / (t[21] - t[19])
    np.testing.assert_allclose(v, (1 - w)[:, None] * pts[19, 1] + w[:, None] * pts[21, 1], atol=EXACT_MM)


def test_gap_rule():
    t, pts = _recording()
    pts[30:32, 0] = np.nan  # 29 -> 32: 30 ms, bridged
    pts[40:45, 0] = np.nan  # 39 -> 45: 60 ms, not bridged
    v = markers_at(t, pts, [t[30] + 1_000_000, t[42]], max_gap_ns=30_000_000)
    assert np.isfinite(v[0, 0]).all() and np.isnan(v[1, 0]).all()
    assert np.isfinite(v[:, 1]).all()  # the other markers are unaffected
    # a tighter gap refuses the 30 ms bridge too
    assert np.isnan(markers_at(t, pts, [t[30] + 1_000_000], max_gap_ns=20_000_000)[0, 0]).all()
    # a sample instant of an occluded marker with visible samples on both sides inside the gap
    assert np.isfinite(markers_at(t, pts, [t[31]])[0, 0]).all()


def test_outside_the_recording_is_absent_never_extrapolated():
    t, pts = _recording()
    v = markers_at(t, pts, [t[0] - 1, t[0], t[-1], t[-1] + 1])
    assert np.isnan(v[0]).all() and np.isnan(v[3]).all()
    np.testing.assert_array_equal(v[1], pts[0])
    np.testing.assert_array_equal(v[2], pts[-1])
    # a marker never seen is absent everywhere, not zero
    pts[:, 2] = np.nan
    assert np.isnan(markers_at(t, pts, t[5:9] + 3)[:, 2]).all()


def test_inputs_are_checked():
    t, pts = _recording()
    with pytest.raises(ValueError, match="strictly increasing"):
        markers_at(t[::-1], pts, t[:2])
    with pytest.raises(ValueError, match=r"\(F, N, 3\)"):
        markers_at(t, pts[:-1], t[:2])
    with pytest.raises(ValueError, match="max_gap_ns"):
        markers_at(t, pts, t[:2], max_gap_ns=0)
    assert markers_at(t[:0], pts[:0], [5]).shape == (1, 3, 3)


def test_marker_dicts_leave_absent_markers_out():
    t, pts = _recording()
    pts[5, 1] = np.nan
    d = marker_dicts(markers_at(t, pts, [t[5], t[-1] + 1]), ["A", "B", "C"], wanted=("A", "B"))
    assert set(d[0]) == {"A", "B"} and d[1] == {}
    d = marker_dicts(markers_at(t, pts, [t[5] + 1, t[5] + 2]), ["A", "B", "C"])
    assert set(d[0]) == {"A", "B", "C"}


def test_window_bounds_hold_every_frame_the_value_depends_on():
    t, pts = _recording(n=80)
    rng = np.random.default_rng(3)
    pts[rng.random(pts.shape[:2]) < 0.2] = np.nan
    tl = t.tolist()
    for q in rng.integers(t[0], t[-1], 200):
        lo, hi = window_bounds(tl, int(q))
        np.testing.assert_array_equal(markers_at(t[lo:hi], pts[lo:hi], [q]), markers_at(t, pts, [q]))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_marker_buffer_agrees_with_the_batch_function(seed):
    rng = np.random.default_rng(seed)
    t, pts = _recording(n=120)
    t = t + rng.integers(-300_000, 300_000, t.size)  # jittered stamps
    pts[rng.random(pts.shape[:2]) < 0.15] = np.nan  # scattered occlusions ...
    pts[50:56, 1] = np.nan  # ... and a long one
    labels = ["A", "B", "C"]
    queries = np.sort(rng.integers(t[0] - PERIOD_NS, t[-1] + PERIOD_NS, 300))
    batch = marker_dicts(markers_at(t, pts, queries), labels)
    buf = MarkerBuffer(max_gap_ns=DEFAULT_MAX_GAP_NS)
    streamed: dict[int, dict] = {}
    pending = list(range(len(queries)))
    for f in range(t.size):
        buf.add(int(t[f]), {lab: pts[f, c] for c, lab in enumerate(labels)})  # NaN = occluded
        while pending and buf.covers(int(queries[pending[0]])):  # as the sync node releases exposures
            k = pending.pop(0)
            streamed[k] = buf.at(int(queries[k]))
    for k in pending:  # end of the stream: what is there
        streamed[k] = buf.at(int(queries[k]))
    for k, want in enumerate(batch):
        got = streamed[k]
        assert set(got) == set(want), (k, queries[k])
        for lab in want:
            np.testing.assert_allclose(got[lab], want[lab], rtol=0, atol=1e-12)
