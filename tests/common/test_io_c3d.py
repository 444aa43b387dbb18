"""C3D reader: the committed fixture, both real pyCGM trials, and broken files built from them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import REPO_ROOT, shared_file

from fluo_common.io.c3d import C3DTrial, ChannelNotFoundError, read_c3d

FIXTURE = REPO_ROOT / "bags" / "fixtures" / "tiny_walk.c3d"
MOVEMENT = "c3d/pyCGM_Movement_trial.c3d"
STATIC = "c3d/pyCGM_59993_Frame_Static.c3d"


@pytest.fixture(scope="module")
def tiny() -> C3DTrial:
    return read_c3d(FIXTURE)


def _write_c3d(path: Path, labels: list[str], points_mm: np.ndarray, *, residuals: np.ndarray | None = None,
               units: str = "mm", rate: float = 100.0) -> Path:
    """points_mm: (F, N, 3)."""
    import ezc3d

    F, N, _ = points_mm.shape
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [rate]
    c["parameters"]["POINT"]["LABELS"]["value"] = tuple(labels)
    c["parameters"]["POINT"]["UNITS"]["value"] = (units,)
    pts = np.ones((4, N, F))
    pts[:3] = np.transpose(points_mm, (2, 1, 0))
    c["data"]["points"] = pts
    if residuals is not None:
        c["data"]["meta_points"] = {"residuals": residuals.T[None].copy(),
                                    "camera_masks": np.zeros((7, N, F), dtype=bool)}
    c.write(str(path))
    return path


# --- the fixture -------------------------------------------------------------------------------------------


def test_fixture_labels_rates_and_clock(tiny):
    assert tiny.labels[:9] == ["LASI", "RASI", "LTHI", "LTHAP", "LTHAD", "LKNE", "LKNM", "LTIB", "LANK"]
    assert all(":" not in lab for lab in tiny.labels)
    assert tiny.point_rate_hz == 100.0
    assert tiny.n_frames == 150
    assert tiny.first_frame == 250
    assert tiny.points_mm.shape == (150, 13, 3)
    assert tiny.visible.shape == (150, 13)
    t = tiny.frame_times_ns()
    assert t.dtype == np.int64 and t.shape == (150,)
    assert t[0] == 2_500_000_000 and t[1] - t[0] == 10_000_000
    assert tiny.analog_rate_hz == 1000.0
    assert tiny.analog_labels == ["XRAY_SYNC", "FZ1"]
    assert tiny.analog.shape == (2, 1500)
    ta = tiny.analog_times_ns()
    assert ta[0] == t[0] and ta[1] - ta[0] == 1_000_000 and ta.shape == (1500,)


def test_fixture_gap_is_nan_and_masked_never_zero(tiny):
    k = tiny.labels.index("LTHAD")
    gap = np.zeros(150, dtype=bool)
    gap[40:56] = True
    assert np.array_equal(~tiny.visible[:, k], gap)
    assert np.isnan(tiny.points_mm[gap, k]).all()
    assert np.isfinite(tiny.points_mm[~gap, k]).all()
    assert (tiny.residuals[gap, k] < 0).all()
    # nothing anywhere is passed on as an all-zero position
    assert not (tiny.points_mm == 0).all(axis=2).any()
    traj = tiny.marker("LTHAD")
    assert traj.shape == (150, 3) and np.isnan(traj[45]).all()
    assert "LTHAD" not in tiny.markers_at(45) and "LTHAD" in tiny.markers_at(10)


def test_fixture_analog_channel_and_unknown_names(tiny):
    sync = tiny.analog_channel("XRAY_SYNC")
    assert sync.shape == (1500,) and sync.max() > 4.5
    with pytest.raises(KeyError) as exc:
        tiny.analog_channel("NOPE")
    msg = str(exc.value)
    assert isinstance(exc.value, ChannelNotFoundError)
    assert "tiny_walk.c3d" in msg and "'NOPE'" in msg and "XRAY_SYNC" in msg and "FZ1" in msg
    assert not msg.startswith("'")  # printed as a sentence, not as a quoted KeyError
    with pytest.raises(KeyError, match="LKNE"):
        tiny.marker("LFOO")


# --- real files --------------------------------------------------------------------------------------------


def test_real_movement_trial(shared_data):
    tr = read_c3d(shared_file(shared_data, MOVEMENT))
    assert tr.point_rate_hz == 120.0
    assert tr.n_frames == 323
    assert tr.first_frame == 694
    assert len(tr.labels) == 239
    for lab in ("LASI", "RASI", "LTHI", "LKNE", "LANK"):
        assert lab in tr.marker_labels
    assert "LKneeAngles" in tr.labels and "LKneeAngles" not in tr.marker_labels
    assert tr.analog_rate_hz == 1080.0
    assert len(tr.analog_labels) == 69 and tr.analog.shape == (69, 2907)
    assert tr.analog_labels[:3] == ["Force.Fx1", "Force.Fy1", "Force.Fz1"]
    assert tr.frame_times_ns()[0] == round(694 / 120 * 1e9)
    assert tr.analog_times_ns()[0] == tr.frame_times_ns()[0]
    # occlusion: NaN + mask, consistent, never zeros
    occluded = ~tr.visible
    assert occluded.any()
    assert np.isnan(tr.points_mm[occluded]).all()
    assert np.isfinite(tr.points_mm[tr.visible]).all()
    assert not (tr.points_mm == 0).all(axis=2).any()


def test_real_movement_duplicate_channel_names_refused(shared_data):
    tr = read_c3d(shared_file(shared_data, MOVEMENT))
    assert tr.analog_labels.count("Electric Potential.Fx") > 1
    with pytest.raises(ValueError, match=r"used by \d+ channels"):
        tr.analog_channel("Electric Potential.Fx")


def test_real_static_trial_has_no_analog(shared_data):
    tr = read_c3d(shared_file(shared_data, STATIC))
    assert tr.point_rate_hz == 100.0
    assert tr.n_frames == 371
    assert tr.first_frame == 0
    assert len(tr.labels) == 189
    assert tr.analog_rate_hz is None
    assert tr.analog_labels == []
    assert tr.analog.shape == (0, 0)
    assert tr.analog_times_ns().shape == (0,)
    with pytest.raises(KeyError, match="no analog data"):
        tr.analog_channel("XRAY_SYNC")


# --- broken and odd files ----------------------------------------------------------------------------------


@pytest.mark.parametrize("keep", [0.5, -600, 3000])
def test_truncated_c3d_refused(tmp_path, keep):
    data = FIXTURE.read_bytes()
    # -600: the last frames only (the file ends with < 512 bytes of block padding)
    n = int(len(data) * keep) if 0 < keep < 1 else keep
    bad = tmp_path / "cut.c3d"
    bad.write_bytes(data[:n])
    with pytest.raises(ValueError, match=r"cut\.c3d.*(truncated|not a readable)"):
        read_c3d(bad)


def test_truncated_real_c3d_refused(tmp_path, shared_data):
    data = shared_file(shared_data, MOVEMENT).read_bytes()
    bad = tmp_path / "movement_cut.c3d"
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match=r"movement_cut\.c3d: truncated C3D file.*323 frames"):
        read_c3d(bad)


@pytest.mark.parametrize("n_bytes", [0, 100, 5000, 200_000])
def test_random_bytes_named_c3d_refused(tmp_path, n_bytes):
    bad = tmp_path / "random.c3d"
    bad.write_bytes(np.random.default_rng(n_bytes).bytes(n_bytes))
    with pytest.raises(ValueError, match=r"random\.c3d: (empty file|not a C3D file)"):
        read_c3d(bad)


def test_random_bytes_with_c3d_magic_refused(tmp_path):
    data = bytearray(np.random.default_rng(7).bytes(4096))
    data[0], data[1] = 2, 0x50
    bad = tmp_path / "magic.c3d"
    bad.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"magic\.c3d"):
        read_c3d(bad)


def test_missing_file_is_oserror(tmp_path):
    with pytest.raises(OSError, match=r"nothere\.c3d"):
        read_c3d(tmp_path / "nothere.c3d")


def test_occluded_markers_nan_zero_and_negative_residual(tmp_path):
    F = 20
    rng = np.random.default_rng(0)
    pts = rng.uniform(100, 900, (F, 3, 3))
    res = np.ones((F, 3))
    pts[5:8, 0] = np.nan  # a writer that stores NaN (ezc3d does)
    pts[10:12, 1] = 0.0  # zeros ...
    res[10:12, 1] = -1.0  # ... with the C3D gap flag
    pts[15, 2] = 0.0  # zeros without a flag: still a gap, never a position at the origin
    path = _write_c3d(tmp_path / "gaps.c3d", ["S:A", "S:B", "S:C"], pts, residuals=res)
    tr = read_c3d(path)
    expected = np.ones((F, 3), dtype=bool)
    expected[5:8, 0] = False
    expected[10:12, 1] = False
    expected[15, 2] = False
    assert np.array_equal(tr.visible, expected)
    assert np.isnan(tr.points_mm[~expected]).all()
    np.testing.assert_allclose(tr.points_mm[expected], pts[expected], atol=1e-3)


def test_units_in_metres_are_converted(tmp_path):
    pts = np.full((4, 1, 3), 0.5)
    tr = read_c3d(_write_c3d(tmp_path / "m.c3d", ["A"], pts, units="m"))
    np.testing.assert_allclose(tr.points_mm, 500.0, atol=1e-3)


def test_prefix_collision_keeps_full_labels(tmp_path):
    pts = np.full((3, 3, 3), 10.0)
    tr = read_c3d(_write_c3d(tmp_path / "two.c3d", ["P1:LKNE", "P2:LKNE", "P1:LTHI"], pts))
    assert tr.labels == ["P1:LKNE", "P2:LKNE", "LTHI"]
