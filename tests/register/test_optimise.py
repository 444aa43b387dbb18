"""The bounded two-stage Powell search (fluo_register.optimise): its parametrisation, bounds, tracking
start, quality flags and convergence on a synthetic bone whose image is its own rendering."""

from __future__ import annotations

import numpy as np
import pytest
from _register_helpers import femur_like_volume

from fluo_common.camera import Intrinsics
from fluo_common.transforms import RigidTransform
from fluo_register.optimise import (
    BOUNDS,
    DOF,
    RegisterConfig,
    Registrar,
    RegistrationResult,
    consensus_tracking_start,
    perturb,
    perturbation_of,
    tracking_start,
)
from fluo_register.render import RenderModel, render
from fluo_register.stream import tracking_history

K = Intrinsics.from_sid(sid_mm=1400.0, pixel_spacing_mm=1.28, width_px=200, height_px=200)


@pytest.fixture(scope="module")
def scene():
    model = RenderModel.from_volume(femur_like_volume())
    # lateral view: bone x (R) along the beam, S up; 1100 mm from the source
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    T_true = RigidTransform(R, np.array([5.0, 1100.0, 30.0]), "cam", "bone")
    r = render(model, T_true, K)
    path = r.full()
    noise = np.random.default_rng(0).normal(0.0, 15.0, path.shape)
    # bone darker, as MONOCHROME2 fluoroscopy, with quantum-like noise
    image = np.clip(3700.0 - 40.0 * path + noise, 0, 4095).astype(np.uint16)
    mask = path > 0.05  # the bone outline
    return model, T_true, image, mask


def test_perturb_round_trips_and_pivots_at_the_centre():
    rng = np.random.default_rng(3)
    T0 = RigidTransform.from_rotvec(rng.normal(0, 1, 3), [10.0, 1000.0, -20.0], to_frame="cam", from_frame="bone")
    c = np.array([1.0, 2.0, -60.0])
    assert np.allclose(perturb(T0, np.zeros(6), c).as_matrix(), T0.as_matrix())
    x = np.array([1.5, -20.0, 3.0, 5.0, -2.0, 7.0])
    T = perturb(T0, x, c)
    assert np.allclose(perturbation_of(T, T0, c), x, atol=1e-9)
    # a pure rotation leaves the pivot where it was; translations move it along the camera axes
    Tr = perturb(T0, [0, 0, 0, 10.0, -5.0, 3.0], c)
    assert np.allclose(Tr.apply(c), T0.apply(c), atol=1e-9)
    Tt = perturb(T0, [1.0, 2.0, 3.0, 0, 0, 0], c)
    assert np.allclose(Tt.apply(c) - T0.apply(c), [1.0, 2.0, 3.0], atol=1e-9)


def test_search_offset_inverts_the_search_pose_and_holds_tells_the_box(scene):
    """``Registrar.search_offset`` is the inverse of the search's parametrisation (depth along the ray
    included), and ``holds`` is true exactly when every DoF lies within the bounds (Normal: 10/40/10 mm,
    20/10/10 deg): what ``fluo eval register`` counts as a start whose box holds the truth."""
    model, T_true, _image, _mask = scene
    reg = Registrar(model, K, RegisterConfig())
    for xs in ([3.0, -25.0, 4.0, 6.0, -2.0, 5.0], [9.9, 39.0, -9.9, 19.0, 9.5, -9.5], [0.0, 12.0, 0.0, 0, 0, 0]):
        T = reg._pose(T_true, np.array(xs))
        np.testing.assert_allclose(reg.search_offset(T, T_true), xs, atol=1e-9)
        assert reg.holds(T, T_true)
    for i, b in enumerate(reg.bounds):  # just past each bound
        xs = np.zeros(6)
        xs[i] = 1.01 * b
        assert not reg.holds(reg._pose(T_true, xs), T_true), DOF[i]
    large = Registrar(model, K, RegisterConfig(bounds="large"))
    xs = np.array([14.0, 0, 0, 0, 0, 0])
    assert large.holds(large._pose(T_true, xs), T_true) and not reg.holds(reg._pose(T_true, xs), T_true)


