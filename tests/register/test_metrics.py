"""Similarity metrics on a realistic phantom frame at its true pose (fluo_register.metrics, thesis 2.2.5).

One realistic walk session (seed 7: contralateral leg, cables, marker beads, a bone model with 0.5 mm
RMS surface error and a 4.5 deg scanner tilt) is generated once for the module. Frame 12 is a frame the
thesis would have picked (distal femur clearly visible, no overlap with the other leg); the metrics are
evaluated at scale 1 of the phantom's 324 x 332 detector (1.28 mm pixels, a real 1296 x 1328 detector
binned by 4, the resolution a registration of real frames works at).

Every threshold is just past the value measured when the test was written (the comment gives it).
"""

from __future__ import annotations

import numpy as np
import pytest
from _segment_helpers import make_phantoms
from scipy.spatial.transform import Rotation

from fluo_common.camera import Intrinsics
from fluo_common.io.dicom import read_fluoro
from fluo_common.io.volume import read_volume
from fluo_common.transforms import RigidTransform
from fluo_common.truth import load_truth
from fluo_register.metrics import METRICS, WORST, FixedImage, MetricConfig, cost, cost_all
from fluo_register.render import RenderModel, explainable_mask, render

FRAME = 12
SCALE = 1.0
#: 1-D scans: in-plane x over +-8 mm, depth y over +-30 mm
X_STEPS_MM = np.arange(-8.0, 8.0 + 1e-9, 0.5)
Y_STEPS_MM = np.arange(-30.0, 30.0 + 1e-9, 2.0)


def _shift(T: RigidTransform, d_mm) -> RigidTransform:
    """Translate along the camera axes."""
    return RigidTransform(T.R, T.t_mm + np.asarray(d_mm, float), "cam", "bone")


def _rotate(T: RigidTransform, centre_mm: np.ndarray, axis: int, deg: float) -> RigidTransform:
    """Rotate about bone axis ``axis`` through ``centre_mm`` (bone frame)."""
    v = np.zeros(3)
    v[axis] = np.radians(deg)
    R = T.R @ Rotation.from_rotvec(v).as_matrix()
    return RigidTransform(R, T.t_mm + T.R @ centre_mm - R @ centre_mm, "cam", "bone")


@pytest.fixture(scope="module")
def phantom(tmp_path_factory):
    root = tmp_path_factory.mktemp("metrics") / "s"
    make_phantoms([(root, {"seed": 7, "scale": 0.25, "seconds": 1.0, "difficulty": "realistic"})])
    truth = load_truth(root)
    K = Intrinsics(**truth.info["intrinsics"]).scaled(SCALE)
    model = RenderModel.from_volume(read_volume(root / "bone" / "femur.nii.gz"))
    image = read_fluoro(root / "fluoro").frame(FRAME)
    mask = truth.mask(FRAME)
    fixed = FixedImage.from_image(image, scale=SCALE, mask=mask)
    return {"K": K, "model": model, "image": image, "mask": mask, "fixed": fixed,
            "T": truth.T_cam_from_bone_at(FRAME)}


def _costs(phantom, T: RigidTransform, fixed: FixedImage | None = None) -> dict[str, float]:
    model, K = phantom["model"], phantom["K"]
    r = render(model, T, K)
    ex = None
    if r is not None:
        h, w = r.path_mm.shape
        ex = explainable_mask(model, T, K, (r.row0, r.row0 + h, r.col0, r.col0 + w))
    return cost_all(r, phantom["fixed"] if fixed is None else fixed, explainable=ex)


@pytest.fixture(scope="module")
def evaluated(phantom):
    """Costs at the truth, at the 10 perturbations and along the x and y scans (one render each)."""
    T, c = phantom["T"], phantom["model"].centre_mm
    perturbed = {f"{'xz'[k // 2]}{'+-'[k % 2]}3mm": _shift(T, d)
                 for k, d in enumerate(([3, 0, 0], [-3, 0, 0], [0, 0, 3], [0, 0, -3]))}
    for axis in range(3):
        for deg in (3.0, -3.0):
            perturbed[f"r{'xyz'[axis]}{deg:+.0f}deg"] = _rotate(T, c, axis, deg)
    return {
        "truth": _costs(phantom, T),
        "perturbed": {k: _costs(phantom, Tp) for k, Tp in perturbed.items()},
        "x": [_costs(phantom, _shift(T, [d, 0, 0])) for d in X_STEPS_MM],
        "y": [_costs(phantom, _shift(T, [0, d, 0])) for d in Y_STEPS_MM],
    }


