"""The splatting renderer (:mod:`fluo_register.render`) against geometry with a known answer.

Synthetic volumes built here (no phantom session, no DiffDRR; the conformance test against DiffDRR is
``test_render_diffdrr.py``): the path through a solid box and a ball, the image mass at every pyramid
level, one bright voxel against :func:`fluo_common.camera.project_points`, a model behind the source, the
box of :func:`~fluo_register.render.project_bounds`, the knee side of a cut model, a CT and a mesh.

Camera: the phantom's (SID 1400 mm, 1.28 mm pixels, f = 1093.75 px), the bone ~1 m from the source, so a
0.8 mm voxel projects to ~0.9 px, as in the phantom sessions. Each tolerance is the value measured on
these seeded poses with a margin, quoted beside it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from fluo_common.camera import Intrinsics, project_points
from fluo_common.io.mesh import read_mesh
from fluo_common.io.volume import Volume
from fluo_common.transforms import RigidTransform
from fluo_register.render import RenderModel, explainable_mask, project_bounds, render

F_PX = 1400.0 / 1.28  # the phantom's focal length, px
VOXEL_MM = 0.8

#: Path through the centre of a solid box (24.8 mm deep), |rendered - depth| (mm): measured 1.6e-5 mm at
#: levels 0-2 and sub-pixel positions (the neighbouring columns' 1 / cos theta): a lattice of voxels of
#: pitch d splats flat under the box-tent kernel. The bilinear splat it replaced was off by up to
#: 6.4 mm (26 %) here.
BOX_PATH_TOL_MM = 1e-4
#: Path through the centre of a 10 mm ball at level 0, |rendered - 2 R| (mm), over 12 random rotations,
#: depths 700-1300 mm and image positions: measured 0.123 mm (0.6 %: the kernel's tent, 1 px wide, blurs
#: the peak of the chord profile). The icosphere mesh against its exact chord: measured 0.114 mm.
BALL_PATH_TOL_MM = 0.15
#: The level that level_for_scale picks for a 1/4 and a 1/8 scale image (levels 1 and 2) against level 0
#: at that scale: max |difference| / peak measured 0.0031 and 0.0062, centroid offset 1.4e-5 and 3.5e-5 px.
PYRAMID_TOL = 0.008
PYRAMID_CENTROID_TOL_PX = 1e-4
#: Image mass between pyramid levels, relative: measured 7.2e-7 (a pooled cell sits at its bone's
#: centroid; its 1 / y^2 differs from its voxels' mean by second-order terms).
MASS_LEVELS_RTOL = 1e-5
#: Image mass sum(path) (y / f)^2 against the bone volume sum(f V): measured 1.8e-4 at most (the spread
#: of depths across the ball; a pixel's area at the bone goes as y^2).
MASS_VOLUME_RTOL = 3e-4
#: One bright voxel, |image centroid - project_points| (px): measured 8.3e-5 px with 3x3 pixel kernels,
#: 2e-14 px with wider ones (a close-up) and 1.3e-4 px with sub-cells (the perspective of their
#: offsets); issue 14 asks for 0.05 px.
VOXEL_CENTROID_TOL_PX = 1e-3
#: Image centroid of the ball or the sphere mesh against the projection of its centre (px): measured
#: 0.0022 px and 0.0016 px (the perspective: near parts weigh more).
BALL_CENTROID_TOL_PX = 0.005
#: CT ball (1150 HU in 40 HU, threshold 150 HU), |path at the centre - 2 R| (mm): measured 0.184 mm
#: (the threshold takes a little more off the partial-volume surface voxels than their bone fraction).
CT_PATH_TOL_MM = 0.2


def _volume(data: np.ndarray, spacing_mm: float = VOXEL_MM) -> Volume:
    return Volume(path=Path("synthetic"), data=np.asarray(data, np.float32), spacing_mm=np.full(3, spacing_mm),
                  affine_ras=np.eye(4))


def _ball(radius_mm: float, *, n: int | None = None, sub: int = 4) -> np.ndarray:
    """Bone fraction of a ball centred in an n^3 grid of 0.8 mm voxels (sub^3 samples per voxel)."""
    n = n or int(np.ceil(2 * radius_mm / VOXEL_MM)) + 5
    x = ((np.arange(n) - (n - 1) / 2)[:, None] + ((np.arange(sub) + 0.5) / sub - 0.5)[None, :]).reshape(-1) * VOXEL_MM
    inside = x[:, None, None] ** 2 + x[None, :, None] ** 2 + x[None, None, :] ** 2 <= radius_mm**2
    return inside.reshape(n, sub, n, sub, n, sub).mean(axis=(1, 3, 5))


def _camera(width: int = 81, height: int = 81, f_px: float = F_PX) -> Intrinsics:
    return Intrinsics(f_px, f_px, (width - 1) / 2.0, (height - 1) / 2.0, width, height)


def _pose_at(R: np.ndarray, depth_mm: float, uv_px: tuple[float, float], K: Intrinsics) -> RigidTransform:
    """``T_cam_from_bone`` putting the bone origin at ``depth_mm`` on the ray of pixel ``uv_px``."""
    u, v = uv_px
    x = (u - K.cx_px) * depth_mm / K.fx_px
    z = -(v - K.cy_px) * depth_mm / K.fy_px
    return RigidTransform(R, [x, depth_mm, z], "cam", "bone")


def _random_poses(K: Intrinsics, n: int, seed: int, *, spread_px: float = 15.0) -> list[RigidTransform]:
    rng = np.random.default_rng(seed)
    return [_pose_at(Rotation.random(random_state=seed + k).as_matrix(), rng.uniform(700, 1300),
                     tuple(np.array([K.cx_px, K.cy_px]) + rng.uniform(-spread_px, spread_px, 2)), K)
            for k in range(n)]


def _at(image: np.ndarray, uv: np.ndarray) -> float:
    """Bilinear interpolation of a full image at ``uv = (u, v)`` (pixel centres at integers)."""
    u0, v0 = int(np.floor(uv[0])), int(np.floor(uv[1]))
    a, b = uv[0] - u0, uv[1] - v0
    return float(image[v0, u0] * (1 - a) * (1 - b) + image[v0, u0 + 1] * a * (1 - b)
                 + image[v0 + 1, u0] * (1 - a) * b + image[v0 + 1, u0 + 1] * a * b)


def _ray_hits(triangles: np.ndarray, origin: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """Distances along the ray ``origin + t direction`` (t > 0) at which it crosses the triangles
    (F, 3, 3) (Moller-Trumbore)."""
    v0, e1, e2 = triangles[:, 0], triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0]
    p = np.cross(direction, e2)
    det = np.einsum("ij,ij->i", e1, p)
    ok = np.abs(det) > 1e-12
    inv = 1.0 / np.where(ok, det, 1.0)
    s = origin - v0
    q = np.cross(s, e1)
    a, b, t = np.einsum("ij,ij->i", s, p) * inv, (q @ direction) * inv, np.einsum("ij,ij->i", e2, q) * inv
    return t[ok & (a >= 0) & (b >= 0) & (a + b <= 1) & (t > 0)]


def _centroid(image: np.ndarray) -> np.ndarray:
    """Mass centroid ``(u, v)`` of an image (px)."""
    rows, cols = np.mgrid[0:image.shape[0], 0:image.shape[1]]
    return np.array([(image * cols).sum(), (image * rows).sum()]) / image.sum()


@pytest.fixture(scope="module")
def ball_model() -> RenderModel:
    return RenderModel.from_volume(_volume(_ball(10.0)))


@pytest.mark.parametrize("level", [0, 1, 2])
def test_path_through_a_solid_box_is_its_depth(level):
    shape = (25, 31, 27)  # the beam runs along the box's j axis: 31 voxels, 24.8 mm
    model = RenderModel.from_volume(_volume(np.ones(shape)))
    K = _camera()
    rng = np.random.default_rng(level)
    for k in range(6):
        uv = np.array([K.cx_px, K.cy_px]) + (rng.uniform(-0.5, 0.5, 2) if k else 0.0)
        T = _pose_at(np.eye(3), 1100.0, tuple(uv), K)
        image = render(model, T, K, level=level).full()
        assert abs(_at(image, project_points(np.zeros((1, 3)), K, T)[0]) - shape[1] * VOXEL_MM) < BOX_PATH_TOL_MM


def test_path_through_the_centre_of_a_ball_is_its_diameter(ball_model):
    K = _camera()
    for T in _random_poses(K, 12, seed=100):
        image = render(ball_model, T, K).full()
        uv = project_points(np.zeros((1, 3)), K, T)[0]
        assert abs(_at(image, uv) - 20.0) < BALL_PATH_TOL_MM
        assert np.hypot(*(_centroid(image) - uv)) < BALL_CENTROID_TOL_PX


@pytest.mark.parametrize("scale", [0.25, 0.125])
def test_the_level_chosen_for_a_scaled_image_renders_as_level_0(ball_model, scale):
    K = _camera(321, 321).scaled(scale)
    levels = []
    for T in _random_poses(K, 8, seed=200, spread_px=60 * scale):
        level = ball_model.level_for_scale(scale, pixel_mm_at_bone=T.t_mm[1] / F_PX)
        levels.append(level)
        coarse, fine = render(ball_model, T, K, level=level).full(), render(ball_model, T, K).full()
        assert np.abs(coarse - fine).max() < PYRAMID_TOL * fine.max()
        assert np.hypot(*(_centroid(coarse) - _centroid(fine))) < PYRAMID_CENTROID_TOL_PX
    assert min(levels) >= 1


def test_image_mass_is_the_same_at_every_level_and_is_the_bone_volume(ball_model):
    K = _camera()
    bone_mm3 = ball_model.levels[0].weights_mm3.sum()
    for T in _random_poses(K, 4, seed=300):
        masses = [render(ball_model, T, K, level=k).path_mm.sum() for k in range(len(ball_model.levels))]
        np.testing.assert_allclose(masses, masses[0], rtol=MASS_LEVELS_RTOL)
        # one pixel covers (y / f)^2 mm^2 at the bone
        assert abs(masses[0] * (T.t_mm[1] / F_PX) ** 2 / bone_mm3 - 1.0) < MASS_VOLUME_RTOL


@pytest.mark.parametrize(("f_px", "max_px_per_voxel"), [(F_PX, 1.5), (5000.0, 1.5), (5000.0, np.inf)])
def test_two_thread_render_equals_the_one_thread_render(ball_model, monkeypatch, f_px, max_px_per_voxel):
    """From PARALLEL_MIN_CELLS cells the splat runs on two threads, each into its own image, summed: the
    same image as one thread's, up to the order of the sums (measured: 2.0e-15 relative at most)."""
    import numba

    import fluo_register.render as render_module

    if min(render_module.RENDER_THREADS, numba.config.NUMBA_NUM_THREADS) < 2:
        pytest.skip("numba has one thread here: no two-thread render to compare")
    K = _camera(f_px=f_px)
    for T in _random_poses(K, 3, seed=310):
        monkeypatch.setattr(render_module, "PARALLEL_MIN_CELLS", 10**12)
        one = render(ball_model, T, K, max_px_per_voxel=max_px_per_voxel)
        monkeypatch.setattr(render_module, "PARALLEL_MIN_CELLS", 1)
        two = render(ball_model, T, K, max_px_per_voxel=max_px_per_voxel)
        assert (one.row0, one.col0, one.path_mm.shape) == (two.row0, two.col0, two.path_mm.shape)
        assert one.path_mm.max() > 0
        np.testing.assert_allclose(two.path_mm, one.path_mm, rtol=1e-14, atol=1e-14 * one.path_mm.max())