def test_tracking_start_carries_the_previous_correction():
    rng = np.random.default_rng(4)
    mk = lambda: RigidTransform.from_rotvec(rng.normal(0, 0.3, 3), rng.normal(0, 50, 3) + np.array([0.0, 1100.0, 0.0]),  # noqa: E731
                                            to_frame="cam", from_frame="bone")
    init_prev, init_cur, reg_prev = mk(), mk(), mk()
    # with no correction (registered == initial) the start is the current initial pose
    assert np.allclose(tracking_start(init_prev, init_prev, init_cur).as_matrix(), init_cur.as_matrix())
    # the registered pose moved by the MoCap motion
    start = tracking_start(reg_prev, init_prev, init_cur)
    motion = init_cur @ init_prev.inverse()
    assert np.allclose(start.as_matrix(), (motion @ reg_prev).as_matrix())
    # depth from the current initial pose: the centre keeps its viewing ray (its image position) and
    # takes the initial pose's depth; the orientation is the carried one
    c = np.array([3.0, -2.0, -60.0])
    d = tracking_start(reg_prev, init_prev, init_cur, depth_from_init_at_mm=c)
    p, q = d.apply(c), start.apply(c)
    assert p[1] == pytest.approx(init_cur.apply(c)[1], abs=1e-9)
    assert np.allclose(p[[0, 2]] / p[1], q[[0, 2]] / q[1], atol=1e-12)
    assert np.allclose(d.R, start.R)


def test_consensus_tracking_start_outvotes_one_frame_that_went_astray():
    rng = np.random.default_rng(5)
    c = np.array([3.0, -2.0, -60.0])
    C = RigidTransform.from_rotvec([0.05, -0.02, 0.03], [-9.0, 1.0, 2.0], to_frame="bone", from_frame="bone")
    astray = RigidTransform.from_rotvec([0.0, 0.17, 0.0], [0.0, 0.0, 0.0], to_frame="bone", from_frame="bone")

    def init():
        return RigidTransform.from_rotvec(rng.normal(0, 0.2, 3), rng.normal(0, 30, 3) + np.array([0.0, 1100.0, 0.0]),
                                          to_frame="cam", from_frame="bone")

    inits = [init() for _ in range(4)]
    cur = init()
    good = [(T, T @ C) for T in inits]
    want = (cur @ C).as_matrix()
    # one frame: exactly tracking_start; the same correction everywhere: that correction
    one = consensus_tracking_start(good[-1:], cur, centre_mm=c, depth_from_init=False)
    assert np.allclose(one.as_matrix(), tracking_start(good[-1][1], good[-1][0], cur).as_matrix())
    assert np.allclose(consensus_tracking_start(good[1:], cur, centre_mm=c, depth_from_init=False).as_matrix(), want)
    # the newest frame registered 10 deg astray: three frames outvote it, two cannot
    bad = [*good[:3], (inits[3], inits[3] @ C @ astray)]
    start = consensus_tracking_start(bad[1:], cur, centre_mm=c, depth_from_init=False)
    assert np.allclose(start.as_matrix(), want)
    two = consensus_tracking_start(bad[2:], cur, centre_mm=c, depth_from_init=False)
    assert not np.allclose(two.as_matrix(), want)
    # depth from the current initial pose, as tracking_start
    d = consensus_tracking_start(bad[1:], cur, centre_mm=c)
    assert d.apply(c)[1] == pytest.approx(cur.apply(c)[1], abs=1e-9)
    with pytest.raises(ValueError, match="at least one"):
        consensus_tracking_start([], cur, centre_mm=c)


def test_tracking_history_takes_the_newest_usable_frames_within_the_gap():
    T = RigidTransform.from_rotvec([0.0, 0.0, 0.0], [0.0, 1100.0, 0.0], to_frame="cam", from_frame="bone")

    def done(q):
        return (T, RegistrationResult(ok=q != "failed", T_cam_from_bone=T if q != "failed" else None, quality=q))

    hist = {3: done("good"), 4: done("check"), 5: done("poor"), 6: done("good"), 7: done("good")}
    assert len(tracking_history(hist, 8, 2, 3)) == 3
    assert len(tracking_history(hist, 8, 2, 1)) == 1
    # 5 was "poor": skipped, not a reason to fall back
    assert len(tracking_history({k: hist[k] for k in (3, 4, 5)}, 6, 2, 3)) == 2
    # the newest usable frame must be within the gap
    assert tracking_history({k: hist[k] for k in (3, 4, 5)}, 7, 2, 3) == []
    assert tracking_history({k: hist[k] for k in (3, 4)}, 7, 2, 3) == []
    assert len(tracking_history({k: hist[k] for k in (3, 4)}, 6, 2, 3)) == 2
    assert tracking_history({9: done("good")}, 8, 2, 3) == []  # never from a later frame