def _local_minima(v: np.ndarray) -> int:
    return int(sum(1 for i in range(1, len(v) - 1) if v[i] < v[i - 1] and v[i] <= v[i + 1]))


#: smallest cost increase over the truth among the 10 perturbations (+-3 mm in x and z, +-3 deg about
#: each bone axis). The weakest is always the rotation about the bone's long axis (z), which barely
#: changes a lateral projection: measured wems 0.0100 (rz +3), ned 0.0137 (rz -3), sm 0.0016 (rz -3),
#: ncc 0.0127 (rz -3), gc 0.0144 (rz -3); the in-plane translations rise by 0.016-0.35.
MIN_MARGIN = {"wems": 0.005, "ned": 0.005, "sm": 0.0008, "ncc": 0.005, "gc": 0.012}


@pytest.mark.parametrize("metric", METRICS)
def test_true_pose_beats_every_perturbation(evaluated, metric):
    c0 = evaluated["truth"][metric]
    margins = {k: v[metric] - c0 for k, v in evaluated["perturbed"].items()}
    worst = min(margins, key=margins.get)
    print(f"\n{metric}: truth {c0:.4f}; margins " + " ".join(f"{k} {m:+.4f}" for k, m in margins.items()))
    assert margins[worst] > MIN_MARGIN[metric], f"{metric}: {worst} is only {margins[worst]:+.4f} worse"


#: local minima of the in-plane x scan (0.5 mm steps) within +-6 mm: measured 1 for every metric
MAX_LOCAL_MINIMA = {"wems": 1, "ned": 1, "sm": 1, "ncc": 1, "gc": 1}


@pytest.mark.parametrize("metric", METRICS)
def test_inplane_scan_has_its_minimum_at_the_truth_and_is_smooth(evaluated, metric):
    v = np.array([c[metric] for c in evaluated["x"]])
    best = float(X_STEPS_MM[np.argmin(v)])
    inner = np.abs(X_STEPS_MM) <= 6.0
    n_min = _local_minima(v[inner])
    print(f"\n{metric}: x scan argmin {best:+.1f} mm, {n_min} local minima within +-6 mm, "
          f"cost {v.min():.4f}..{v.max():.4f}")
    # measured argmin: 0.0 mm for every metric
    assert abs(best) <= 1.0
    assert n_min <= MAX_LOCAL_MINIMA[metric]


#: depth (camera y) scan over +-30 mm, 2 mm steps. Measured argmin: wems -6, ned -6, sm 0, ncc -4, gc -4 mm;
#: cost rise from the minimum to the worse end of the scan: see the printout. Depth is determined to a few
#: mm by every metric on this frame, the edge metrics and NCC biased towards the source.
MAX_DEPTH_ERROR_MM = {"wems": 10.0, "ned": 10.0, "sm": 6.0, "ncc": 10.0, "gc": 10.0}


@pytest.mark.parametrize("metric", METRICS)
def test_depth_scan_report(evaluated, metric):
    v = np.array([c[metric] for c in evaluated["y"]])
    i = int(np.argmin(v))
    best = float(Y_STEPS_MM[i])
    lo_rise, hi_rise = v[0] - v[i], v[-1] - v[i]
    at10 = np.abs(np.abs(Y_STEPS_MM - best) - 10.0) < 1e-9
    rise10 = float(np.min(v[at10] - v[i])) if at10.any() else float("nan")
    print(f"\n{metric}: depth scan argmin {best:+.0f} mm, rise at -30 {lo_rise:+.4f}, at +30 {hi_rise:+.4f}, "
          f"10 mm from the minimum >= {rise10:+.4f}, {_local_minima(v)} local minima")
    assert abs(best) <= MAX_DEPTH_ERROR_MM[metric]
    assert min(lo_rise, hi_rise) > 0