@pytest.mark.parametrize(("f_px", "max_px_per_voxel"), [
    (F_PX, 1.5),  # a voxel projects to ~0.9 px: 3 x 3 pixel kernels
    (5000.0, np.inf),  # a close-up: ~4 px voxels, wider kernels
    (5000.0, 1.5),  # the same, split into 2x2x2 sub-cells
])
def test_one_bright_voxel_renders_where_project_points_puts_it(f_px, max_px_per_voxel):
    data = np.zeros((9, 9, 9))
    ijk = (6, 2, 5)
    data[ijk] = 1.0
    volume = _volume(data)
    model = RenderModel.from_volume(volume, n_levels=3)
    K = Intrinsics(f_px, f_px, 47.3, 52.8, 96, 104)  # principal point off the image centre
    p_bone = volume.voxel_to_bone(np.array([ijk]))
    for T in _random_poses(K, 10, seed=400, spread_px=20.0):
        uv = project_points(p_bone, K, T)[0]
        for level in range(3):  # a pooled cell of one voxel sits on that voxel
            image = render(model, T, K, level=level, max_px_per_voxel=max_px_per_voxel).full()
            assert np.hypot(*(_centroid(image) - uv)) < VOXEL_CENTROID_TOL_PX


def test_a_model_behind_the_source_renders_nothing(ball_model):
    K = _camera()
    T = _pose_at(np.eye(3), 1000.0, (K.cx_px, K.cy_px), K)
    behind = RigidTransform(T.R, T.t_mm * [1.0, -1.0, 1.0], "cam", "bone")
    assert project_bounds(ball_model, behind, K) is None
    assert render(ball_model, behind, K) is None
    far_aside = RigidTransform(T.R, T.t_mm + np.array([2000.0, 0.0, 0.0]), "cam", "bone")  # in front, outside the image
    assert render(ball_model, far_aside, K) is None