def test_bounds_are_table_2_2_and_config_is_checked():
    assert BOUNDS["normal"].as_array().tolist() == [10, 40, 10, 20, 10, 10]
    assert BOUNDS["large"].as_array().tolist() == [15, 50, 15, 30, 15, 15]
    assert DOF == ("tx", "ty", "tz", "rx", "ry", "rz")
    with pytest.raises(ValueError, match="metric must be one of wems, ned, sm, ncc"):
        RegisterConfig(metric="mi")
    with pytest.raises(ValueError, match="bounds must be one of normal, large"):
        RegisterConfig(bounds="huge")


def test_refusals_carry_their_reason(scene):
    model, T_true, image, _mask = scene
    reg = Registrar(model, K, RegisterConfig(metric="sm"))
    r = reg.register(image, T_true)
    assert not r and "needs the segmentation mask" in r.reason and r.quality == "failed"
    r = Registrar(model, K).register(image[:100], T_true)
    assert not r and "200x100 px, the camera 200x200" in r.reason
    far = RigidTransform(T_true.R, T_true.t_mm + np.array([5000.0, 0.0, 0.0]), "cam", "bone")
    r = Registrar(model, K).register(image, far)
    assert not r and "outside the image" in r.reason


@pytest.mark.parametrize("metric", ["ncc", "sm+ned"])
def test_converges_from_a_reference_start(scene, metric):
    model, T_true, image, mask = scene
    x0 = np.array([4.0, 15.0, -3.0, 3.0, -3.0, 2.5])
    T0 = perturb(T_true, x0, model.centre_mm)
    res = Registrar(model, K, RegisterConfig(metric=metric)).register(image, T0, mask=mask)
    assert res.ok, res.reason
    e = perturbation_of(res.T_cam_from_bone, T_true, model.centre_mm)
    # in-plane and the rotations are found; depth is not, even against the model's own rendering: the
    # coarse stage holds it (on realistic frames a free depth wandered 13-40 mm) and the fine stage moves
    # it little. Measured in-plane <= 0.29 mm, rotations <= 1.03 deg, depth 14.5 / 9.0 mm from the
    # start's 15 (ncc / sm+ned). Single-plane depth comes from the silhouette's scale only (+-3 % in size
    # over the whole +-40 mm bound). A depth that got worse than the start's would fail here.
    assert max(abs(e[0]), abs(e[2])) < 0.5, e
    assert abs(e[1]) < 15.0, e
    assert np.max(np.abs(e[3:])) < 1.5, e
    assert res.n_evals > 0 and res.time_s > 0 and res.quality in ("good", "check")
    assert res.on_bound == ()
    assert {"score", "start_score", "metrics_agree", "depth_halfwidth_mm"} <= set(res.quality_basis)
    assert res.quality_basis["score"] < res.quality_basis["start_score"]
    d = res.as_dict()
    assert np.allclose(d["T_cam_from_bone"], res.T_cam_from_bone.as_matrix()) and d["pose6"]["order"] == "ZXY"


def test_a_result_on_a_bound_is_flagged(scene):
    model, T_true, image, mask = scene
    # 16 mm off in x with a 10 mm bound: the search ends on the bound
    T0 = perturb(T_true, [16.0, 0, 0, 0, 0, 0], model.centre_mm)
    res = Registrar(model, K, RegisterConfig(metric="sm")).register(image, T0, mask=mask)
    assert res.ok and "tx" in res.on_bound and res.quality != "good"


def test_search_options_are_checked():
    for bad, match in (({"coarse_dofs": "tx,depth"}, "coarse_dofs must name"),
                       ({"fine_dofs": ""}, "fine_dofs must name"),
                       ({"probe_dofs": "tx,tz", "probe_step": (3.0,)}, "one probe_step each"),
                       ({"probe_levels": -1}, "probe_levels and fine_restarts must be >= 0"),
                       ({"fine_restarts": -1}, "fine_restarts must be >= 0"),
                       ({"restart_dofs": "rx,roll"}, "restart_dofs must name"),
                       ({"depth_prior_mm": 0.0}, "depth_prior_mm must be positive"),
                       ({"depth_prior_weight": -1.0}, "depth_prior_weight >= 0"),
                       ({"powell_step": 0.0}, "powell_step must be positive"),
                       ({"first_stages": "tx;roll"}, "'roll' is not one of"),
                       ({"coarse_highpass_factor": 0.0}, "coarse_highpass_factor must be positive"),
                       ({"tilt_kick_deg": -1.0}, r"tilt_kick_deg must be in \[0, 30\]"),
                       ({"tilt_kick_deg": 45.0}, r"tilt_kick_deg must be in \[0, 30\]")):
        with pytest.raises(ValueError, match=match):
            RegisterConfig(**bad)
    RegisterConfig(powell_step=None, probe_starts=0, first_stages="tx,tz,rx;ry,rz", fine_dofs="tx,tz")