@pytest.mark.parametrize("metric", METRICS)
def test_bone_out_of_the_image_gets_the_worst_finite_cost(phantom, metric):
    T = phantom["T"]
    far = _shift(T, [500.0, 0.0, 0.0])                      # 500 mm sideways
    behind = _shift(T, [0.0, -2.0 * T.t_mm[1], 0.0])        # behind the source
    assert render(phantom["model"], behind, phantom["K"]) is None
    for pose in (far, behind):
        c = _costs(phantom, pose)[metric]
        assert np.isfinite(c) and c == WORST[metric]
    assert cost(metric, None, phantom["fixed"]) == WORST[metric]
    # half out of the field of view: finite, worse than the truth, no worse than the worst
    half = _costs(phantom, _shift(T, [120.0, 0.0, 0.0]))[metric]
    assert np.isfinite(half) and _costs(phantom, T)[metric] < half <= WORST[metric]


def test_sm_needs_the_mask_and_cost_all_omits_it(phantom):
    fixed = FixedImage.from_image(phantom["image"], scale=SCALE)
    r = render(phantom["model"], phantom["T"], phantom["K"])
    with pytest.raises(ValueError, match="mask"):
        cost("sm", r, fixed)
    with pytest.raises(ValueError, match="mask"):
        cost("sm", None, fixed)
    assert set(cost_all(r, fixed)) == {"wems", "ned", "ncc", "gc"}
    assert list(cost_all(r, phantom["fixed"])) == list(METRICS)


def test_cost_all_agrees_with_cost(phantom):
    model, K, T, fixed = phantom["model"], phantom["K"], phantom["T"], phantom["fixed"]
    r = render(model, T, K)
    h, w = r.path_mm.shape
    ex = explainable_mask(model, T, K, (r.row0, r.row0 + h, r.col0, r.col0 + w))
    every = cost_all(r, fixed, explainable=ex)
    for m in METRICS:
        assert cost(m, r, fixed, explainable=ex) == pytest.approx(every[m], abs=1e-12)


def test_misuse_is_refused(phantom):
    model, K, T, fixed = phantom["model"], phantom["K"], phantom["T"], phantom["fixed"]
    r = render(model, T, K)
    with pytest.raises(ValueError, match="wems, ned, sm, ncc"):
        cost("dice", r, fixed)
    with pytest.raises(ValueError, match=r"Intrinsics\.scaled"):
        cost("ned", render(model, T, K.scaled(0.5)), fixed)
    with pytest.raises(ValueError, match="explainable"):
        cost("ned", r, fixed, explainable=np.ones((3, 3), bool))
    with pytest.raises(ValueError, match="fixed_low_noise"):
        MetricConfig(fixed_low_noise=5.0, fixed_high_noise=3.0)
    with pytest.raises(ValueError, match="blur_sigma_px"):
        MetricConfig(blur_sigma_px=0.0)
    with pytest.raises(ValueError, match="ncc_robust_c"):
        MetricConfig(ncc_robust_c=-0.5)
    with pytest.raises(ValueError, match="ncc_robust_iterations"):
        MetricConfig(ncc_robust_iterations=0)


def _ncc_of(a, b, c, iterations=2):
    from fluo_register.metrics import _robust_moments

    saa, sab, sbb = _robust_moments(a, b, c, iterations)
    return sab / np.sqrt(saa * sbb)