def _rod_and_knob(superior_cut: bool) -> Volume:
    """A femur-like model: a 10 mm rod along S on a 16 mm knob (the condyles); with ``superior_cut`` the
    rod runs into the volume's proximal face (the model is cut there)."""
    n = (31, 31, 101)
    i, j, k = np.meshgrid(*(np.arange(m) for m in n), indexing="ij")
    c = (np.asarray(n[:2]) - 1) / 2
    rod = (i - c[0]) ** 2 + (j - c[1]) ** 2 <= (5.0 / VOXEL_MM) ** 2
    rod &= k >= 12 if superior_cut else (k >= 12) & (k <= 90)
    knob = (i - c[0]) ** 2 + (j - c[1]) ** 2 + (k - 12) ** 2 <= (8.0 / VOXEL_MM) ** 2
    return _volume((rod | knob).astype(float))


def test_project_bounds_holds_all_the_rendered_mass():
    model = RenderModel.from_volume(_rod_and_knob(False))
    K = _camera(161, 161)
    for T in _random_poses(K, 6, seed=500, spread_px=10.0):
        full = render(model, T, K, box=(0, K.height_px, 0, K.width_px)).full()
        r0, r1, c0, c1 = project_bounds(model, T, K)
        inside = full[r0:r1, c0:c1].sum()
        assert full.sum() - inside <= 1e-12 * full.sum()
        # render's own box (project_bounds widened by half a cell at a pooled level) holds it at every level
        for level in range(len(model.levels)):
            whole = render(model, T, K, level=level, box=(0, K.height_px, 0, K.width_px)).path_mm.sum()
            assert abs(render(model, T, K, level=level).path_mm.sum() - whole) <= 1e-12 * whole