def test_each_stage_searches_only_its_dofs(scene):
    """Depth (ty) is held by the coarse stage and, with fine_dofs without it, by the fine one too: the
    result keeps the start's depth exactly, while the other DoFs move."""
    model, T_true, image, _mask = scene
    x0 = np.array([2.0, 6.0, -2.0, 2.0, -2.0, 1.5])
    T0 = perturb(T_true, x0, model.centre_mm)
    res = Registrar(model, K, RegisterConfig(fine_dofs="tx,tz,rx,ry,rz")).register(image, T0)
    assert res.ok and res.x[1] == 0.0
    assert np.abs(res.x[[0, 2]]).max() > 1.0


def _prior(cfg: RegisterConfig, x: np.ndarray) -> float:
    """The depth prior's penalty of a result (its x is in camera axes; the depth offset is x[1] either way)."""
    return cfg.depth_prior_weight * (x[1] / cfg.depth_prior_mm) ** 2


def test_the_restarts_never_end_worse_and_the_score_is_the_metrics(scene):
    """The restarts (stage 3) search all six DoFs again from the fine result: the searched cost (metric
    plus depth prior) never ends worse than the fine stage's, and the reported score is the metric's own
    cost at the result, without the prior."""
    model, T_true, image, _mask = scene
    T0 = perturb(T_true, [2.0, 6.0, -2.0, 2.0, -2.0, 1.5], model.centre_mm)
    cfg0, cfg = RegisterConfig(fine_restarts=0), RegisterConfig()
    assert (cfg.fine_restarts, cfg.restart_dofs, cfg.depth_along_ray) == (3, "tx,ty,tz,rx,ry,rz", True)
    without = Registrar(model, K, cfg0).register(image, T0)
    reg = Registrar(model, K, cfg)
    with_ = reg.register(image, T0)
    assert without.ok and with_.ok
    assert with_.score + _prior(cfg, with_.x) <= without.score + _prior(cfg0, without.x)
    assert with_.n_evals > without.n_evals
    assert with_.score == pytest.approx(reg.score(reg.prepare(image), with_.T_cam_from_bone), abs=1e-12)
    assert np.allclose(perturb(T0, with_.x, model.centre_mm).as_matrix(), with_.T_cam_from_bone.as_matrix())


def test_tilt_kicks_turn_out_of_the_image_plane_and_never_end_worse(scene):
    """``tilt_kick_deg``: four more searches from the result turned each way about two axes perpendicular to
    the viewing ray; the best metric score wins, within the bounds about the original start."""
    model, T_true, image, _mask = scene
    reg = Registrar(model, K, RegisterConfig(tilt_kick_deg=3.0))
    kicks = reg._tilt_kicks(T_true)
    p = T_true.apply(model.centre_mm)
    ray = T_true.R.T @ (p / np.linalg.norm(p))  # bone axes
    assert len(kicks) == 4
    for k in kicks:
        assert np.linalg.norm(k) == pytest.approx(3.0) and abs(float(k @ ray)) < 1e-9
    assert np.allclose(kicks[0], -kicks[1]) and np.allclose(kicks[2], -kicks[3])
    assert abs(float(kicks[0] @ kicks[2])) < 1e-9
    T0 = perturb(T_true, [2.0, 6.0, -2.0, 2.0, -2.0, 1.5], model.centre_mm)
    one = Registrar(model, K, RegisterConfig()).register(image, T0)
    kicked = reg.register(image, T0)
    assert one.ok and kicked.ok
    assert kicked.score <= one.score + 1e-12
    assert kicked.n_evals > 3 * one.n_evals
    assert np.all(np.abs(kicked.x) <= reg.bounds + 1e-9)
    assert kicked.score == pytest.approx(reg.score(reg.prepare(image), kicked.T_cam_from_bone), abs=1e-12)
    assert np.allclose(perturb(T0, kicked.x, model.centre_mm).as_matrix(), kicked.T_cam_from_bone.as_matrix())