def test_robust_ncc_discounts_the_pixels_the_model_does_not_explain():
    """7.5 % of the pixels carry something else (another bone's edges, where the legs cross). Measured: clean
    0.958 plain, 0.979 robust; with the outliers plain 0.665, robust 0.938 (c 0.5, two passes), 0.900 with one."""
    rng = np.random.default_rng(3)
    a = rng.normal(size=4000)
    b = 2.0 * a + 0.6 * rng.normal(size=4000)
    assert _ncc_of(a, b, 0.0) == pytest.approx(np.corrcoef(a, b)[0, 1], abs=1e-12)  # c 0: the plain NCC
    other = b.copy()
    other[:300] += 8.0 * rng.normal(size=300)
    plain, robust = _ncc_of(a, other, 0.0), _ncc_of(a, other, MetricConfig().ncc_robust_c)
    assert plain < 0.70 and robust > 0.93
    assert _ncc_of(a, other, 0.5, iterations=1) < robust  # the second pass gains
    assert _ncc_of(a, b, 0.5) >= _ncc_of(a, b, 0.0)  # noise alone: the weights never make it worse here


def test_robust_ncc_is_smooth_along_a_scan(phantom):
    """Powell needs a smooth cost: along x over +-1 mm in 0.02 mm steps the slope of the default (robust)
    NCC changes sign as rarely as the plain one's (measured here: 1 and 3 times; on seed 5's frame 9 3 and 5,
    and 31 with a median scale instead of the RMS)."""
    T = phantom["T"]
    steps = np.arange(-1.0, 1.0, 0.02)
    signs = {}
    for name, cfg in (("plain", MetricConfig(ncc_robust_c=0.0)), ("robust", MetricConfig())):
        fixed = FixedImage.from_image(phantom["image"], scale=SCALE, config=cfg)
        v = np.array([_costs(phantom, _shift(T, [d, 0, 0]), fixed)["ncc"] for d in steps])
        signs[name] = int(np.sum(np.diff(np.sign(np.diff(v))) != 0))
    print("slope sign changes:", signs)
    assert signs["robust"] <= max(signs["plain"], 3) + 2, signs


def test_config_for_another_pixel_size_keeps_the_lengths_in_mm():
    base = MetricConfig()
    fine = MetricConfig.for_pixel_mm(0.32, render_high=0.4)  # the real detector, unbinned
    assert fine.blur_sigma_px == pytest.approx(4.0 * base.blur_sigma_px)
    assert fine.ned_truncation_px == pytest.approx(4.0 * base.ned_truncation_px)
    assert fine.fixed_high_noise == base.fixed_high_noise and fine.render_high == 0.4


@pytest.mark.parametrize("scale", [0.5, 0.37, 0.25])
def test_pyramid_shape_matches_the_scaled_intrinsics(phantom, scale):
    fixed = FixedImage.from_image(phantom["image"], scale=scale, mask=phantom["mask"])
    Ks = phantom["K"].scaled(scale)  # phantom["K"] is the frame's own (SCALE 1) camera
    assert fixed.shape == (Ks.height_px, Ks.width_px) == fixed.fov.shape == fixed.mask.shape
    c = _costs({**phantom, "K": Ks}, phantom["T"], fixed)
    assert set(c) == set(METRICS) and all(0.0 <= v < WORST[k] for k, v in c.items())


def test_explainable_mask_restricts_the_metrics(phantom):
    model, K, T, fixed = phantom["model"], phantom["K"], phantom["T"], phantom["fixed"]
    r = render(model, T, K)
    none = np.zeros(r.path_mm.shape, bool)
    assert cost_all(r, fixed, explainable=none) == WORST


def test_motion_smear_spreads_the_rendering_along_the_motion_and_keeps_its_sum():

    from fluo_register.metrics import _smear

    P = np.zeros((9, 21))
    P[4, 10] = 1.0
    S = _smear(P, (6.0, 0.0))  # six columns: a line over columns 7..13, one row
    assert S.sum() == pytest.approx(1.0) and np.count_nonzero(S.sum(axis=1)) == 1
    cols = np.nonzero(S[4])[0]
    assert cols.min() == 7 and cols.max() == 13