def test_explainable_mask_keeps_the_knee_side_of_a_cut_model():
    volume = _rod_and_knob(True)
    model = RenderModel.from_volume(volume)
    assert model.cut_point_mm is not None
    np.testing.assert_allclose(model.cut_normal, [0.0, 0.0, 1.0])
    K = _camera(161, 161)
    # a lateral view: the bone's S axis up the image (cam z), its R axis along the beam
    R = Rotation.from_rotvec([0.0, 0.3, 0.0]).as_matrix() @ np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0],
                                                                      [0.0, 0.0, 1.0]])  # tilted in the image
    T = _pose_at(R, 1000.0, (K.cx_px, K.cy_px), K)
    box = project_bounds(model, T, K)
    keep = explainable_mask(model, T, K, box)
    r0, c0 = box[0], box[2]

    def kept(p_bone):
        u, v = project_points(np.atleast_2d(p_bone), K, T)[0]
        return bool(keep[round(v) - r0, round(u) - c0])

    top = volume.voxel_to_bone(np.array([[15.0, 15.0, 100.0]]))[0]
    assert kept(model.centre_mm)  # the knee
    assert kept(top - [0.0, 0.0, 10.0])  # the rod, 10 mm below the cut (margin 5 mm)
    assert not kept(top)  # the cut face
    assert not kept(top - [0.0, 0.0, 3.0])  # within the 5 mm margin
    assert 0.3 < keep.mean() < 1.0
    # a whole bone (no cut): everything can be explained
    whole = RenderModel.from_volume(_rod_and_knob(False))
    assert whole.cut_point_mm is None
    assert explainable_mask(whole, T, K, box).all()


