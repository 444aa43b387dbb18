"""RegisterStream (the registration node's ROS-free core): joining by index and the motion smear's hold."""

from __future__ import annotations

import numpy as np
import pytest
from _register_helpers import femur_like_volume

from fluo_common.camera import Intrinsics, project_points
from fluo_common.frames import CAM
from fluo_common.transforms import RigidTransform
from fluo_register.optimise import RegisterConfig, Registrar, exposure_smear_px
from fluo_register.render import RenderModel, render
from fluo_register.stream import RegisterStream, StreamConfig, young_track_config

K = Intrinsics.from_sid(sid_mm=1400.0, pixel_spacing_mm=1.28, width_px=96, height_px=96)
R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
PERIOD_NS = 66_666_667


@pytest.fixture(scope="module")
def model():
    return RenderModel.from_volume(femur_like_volume())


def _pose(k: int) -> RigidTransform:
    """The bone moving 40 mm per frame along camera x (a fast swing: several px of smear in 6 ms)."""
    return RigidTransform(R, np.array([40.0 * (k - 4), 1100.0, 10.0]), CAM, "bone")


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def _stream(model, exposure_ms: float, clock=None, **kw) -> RegisterStream:
    s = RegisterStream(model, RegisterConfig(metric="ned", max_evals_stage=30),
                       StreamConfig(exposure_ms=exposure_ms, **kw), clock=clock or Clock())
    s.set_intrinsics(K)
    return s


def _feed(s: RegisterStream, k: int, *, image: bool = True) -> list:
    out = s.add_image(k, k * PERIOD_NS, np.zeros((96, 96), np.uint16)) if image else []
    return out + s.add_init(k, _pose(k), k * PERIOD_NS)


def test_without_an_exposure_time_a_complete_frame_is_ready_at_once(model):
    s = _stream(model, 0.0)
    assert s.exposure_ms == 0.0
    jobs = _feed(s, 3)
    assert [j.index for j in jobs] == [3] and jobs[0].smear == "off" and jobs[0].smear_px is None
    assert s.held == 0
    # the default (-1) takes the exposure time read from the fluoroscopy; none read: no smear
    assert RegisterStream(model, RegisterConfig(), exposure_ms=6.0).exposure_ms == 6.0
    assert RegisterStream(model, RegisterConfig()).exposure_ms == 0.0
    assert RegisterStream(model, RegisterConfig(), StreamConfig(exposure_ms=2.0), exposure_ms=6.0).exposure_ms == 2.0
    with pytest.raises(ValueError, match="exposure_ms must be >= 0"):
        RegisterStream(model, RegisterConfig(), exposure_ms=-3.0)


def test_a_frame_waits_for_the_next_initial_pose_and_gets_the_central_difference(model):
    s = _stream(model, 6.0)
    s.add_init(2, _pose(2), 2 * PERIOD_NS, mine=False)  # another worker's frame
    assert _feed(s, 3) == [] and s.held == 1  # frame 3 holds for frame 4's initial pose
    assert s.waiting() == [{"index": 3, "waiting_for": ["next frame's initial pose (for the motion smear)"]}]
    jobs = _feed(s, 4)
    assert [j.index for j in jobs] == [3] and s.held == 1  # and now 4 waits for 5
    j = jobs[0]
    assert j.smear == "central"
    # the same estimate as fluo eval register's: the rotation centre projected at the neighbours' poses
    uv = np.array([project_points(model.centre_mm[None], K, _pose(k))[0] for k in (2, 3, 4)])
    expected = exposure_smear_px(np.array([2, 3, 4]) * PERIOD_NS * 1e-9, uv, 1, 0.006)
    np.testing.assert_allclose(j.smear_px, expected)
    assert abs(j.smear_px[0]) > 3.0  # 40 mm per frame: a smear the metric will use (>= 2.5 px)


def test_a_later_frame_or_the_wait_lets_a_held_frame_go_one_sided(model):
    clock = Clock()
    s = _stream(model, 6.0, clock, smear_wait_s=1.0)
    _feed(s, 3)
    _feed(s, 4)  # releases 3 (forward: frame 2 never came)
    jobs = _feed(s, 6)  # frame 5 has no initial pose: 6's arrival says it will not come
    assert [(j.index, j.smear) for j in jobs] == [(4, "backward")]
    assert s.tick() == [] and s.held == 1  # frame 6 waits for 7, within its second
    clock.t = 0.9
    assert s.tick(busy=True) == []  # the worker is behind: frame 7 cannot come yet, the wait starts again
    clock.t = 1.5
    assert s.tick() == []
    clock.t = 1.91
    assert [(j.index, j.smear) for j in s.tick()] == [(6, "none")]  # neither neighbour: no smear
    # a frame released by its wait takes whichever neighbour it has
    _feed(s, 8)
    _feed(s, 9)
    clock.t = 3.0
    assert [(j.index, j.smear) for j in s.tick()] == [(9, "backward")]
    _feed(s, 10)
    assert [(j.index, j.smear) for j in s.flush()] == [(10, "backward")] and s.held == 0