def test_a_smear_in_transmitted_intensity_keeps_the_bone_and_thins_its_smeared_edge():
    """``smear_mu_per_mm``: the copies' exp(-mu L) are averaged, as the detector integrates them. Inside a
    bone that every copy covers the path is kept; at its moving edge, covered by some copies only, the
    mean intensity's path is below the mean path (Jensen), by the known amount."""
    from fluo_register.metrics import _smear

    P = np.zeros((5, 40))
    P[:, 10:30] = 60.0  # 60 mm of water-equivalent path, mu L = 1.2
    lin = _smear(P, (4.0, 0.0))
    log = _smear(P, (4.0, 0.0), 0.02)
    assert log[2, 20] == pytest.approx(60.0) and lin[2, 20] == pytest.approx(60.0)
    # column 8: 1 of the 5 copies (shifts -2..+2 px) covers it, column 9: 2
    assert lin[2, 8] == pytest.approx(12.0) and lin[2, 9] == pytest.approx(24.0)
    assert log[2, 8] == pytest.approx(-np.log((np.exp(-1.2) + 4.0) / 5.0) / 0.02)
    assert log[2, 9] == pytest.approx(-np.log((2.0 * np.exp(-1.2) + 3.0) / 5.0) / 0.02)
    assert log[2, 8] < 0.75 * lin[2, 8]
    assert np.all(log <= lin + 1e-9)
    with pytest.raises(ValueError, match="smear_mu_per_mm"):
        MetricConfig(smear_mu_per_mm=-0.1)


def test_a_smear_below_its_minimum_is_not_applied_and_one_above_changes_the_cost(phantom):
    image, T = phantom["image"], phantom["T"]
    short = FixedImage.from_image(image, scale=SCALE, smear_px=(1.5, 1.5))  # 2.1 px < smear_min_px 2.5
    assert short.smear_px == (0.0, 0.0)
    half = FixedImage.from_image(image, scale=0.5, smear_px=(4.0, 0.0))
    assert half.smear_px == (2.0, 0.0)  # stored at its scale
    plain = FixedImage.from_image(image, scale=SCALE)
    assert _costs(phantom, T, short) == _costs(phantom, T, plain)
    sharp = _costs(phantom, T, plain)
    smeared = _costs(phantom, T, FixedImage.from_image(image, scale=SCALE, smear_px=(5.0, 0.0)))
    assert all(smeared[m] != pytest.approx(sharp[m], abs=1e-4) for m in sharp), (smeared, sharp)
    with pytest.raises(ValueError, match="smear_px"):
        FixedImage.from_image(image, scale=SCALE, smear_px=(np.nan, 0.0))


def test_gc_is_the_correlation_of_the_stacked_gradients(phantom):
    """GC with the plain weights (c 0) is numpy's correlation coefficient of the central-difference gradients
    (rows, then columns) of the two high-passed images over the valid pixels of the box, less its border."""
    from scipy import ndimage

    from fluo_register.metrics import _prepare

    model, K, T = phantom["model"], phantom["K"], phantom["T"]
    fixed = FixedImage.from_image(phantom["image"], scale=SCALE, config=MetricConfig(ncc_robust_c=0.0))
    r = render(model, T, K)
    h, w = r.path_mm.shape
    ex = explainable_mask(model, T, K, (r.row0, r.row0 + h, r.col0, r.col0 + w))
    prep = _prepare(r, fixed, ex, edges=False)
    valid = prep.explainable & fixed.fov_edges[prep.rows, prep.cols]
    valid[[0, -1], :] = False
    valid[:, [0, -1]] = False
    hp = prep.path - ndimage.gaussian_filter(prep.path, fixed.highpass_px, mode="nearest", truncate=3.0)
    fixed_hp = fixed.ncc_image.astype(np.float64)
    a = np.concatenate([g[valid] for g in np.gradient(hp)])
    b = np.concatenate([g[prep.rows, prep.cols][valid] for g in np.gradient(fixed_hp)])
    want = np.corrcoef(a, b)[0, 1]
    f_fov = float(prep.path[valid].sum()) / float(prep.path[prep.explainable].sum())
    got = cost("gc", r, fixed, explainable=ex)
    assert got == pytest.approx(1.0 - min(want, want * f_fov), abs=1e-5)
    # and the robust default discounts what the model does not explain: it correlates better
    assert cost("gc", r, phantom["fixed"], explainable=ex) < got