def test_the_depth_prior_holds_depth_near_the_start(scene):
    """From a start 6 mm too far, the search without a prior takes depth back towards the truth (this
    synthetic image fixes it); a heavy prior keeps it within 0.1 mm of the start while the in-plane DoFs
    still move."""
    model, T_true, image, _mask = scene
    T0 = perturb(T_true, [1.5, 6.0, -1.5, 0, 0, 0], model.centre_mm)
    free = Registrar(model, K, RegisterConfig(depth_prior_weight=0.0)).register(image, T0)
    held = Registrar(model, K, RegisterConfig(depth_prior_weight=10.0)).register(image, T0)
    assert free.ok and held.ok
    assert free.x[1] < -5.0, free.x  # measured -9.8
    assert abs(held.x[1]) < 0.1 and np.abs(held.x[[0, 2]]).max() > 1.0, held.x


def test_the_depth_prior_pulls_toward_the_pose_it_is_given(scene):
    """``depth_prior_from``: a heavy prior holds the rotation centre at that pose's depth (the frame's MoCap
    pose for a Reference start), not at the start's; the in-plane DoFs still move."""
    model, T_true, image, _mask = scene
    T0 = perturb(T_true, [1.5, 6.0, -1.5, 0, 0, 0], model.centre_mm)
    T_mocap = perturb(T_true, [0.0, -2.0, 0.0, 0, 0, 0], model.centre_mm)
    reg = Registrar(model, K, RegisterConfig(depth_prior_weight=10.0))
    res = reg.register(image, T0, depth_prior_from=T_mocap)
    assert res.ok
    depth = lambda T: float(T.apply(model.centre_mm)[1])  # noqa: E731
    assert abs(depth(res.T_cam_from_bone) - depth(T_mocap)) < 0.1, res.x
    assert np.abs(res.x[[0, 2]]).max() > 1.0, res.x
    # the reported score is the metric's alone, without the prior's penalty
    assert res.score == pytest.approx(reg.score(reg.prepare(image), res.T_cam_from_bone), abs=1e-12)


@pytest.mark.parametrize("factor", [0.99, 1.005])
def test_a_model_one_factor_larger_scores_the_same_one_factor_deeper(scene, factor):
    """One view fixes depth only up to the bone model's scale (docs/registration.md, "The bone model's scale
    is the depth"): every image metric scores the model ``factor`` times as large, its rotation centre
    ``factor`` times as far along the ray, as it scores the model at the true pose. Measured: WEMS, NED, NCC
    and GC equal to 4e-16; SM within 4.2e-4 (its silhouette level is a path length, 4 mm, that does not
    scale). At the true depth the scaled model scores 0.0018-0.013 differently, so the test can fail."""
    model, T_true, image, mask = scene
    big = model.scaled(factor)
    c = T_true.R @ model.centre_mm + T_true.t_mm
    T_far = RigidTransform(T_true.R, factor * c - T_true.R @ model.centre_mm, "cam", "bone")
    for metric in ("wems", "ned", "sm", "ncc", "gc"):
        a, b = Registrar(model, K, RegisterConfig(metric=metric)), Registrar(big, K, RegisterConfig(metric=metric))
        fa, fb = a.prepare(image, mask=mask), b.prepare(image, mask=mask)
        truth, far = a.score(fa, T_true), b.score(fb, T_far)
        assert abs(far - truth) <= (1e-3 if metric == "sm" else 1e-9), (metric, far, truth)
        if metric != "sm":
            assert abs(b.score(fb, T_true) - truth) > 1e-3, metric


def test_depth_along_the_ray_keeps_the_centre_on_its_image_point():
    """The search's depth DoF slides the rotation centre along its viewing ray (``depth_along_ray``):
    its image position stays and its camera y changes by the offset; along the camera's y axis the
    image position of an off-axis centre moves."""
    from fluo_common.camera import project_points

    model = RenderModel.from_volume(femur_like_volume())
    c = model.centre_mm
    T0 = RigidTransform(np.eye(3), np.array([80.0, 1000.0, -60.0]) - c, "cam", "bone")
    xs = np.array([0.0, 25.0, 0.0, 0.0, 0.0, 0.0])
    uv0 = project_points(c[None], K, T0)[0]
    T_ray = Registrar(model, K, RegisterConfig())._pose(T0, xs)
    T_y = Registrar(model, K, RegisterConfig(depth_along_ray=False))._pose(T0, xs)
    assert np.allclose(project_points(c[None], K, T_ray)[0], uv0, atol=1e-9)
    assert T_ray.apply(c)[1] - T0.apply(c)[1] == pytest.approx(25.0)
    assert np.linalg.norm(project_points(c[None], K, T_y)[0] - uv0) > 1.0
    assert np.allclose(T_y.apply(c) - T0.apply(c), [0.0, 25.0, 0.0])