def test_another_workers_initial_pose_counts_for_the_smear_but_makes_no_job(model):
    s = _stream(model, 6.0)
    _feed(s, 4)
    jobs = s.add_init(5, _pose(5), 5 * PERIOD_NS, mine=False)
    assert [(j.index, j.smear) for j in jobs] == [(4, "forward")]
    assert s.waiting() == [] and s.held == 0


def test_run_registers_with_the_frames_smear(model):
    s = _stream(model, 6.0)
    image = np.clip(3700 - 40 * render(model, _pose(4), K).full(), 0, 4095).astype(np.uint16)
    s.add_image(4, 4 * PERIOD_NS, image)
    s.add_init(4, _pose(4), 4 * PERIOD_NS)
    (job,) = s.add_init(5, _pose(5), 5 * PERIOD_NS, mine=False)
    res, how = s.run(job)
    assert res.ok and how == "init"
    reg = Registrar(model, K, RegisterConfig(metric="ned", max_evals_stage=30))
    fixed = reg.prepare(image, smear_px=job.smear_px)
    assert fixed["fine"].smear_px is not None  # long enough to be applied
    expected = reg.register(image, _pose(4), fixed=fixed)
    assert res.score == pytest.approx(expected.score, abs=1e-12)
    dt, dr = res.T_cam_from_bone.distance_to(expected.T_cam_from_bone)
    assert dt < 1e-9 and dr < 1e-9


def test_tracking_kicks_the_young_frames_of_a_track_and_then_starts_from_the_window(model):
    cfg = RegisterConfig(metric="ned", max_evals_stage=30)
    s = RegisterStream(model, cfg, StreamConfig(exposure_ms=0.0, start="tracking"), clock=Clock())
    s.set_intrinsics(K)
    young = young_track_config(cfg, s.stream, 0)
    assert (young.tilt_kick_deg, young.tilt_kick_search) == (5.0, "coarse")
    assert young_track_config(cfg, s.stream, 3) is cfg  # a full window: as configured
    assert young_track_config(cfg, StreamConfig(start="init"), 0) is cfg  # no track, no kicks
    assert young_track_config(cfg, StreamConfig(start="tracking", young_kick_deg=0.0), 0) is cfg
    own = RegisterConfig(metric="ned", tilt_kick_deg=3.0)
    assert young_track_config(own, s.stream, 0) is own  # kicks of its own are kept
    hows = []
    for k in range(4):
        pose = RigidTransform(R, np.array([3.0 * k, 1100.0, 30.0]), CAM, "bone")  # a slow walk, the knee in view
        image = np.clip(3700 - 40 * render(model, pose, K).full(), 0, 4095).astype(np.uint16)
        s.add_image(k, k * PERIOD_NS, image)
        init = RigidTransform(R, pose.t_mm + np.array([2.0, 0.0, -1.5]), CAM, "bone")  # the MoCap pose, a little off
        (job,) = s.add_init(k, init, k * PERIOD_NS)
        T0, how, n = s.start_for(job)
        res, how = s.run(job)
        assert res.ok and res.quality in ("good", "check"), (k, res.quality)
        hows.append((how, n))
        # the same result as a Registrar with the young-track (or the stream's own) settings
        expected = Registrar(model, K, young_track_config(cfg, s.stream, n)).register(image, T0)
        assert res.score == pytest.approx(expected.score, abs=1e-12)
    assert hows == [("init", 0), ("tracking", 1), ("tracking", 2), ("tracking", 3)]
    with pytest.raises(ValueError, match="young_kick_deg"):
        StreamConfig(young_kick_deg=45.0)
    with pytest.raises(ValueError, match="tracking_window"):
        StreamConfig(tracking_window=0)


def test_the_metric_lengths_follow_the_frames_pixel_size(model):
    from fluo_register.metrics import MetricConfig

    # a full-size detector frame (0.32 mm pixels): 4x the defaults' pixel lengths (tuned on 1.28 mm)
    s = RegisterStream(model, RegisterConfig(metric="ned"), StreamConfig(), pixel_mm=0.32)
    s.set_intrinsics(K)
    reg = s.registrar_for((96, 96))
    assert reg.metric_config == MetricConfig.for_pixel_mm(0.32)
    assert reg.metric_config.blur_sigma_px == pytest.approx(4.0 * MetricConfig().blur_sigma_px)
    image = np.full((96, 96), 1000, np.uint16)
    assert reg.prepare(image)["fine"].config == reg.metric_config  # what the frames are prepared with
    # a frame at half the calibrated size has pixels twice as large; a young track's registrar keeps them
    assert s.registrar_for((48, 48)).metric_config == MetricConfig.for_pixel_mm(0.64)
    young = young_track_config(s.config, StreamConfig(start="tracking"), 0)
    assert s.registrar_for((96, 96), young).metric_config == MetricConfig.for_pixel_mm(0.32)
    # without a pixel size: the defaults; a pixel size that is not positive is refused
    plain = RegisterStream(model, RegisterConfig(metric="ned"), StreamConfig())
    plain.set_intrinsics(K)
    assert plain.registrar_for((96, 96)).metric_config == MetricConfig()
    with pytest.raises(ValueError, match="pixel_mm"):
        RegisterStream(model, RegisterConfig(metric="ned"), StreamConfig(), pixel_mm=0.0)