@pytest.mark.parametrize("factor", [0.995, 1.005])
def test_a_scaled_model_one_factor_deeper_casts_the_same_image(factor):
    """One view fixes depth only up to the model's scale (docs/registration.md, "The bone model's scale is
    the depth"): the model ``factor`` times as large, its rotation centre ``factor`` times as far along
    its viewing ray, renders the same box with every path ``factor`` times as long, at every level; its
    explainable part is the same but for the cut's margin, 5 mm at any scale. Measured: the paths equal to
    rounding; 0-2 of 3,762-8,932 explainable pixels differ."""
    model = RenderModel.from_volume(_rod_and_knob(True))
    big = model.scaled(factor)
    assert big.n_voxels == model.n_voxels and big.source.endswith(f"scaled x{factor:g}")
    np.testing.assert_allclose(big.levels[0].weights_mm3.sum(), factor**3 * model.levels[0].weights_mm3.sum())
    np.testing.assert_array_equal(big.centre_mm, model.centre_mm)
    K = _camera(161, 161)
    for T in _random_poses(K, 4, seed=640, spread_px=10.0):
        c_cam = T.R @ model.centre_mm + T.t_mm
        T_far = RigidTransform(T.R, factor * c_cam - T.R @ model.centre_mm, "cam", "bone")
        assert project_bounds(big, T_far, K) == project_bounds(model, T, K)
        for level in range(len(model.levels)):
            a, b = render(model, T, K, level=level), render(big, T_far, K, level=level)
            assert (a.row0, a.col0, a.path_mm.shape) == (b.row0, b.col0, b.path_mm.shape)
            np.testing.assert_allclose(b.path_mm, factor * a.path_mm, rtol=1e-9, atol=1e-12 * a.path_mm.max())
        box = project_bounds(model, T, K)
        assert np.sum(explainable_mask(big, T_far, K, box) != explainable_mask(model, T, K, box)) <= 3
    with pytest.raises(ValueError, match="model scale"):
        model.scaled(0.0)
    assert model.scaled(1.0).source == model.source


def test_a_ct_renders_its_attenuation_above_the_threshold():
    """A 10 mm ball of 1150 HU in 40 HU soft tissue: ``kind="ct"`` keeps (HU - 150) / 1000 = 1 per mm inside
    and nothing of the soft tissue, i.e. the ball's chord as for its bone fraction."""
    frac = _ball(10.0, n=33)
    ct = RenderModel.from_volume(_volume(40.0 + (1150.0 - 40.0) * frac), kind="ct")
    fraction = RenderModel.from_volume(_volume(frac))
    K = _camera()
    for T in _random_poses(K, 4, seed=600):
        image = render(ct, T, K).full()
        assert abs(_at(image, project_points(np.zeros((1, 3)), K, T)[0]) - 20.0) < CT_PATH_TOL_MM
        # partial-volume voxels at the surface count less (the threshold), so a little less mass
        ratio = image.sum() / render(fraction, T, K).full().sum()
        assert 0.98 < ratio < 0.995  # measured 0.9879
    with pytest.raises(ValueError, match="kind must be"):
        RenderModel.from_volume(_volume(frac), kind="mri")


def test_a_mesh_renders_its_chord(tmp_path):
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=10.0)
    path = tmp_path / "ball.stl"
    sphere.export(path)
    mesh = read_mesh(path)
    model = RenderModel.from_mesh(mesh)
    K = _camera()
    for T in _random_poses(K, 4, seed=700):
        image = render(model, T, K).full()
        uv = project_points(np.zeros((1, 3)), K, T)[0]
        # the exact chord of the polyhedron along the ray from the source through the bone origin (the
        # mesh's centre, p_bone = p_mesh - centre)
        source_bone = T.inverse().apply(np.zeros((1, 3)))[0]
        direction = -source_bone / np.linalg.norm(source_bone)
        hits = _ray_hits(sphere.triangles, source_bone + mesh.centre_mm, direction)
        assert len(hits) == 2
        chord = float(np.ptp(hits))
        assert abs(_at(image, uv) - chord) < BALL_PATH_TOL_MM
        assert np.hypot(*(_centroid(image) - uv)) < BALL_CENTROID_TOL_PX