@pytest.mark.parametrize("steps", [1, 2])
def test_the_probe_grid_finds_a_start_inside_the_basin(scene, steps):
    """A start ``steps`` grid steps off in x (3 mm each) and in rx (4 deg each): of the 5 x 5 x 5 in-plane
    probes (and the start itself, which competes), the best is the one that lands on the truth. Two steps
    (6 mm, 8 deg) is why the grid has two levels: seed 8's initial poses are 7-17 mm off in x."""
    from fluo_register.optimise import _Counter

    model, T_true, image, _mask = scene
    T0 = perturb(T_true, [3.0 * steps, 0.0, 0.0, 4.0 * steps, 0.0, 0.0], model.centre_mm)
    cfg = RegisterConfig()
    assert cfg.probe_dofs == "tx,tz,rx" and cfg.probe_step == (3.0, 3.0, 4.0) and cfg.probe_levels == 2
    reg = Registrar(model, K, cfg)
    fixed = reg.prepare(image)
    counter = _Counter()
    Kc = K.scaled(cfg.coarse_scale)
    (best,) = reg._best_probes(T0, fixed["coarse"], Kc, reg._level(Kc, T0), counter)
    assert counter.n == 125  # 124 probes and the start
    x = best * reg.bounds
    # the probe undoes the offset about the start's own frame
    np.testing.assert_allclose(x, [-3.0 * steps, 0.0, 0.0, -4.0 * steps, 0.0, 0.0], atol=1e-9)


def test_exposure_smear_is_the_neighbours_velocity_times_the_exposure():
    from fluo_register.optimise import exposure_smear_px

    t = np.array([0.0, 0.1, 0.2, 0.3])
    p = np.array([[0.0, 0.0], [10.0, 2.0], [30.0, 4.0], [np.nan, np.nan]])
    # central difference at 1: (30 - 0) / 0.2 s = 150 px/s, times 6 ms
    np.testing.assert_allclose(exposure_smear_px(t, p, 1, 0.006), [0.9, 0.12])
    np.testing.assert_allclose(exposure_smear_px(t, p, 2, 0.006), [1.2, 0.12])  # one-sided: frame 3 has none
    np.testing.assert_allclose(exposure_smear_px(t, p, 0, 0.006), [0.6, 0.12])  # the first frame: one-sided
    assert not exposure_smear_px(t, p, 3, 0.006).any()  # no position: no smear
    assert not exposure_smear_px(t, p, 1, 0.0).any()
    alone = np.array([[np.nan, np.nan], [5.0, 5.0], [np.nan, np.nan]])
    assert not exposure_smear_px(t[:3], alone, 1, 0.006).any()  # no neighbour: no velocity
    with pytest.raises(ValueError, match="exposure_s"):
        exposure_smear_px(t, p, 1, -1.0)


def test_a_knee_partly_out_of_the_field_of_view_is_poor(scene):
    """``knee_in_view``: the rotation centre and eight points 25 mm about it must lie in the field of view;
    a result whose knee sits on the image's edge is "poor" (``knee_out_of_view``) whatever its score."""
    model, T_true, image, _mask = scene
    cfg = RegisterConfig(max_evals_stage=20, max_evals_fine=20, fine_restarts=0, probe_starts=0)
    reg = Registrar(model, K, cfg)
    inside = reg.register(image, T_true)
    assert inside.quality_basis["knee_in_view"] == 1.0 and "knee_out_of_view" not in inside.quality_basis["issues"]
    # the same bone moved until its knee projects 10 px from the left edge
    p = T_true.apply(model.centre_mm)
    u = K.fx_px * p[0] / p[1] + K.cx_px
    shift = (10.0 - u) * p[1] / K.fx_px
    T_edge = RigidTransform(T_true.R, T_true.t_mm + np.array([shift, 0.0, 0.0]), "cam", "bone")
    edge_image = np.clip(3700.0 - 40.0 * render(model, T_edge, K).full(), 0, 4095).astype(np.uint16)
    edge = reg.register(edge_image, T_edge)
    assert edge.ok and edge.quality == "poor", edge.quality_basis
    assert "knee_out_of_view" in edge.quality_basis["issues"] and edge.quality_basis["knee_in_view"] < 1.0
    with pytest.raises(ValueError, match="knee_view_radius_mm"):
        RegisterConfig(knee_view_radius_mm=-1.0)