def test_corrected_starts_remove_the_offset_the_earlier_good_frames_show(model):
    """``start="corrected"``: once CORRECTION["min_pairs"] earlier frames registered "good", each start is
    the initial pose corrected by their median rigid offset (stream.corrected_start), nearer the truth than
    the initial pose; before that, the initial pose itself."""
    from fluo_register.stream import CORRECTION, corrected_start

    cfg = RegisterConfig(metric="ned", max_evals_stage=30)
    s = RegisterStream(model, cfg, StreamConfig(exposure_ms=0.0, start="corrected"), clock=Clock())
    s.set_intrinsics(K)
    # the MoCap poses share a constant bone-frame offset: 4 deg about the bone's x axis and 2 mm
    C = RigidTransform.from_rotvec(np.radians([4.0, 0.0, 0.0]), [0.0, 2.0, 0.0], to_frame="bone", from_frame="bone")
    good, hows = {}, []
    for k in range(CORRECTION["min_pairs"] + 2):
        truth = RigidTransform(R, np.array([3.0 * k, 1100.0, 30.0]), CAM, "bone")
        image = np.clip(3700 - 40 * render(model, truth, K).full(), 0, 4095).astype(np.uint16)
        s.add_image(k, k * PERIOD_NS, image)
        init = truth @ C.inverse()
        (job,) = s.add_init(k, init, k * PERIOD_NS)
        T0, how, n = s.start_for(job)
        expected, n_expected = corrected_start(good, k, init)
        assert n == (n_expected if how == "corrected" else 0) and (how == "corrected") is (
            n_expected >= CORRECTION["min_pairs"])
        assert T0.distance_to(expected) == pytest.approx((0.0, 0.0), abs=1e-4)
        if how == "corrected":  # nearer the truth than the initial pose
            assert T0.distance_to(truth)[1] < 0.5 * init.distance_to(truth)[1]
        res, how = s.run(job)
        assert res.ok
        hows.append(how)
        if res.quality == "good":
            good[k] = (init, res.T_cam_from_bone, res.quality)
    assert hows.count("corrected") >= 1, hows
    with pytest.raises(ValueError, match="init, tracking, corrected"):
        StreamConfig(start="truth")


@pytest.mark.parametrize("fallback", ["corrected", "init"])
def test_a_track_that_breaks_falls_back_to_the_corrected_initial_pose(model, fallback):
    """``start="tracking"``: a frame with no usable history starts from its initial pose corrected by the
    earlier good results (``tracking_fallback="corrected"``, the default), or from the initial pose as it is
    (``"init"``); here every frame, three after the one before."""
    from fluo_register.stream import CORRECTION, corrected_start

    assert StreamConfig().tracking_fallback == "corrected"
    cfg = RegisterConfig(metric="ned", max_evals_stage=30)
    s = RegisterStream(model, cfg, StreamConfig(exposure_ms=0.0, start="tracking", tracking_fallback=fallback,
                                                young_kick_deg=0.0), clock=Clock())
    s.set_intrinsics(K)
    C = RigidTransform.from_rotvec(np.radians([4.0, 0.0, 0.0]), [0.0, 2.0, 0.0], to_frame="bone", from_frame="bone")
    good, hows = {}, []
    for k in (0, 3, 6, 9):  # every frame 3 after the last, beyond tracking_max_gap (2): no history
        truth = RigidTransform(R, np.array([k, 1100.0, 30.0]), CAM, "bone")
        image = np.clip(3700 - 40 * render(model, truth, K).full(), 0, 4095).astype(np.uint16)
        s.add_image(k, k * PERIOD_NS, image)
        init = truth @ C.inverse()
        (job,) = s.add_init(k, init, k * PERIOD_NS)
        T0, how, _ = s.start_for(job)
        hows.append(how)
        if k == 9:
            expected, n_good = corrected_start(good, k, init)
            corrected = fallback == "corrected" and n_good >= CORRECTION["min_pairs"]
            assert how == ("corrected" if corrected else "init"), (how, n_good)
            assert T0.distance_to(expected if corrected else init) == pytest.approx((0.0, 0.0), abs=1e-4)
            assert n_good >= CORRECTION["min_pairs"], good  # the test means something only with enough
        res, _ = s.run(job)
        if res.ok and res.quality == "good":
            good[k] = (init, res.T_cam_from_bone, res.quality)
    assert hows[:3] == ["init"] * 3, hows  # fewer than three good results before them
    with pytest.raises(ValueError, match="tracking_fallback"):
        StreamConfig(tracking_fallback="truth")
