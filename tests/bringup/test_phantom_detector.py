"""Phantom detector realism: intensifier field, automatic exposure, cables (no files, fast)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy import ndimage

from fluo_common.camera import Intrinsics, project_points
from fluo_common.transforms import RigidTransform
from fluo_mocap_bringup.phantom import lab
from fluo_mocap_bringup.phantom.clutter import cable_primitives, lab_cables, thigh_leads
from fluo_mocap_bringup.phantom.detector import AutoExposure, IntensifierField
from fluo_mocap_bringup.phantom.xray import TISSUE_MU, detector_image, line_integral, render_paths

H, W, PIX = 664, 648, 0.64  # half the generator's full frame


#: sha256 of ``detector_image``'s output for these inputs, computed with the function as it was before
#: fields and exposure gains existed (commit bfb7fdd; numpy / scipy as pinned in constraints.txt).
BEFORE_SHA256 = {
    (H, W, PIX, True): "02bcfc28dae849d02432e657e2cfd5e27478ab79dac216975e75ca5e31267dee",
    (133, 130, 3.2, True): "d33c7f4ad72d2f1b880f3b9da31c641d4360f4b74fe0b1b8ac8cecbff66f96b1",
    (40, 52, 1.0, True): "abe42fd1151f077e1c1d312733e2ef0fd5382dc34348f99c179abccd6185db13",
    (H, W, PIX, False): "d5498030d03a0f5bfa2d817e050b3ed9fdc3bee2f9fbfab2662430c4e7cbf696",
}


def _radius(field, h=H, w=W):
    cx, cy = field.center_px(h, w)
    yy, xx = np.mgrid[0:h, 0:w]
    return np.hypot(xx - cx, yy - cy) / field.radius_px(h, w)


def _blob_mu(h, w, seed):
    rng = np.random.default_rng(seed)
    mu = ndimage.gaussian_filter(rng.uniform(0, 6, (h, w)), 6).astype(np.float32)
    mu[h // 3: h // 2, w // 4: w // 2] += 2.5  # a dense block
    return mu


@pytest.mark.parametrize(("h", "w", "pix", "noise"), list(BEFORE_SHA256))
def test_no_field_gain_one_is_bit_identical_to_before(h, w, pix, noise):
    import hashlib

    mu = _blob_mu(h, w, 1)
    new = detector_image(mu, rng=np.random.default_rng(7), pixel_mm=pix, noise=noise)
    new2 = detector_image(mu, rng=np.random.default_rng(7), pixel_mm=pix, noise=noise, field=None, exposure_gain=1.0)
    assert new.dtype == np.uint16
    np.testing.assert_array_equal(new, new2)
    assert hashlib.sha256(np.ascontiguousarray(new).tobytes()).hexdigest() == BEFORE_SHA256[(h, w, pix, noise)]


def test_field_darkens_the_surround_with_a_little_noisy_signal():
    f = IntensifierField()
    mu = np.zeros((H, W), np.float32)
    img = detector_image(mu, rng=np.random.default_rng(0), pixel_mm=PIX, field=f).astype(float)
    rho = _radius(f)
    sur, centre = img[rho > 1.03], img[rho < 0.1]
    # air centre ~3792 (with scatter); surround 0.05 of it: 3792 + 560 ln 0.05 ~ 2116
    assert abs(np.median(centre) - 3792) < 10
    assert np.median(sur) < 2150
    assert np.median(sur) > 2080  # not exactly black: a small signal
    assert sur.std() > 20  # that carries quantum noise (28.7 grey levels at this pixel size)
    # tissue at the rim is darker in the surround too (the gain multiplies the transmitted signal)
    mu_t = np.full((H, W), 2.0, np.float32)
    img_t = detector_image(mu_t, rng=np.random.default_rng(0), pixel_mm=PIX, field=f, noise=False).astype(float)
    assert np.median(img_t[rho > 1.03]) < np.median(sur) - 1100  # 2116 - 1120 = 1003


def test_field_geometry_defaults_and_inside_mask():
    f = IntensifierField()
    assert 0.994 <= f.radius_frac <= 0.999 and 0.009 <= f.edge_width_frac <= 0.013
    m = f.inside(H, W)
    assert m.shape == (H, W) and m.dtype == bool
    rho = _radius(f)
    np.testing.assert_array_equal(m, rho <= 1.0)
    g = f.gain(H, W)
    assert g.dtype == np.float32 and g.shape == (H, W)
    assert g.max() <= 1.0 + 1e-6 and abs(g[rho < 0.05].mean() - 1.0) < 1e-3
    assert np.allclose(g[rho > 1.1], f.surround, atol=1e-4)
    # 10-90 % width of the edge step (no roll-off, so a pure blurred step), along the row through the centre
    st = IntensifierField(offset_frac=(0.0, 0.0), radius_frac=0.8, rolloff_depth=0.0)
    row = st.gain(2 * H + 1, 2 * W + 1)[H, W:].astype(float)  # centre column W, outwards
    Rs = st.radius_px(2 * H + 1, 2 * W + 1)
    x = np.arange(row.size)
    level = lambda fr: st.surround + fr * (1.0 - st.surround)  # noqa: E731
    r90, r10 = np.interp(-level(0.9), -row, x), np.interp(-level(0.1), -row, x)
    assert (r10 - r90) / Rs == pytest.approx(st.edge_width_frac, rel=0.05)
    assert (r10 + r90) / 2 == pytest.approx(Rs, abs=0.5)
    cx, cy = f.center_px(H, W)
    assert cx < (W - 1) / 2 and cy < (H - 1) / 2  # measured offset: up and left


def test_vignetting_centre_to_edge_ratio_in_the_measured_range():
    """Real frames (wrist 0002, air): 0.94-1.03 at 0.90 R, 0.84-0.97 at 0.95 R, flat to 0.8 R."""
    f = IntensifierField()
    mu = np.zeros((H, W), np.float32)
    img = detector_image(mu, rng=np.random.default_rng(0), pixel_mm=PIX, field=f, noise=False).astype(float)
    cx, cy = f.center_px(H, W)
    R = f.radius_px(H, W)

    def rel(rho, ang):
        x, y = cx + rho * R * np.cos(ang), cy + rho * R * np.sin(ang)
        v = ndimage.map_coordinates(img, [[y], [x]], order=1)[0]
        c = ndimage.map_coordinates(img, [[cy], [cx]], order=1)[0]
        return np.exp((v - c) / 560.0)  # intensity ratio through the log mapping

    for ang in np.radians([0.0, 60.0, 90.0, 135.0, 180.0, 270.0]):
        assert 0.84 <= rel(0.95, ang) <= 0.97
        assert 0.94 <= rel(0.90, ang) <= 1.03
        assert abs(rel(0.8, ang) - 1.0) < 0.035  # heel effect +-3 % horizontally, no radial falloff


def test_exposure_gain_moves_the_grey_levels():
    f = IntensifierField()
    mu = np.zeros((H, W), np.float32)
    central = _radius(f) < 0.5
    for fld in (None, f):
        a = detector_image(mu, rng=np.random.default_rng(1), pixel_mm=PIX, field=fld).astype(float)
        b = detector_image(mu, rng=np.random.default_rng(1), pixel_mm=PIX, field=fld, exposure_gain=1.3).astype(float)
        assert (b[central] - a[central]).mean() == pytest.approx(560.0 * np.log(1.3), abs=0.1)
    # air clips at 4095 from gain ~1.7 on (3792 + 560 ln 1.7; as on real knee frames); behind tissue more
    # photons give less noise (the noise is not normalised away either): 4x the photons, half the noise
    tissue = np.full((H, W), 2.0, np.float32)
    lo = detector_image(tissue, rng=np.random.default_rng(2), pixel_mm=PIX, field=f, exposure_gain=0.5).astype(float)
    hi = detector_image(tissue, rng=np.random.default_rng(2), pixel_mm=PIX, field=f, exposure_gain=2.0).astype(float)
    assert hi[central].std() / lo[central].std() == pytest.approx(0.5, abs=0.03)
    assert (hi[central] - lo[central]).mean() == pytest.approx(560.0 * np.log(4.0), abs=1.0)


def test_auto_exposure_follows_attenuation_within_a_few_frames_and_stays_bounded():
    rng = np.random.default_rng(3)
    ae = AutoExposure()
    assert ae.gain == 1.0
    mu1 = np.full((80, 80), 1.0, np.float32)
    first = [ae.next_gain(mu1, rng) for _ in range(40)]
    assert ae.gain == 1.0  # the first frame set the target; flicker is not fed back
    assert np.all(np.abs(np.array(first) - 1.0) < 0.06)  # steady: flicker only
    assert 0.010 < np.std(first) < 0.020
    mu2 = mu1 + 0.4  # the leg moves: 0.4 more attenuation in the centre -> wanted gain e^0.4 = 1.49
    after = [ae.next_gain(mu2, rng) for _ in range(15)]
    # first-order lag on log gain, tau = 3 frames: 1.49 ** (1 - exp(-1/3)) = 1.12 at the first frame
    assert 1.07 < after[0] < 1.18  # reacts at once, with a lag
    assert abs(after[6] / np.exp(0.4) - 1.0) < 0.06  # within ~2 time constants
    assert abs(np.mean(after[-5:]) / np.exp(0.4) - 1.0) < 0.025
    # only the central measuring disc counts
    mu3 = mu2.copy()
    mu3[:5] = 20.0
    assert ae.measure(mu3) == pytest.approx(ae.measure(mu2))
    # bounded both ways
    ae2 = AutoExposure()
    ae2.next_gain(mu1, rng)
    big = [ae2.next_gain(mu1 + 6.0, rng) for _ in range(30)]
    small = [ae2.next_gain(mu1 - 6.0, rng) for _ in range(30)]
    assert max(big) <= 2.0 and min(small) >= 0.5
    assert big[-1] > 1.9 and small[-1] < 0.55
    # an explicit target: gain steers towards target / mean transmission
    ae3 = AutoExposure(target=0.5 * np.exp(-1.0), flicker=0.0)
    g = [ae3.next_gain(mu1, rng) for _ in range(20)]
    assert g[-1] == pytest.approx(0.5, rel=0.01) and g[0] < 1.0


def _zigzag():
    return np.array([[-35.0, 1000.0, -20.0], [-15.0, 1000.0, 15.0], [0.0, 1000.0, -5.0], [12.0, 1003.0, 20.0],
                     [30.0, 1000.0, 18.0], [38.0, 1000.0, -25.0]])


def test_cable_primitives_chain_of_cylinders_and_spheres():
    pts = _zigzag()
    prims = cable_primitives(pts, radius_mm=1.5, segment="lab", group="cable_lab0")
    cyl = [p for p in prims if p.kind == "cylinder"]
    sph = [p for p in prims if p.kind == "ellipsoid"]
    assert len(cyl) == len(pts) - 1 and len(sph) == len(pts)
    assert {p.group for p in prims} == {"cable_lab0"} and {p.tissue for p in prims} == {"cable"}
    for i, c in enumerate(cyl):
        d = pts[i + 1] - pts[i]
        np.testing.assert_allclose(c.R.T @ c.R, np.eye(3), atol=1e-12)
        assert np.linalg.det(c.R) == pytest.approx(1.0)
        np.testing.assert_allclose(c.R[:, 2], d / np.linalg.norm(d), atol=1e-12)
        assert c.semi_mm[0] == c.semi_mm[1] == 1.5
        assert 2 * c.semi_mm[2] >= np.linalg.norm(d) - 1e-9  # overlaps at inner joints
        assert 2 * c.semi_mm[2] <= np.linalg.norm(d) + 2 * 0.25 * 1.5 + 1e-9
    np.testing.assert_allclose([s.center_mm for s in sph], pts)
    with pytest.raises(ValueError):
        cable_primitives(pts, radius_mm=1.0, segment="lab", group="marker_x")
    with pytest.raises(ValueError):
        cable_primitives(pts[:1], radius_mm=1.0, segment="lab", group="c")


def test_cable_rendered_path_is_its_diameter_without_gaps_at_joints():
    intr = Intrinsics.from_sid(sid_mm=1400.0, pixel_spacing_mm=0.32, width_px=420, height_px=400)
    pts = _zigzag()
    r = 1.5
    prims = cable_primitives(pts, radius_mm=r, segment="lab", group="cable_lab0")
    paths = render_paths(intr, [(p, np.eye(4)) for p in prims])  # lab segment at identity pose
    L = paths["cable_lab0"].astype(float)
    # sample the projected centre line densely, joints included
    s = np.linspace(0.0, 1.0, 60)[:, None]
    line = np.vstack([a + s * (b - a) for a, b in itertools.pairwise(pts)])
    uv = project_points(line, intr, RigidTransform.identity("cam", "cam"))
    vals = L[np.rint(uv[:, 1]).astype(int), np.rint(uv[:, 0]).astype(int)]
    depth = np.linalg.norm(line, axis=1)
    # 2 r, up to the obliquity of the ray (< 1 % here) and the pixel offset from the axis
    assert vals.min() > 0.99 * 2 * r  # 0.9955: no gaps (without the joint spheres: 0.09)
    assert vals.max() < 1.03 * 2 * r  # 1.025: the overlapping pieces are counted once (a union)
    assert np.median(vals) == pytest.approx(2 * r, rel=0.005)
    assert depth.min() > 990
    # the middle of a piece: exactly the diameter
    mid = (pts[1] + pts[2]) / 2
    uvm = project_points(mid[None], intr, RigidTransform.identity("cam", "cam"))[0]
    assert L[round(uvm[1]), round(uvm[0])] == pytest.approx(2 * r, rel=0.005)
    # width across a piece: about 2 r / pixel size at that depth
    px_mm = 0.32 * 1000.0 / 1400.0
    mask = L > 0
    assert mask.sum() * px_mm**2 == pytest.approx(
        2 * r * sum(np.linalg.norm(np.diff(pts[:, [0, 2]], axis=0), axis=1)), rel=0.02)


def test_lab_cables_cross_the_lateral_field_of_view_clear_of_the_leg():
    aim = np.array([95.0, 10.0, 520.0])
    n_hit = 0
    for seed in range(6):
        rng = np.random.default_rng(seed)
        prims = lab_cables(rng, aim_mocap_mm=aim, leg_side=1, n=2)
        groups = sorted({p.group for p in prims})
        assert groups == ["cable_lab0", "cable_lab1"]
        assert {p.segment for p in prims} == {"lab"} and {p.tissue for p in prims} == {"cable"}
        centres = np.array([p.center_mm for p in prims if p.kind == "ellipsoid"])
        off = centres[:, 0] - aim[0]
        assert np.all((np.abs(off) > 100) & (np.abs(off) < 700))  # not through the target knee
        assert centres[:, 2].min() > 0  # above the belt
        T = lab.camera_pose("lateral", leg_side=1, aim_mocap_mm=aim, source_distance_mm=1100.0).as_matrix()
        intr = Intrinsics.from_sid(sid_mm=1400.0, pixel_spacing_mm=0.32 * 8, width_px=162, height_px=166)
        paths = render_paths(intr, [(p, T) for p in prims])
        for g in groups:
            n_hit += int(g in paths and (paths[g] > 0).sum() > 20)
        mu = line_integral(paths, {p.group: p.tissue for p in prims}, (166, 162))
        assert 0 < mu.max() < 3 * TISSUE_MU["cable"] * 1.6 * 2  # crossings of the two cables at most
    assert n_hit == 12  # every cable passes through the view


def test_thigh_leads_lie_on_the_skin_and_leave_it_above_the_knee():
    assert TISSUE_MU["cable"] == pytest.approx(10 * TISSUE_MU["soft"])  # copper-filled lead, see xray
    counts = set()
    for seed in range(10):
        for side in (-1, 1):
            rng = np.random.default_rng(seed)
            prims = thigh_leads(rng, side=side, femur_length_mm=430.0, skin_lateral_mm=64.0, skin_anterior_mm=74.0)
            groups = {p.group for p in prims}
            counts.add(len(groups))
            assert all(g.startswith("cable_lead") for g in groups)
            assert {p.segment for p in prims} == {"femur"}
            for g in groups:
                c = np.array([p.center_mm for p in prims if p.group == g and p.kind == "ellipsoid"])
                r = next(p.semi_mm[0] for p in prims if p.group == g)
                assert 0.5 <= r <= 1.0
                top = c[np.argmax(c[:, 2])]
                assert 0.39 * 430 <= top[2] <= 0.61 * 430  # the electrode on the mid thigh
                assert np.sign(top[0]) in (0, side) or abs(top[0]) < 25  # lateral or anterior half
                # the taped part lies on the elliptic skin (outside it by r + tape)
                taped = c[c[:, 2] > 0.33 * 430]
                q = np.sqrt((taped[:, 0] / 64.0) ** 2 + (taped[:, 1] / 74.0) ** 2)
                assert np.all((q > 0.90) & (q < 1.03))  # measured 0.912-1.019
                assert c[:, 2].min() < 0.18 * 430 - 75  # runs on, past the knee centre (measured <= -0.9 mm)
                d = np.linalg.norm(np.diff(c, axis=0), axis=1)
                assert d.max() < 21.0  # a connected chain of short pieces
    assert counts == {1, 2}
