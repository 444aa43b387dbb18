"""Bone surface meshes: reading and checking (STL, PLY, OBJ), the voxelisation and its bone frame."""

from __future__ import annotations

import hashlib
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh
import yaml
from conftest import REPO_ROOT, shared_file

from fluo_common.io.mesh import SurfaceMesh, _winding_fraction, mesh_to_volume, read_mesh
from fluo_common.io.volume import Volume, read_volume
from fluo_common.session import load_session

FIX = REPO_ROOT / "bags" / "fixtures"
TLEM2 = "bone/femur_r_TLEM2.stl"


def _export(tm: trimesh.Trimesh, path: Path) -> Path:
    tm.export(str(path))
    return path


def _raw(vertices, faces) -> trimesh.Trimesh:
    return trimesh.Trimesh(np.asarray(vertices, float), np.asarray(faces, np.int64), process=False)


def _surface(vertices, faces, path: str = "memory") -> SurfaceMesh:
    return SurfaceMesh(Path(path), np.asarray(vertices, np.float64), np.asarray(faces, np.int64), "")


@pytest.fixture(scope="module")
def tlem2(shared_data) -> SurfaceMesh:
    return read_mesh(shared_file(shared_data, TLEM2))


# --- reading and checking ------------------------------------------------------------------------------


def test_tlem2_femur_reads(tlem2, shared_data):
    m = tlem2
    assert m.n_faces == 75_486 and m.faces.shape == (75_486, 3) and m.faces.dtype == np.int64
    assert m.vertices_mm.dtype == np.float64 and m.vertices_mm.shape == (37_745, 3)
    tm = _raw(m.vertices_mm, m.faces)
    assert tm.is_watertight and tm.is_winding_consistent
    assert 413.5 < m.extent_mm.max() < 414.5  # the long axis is the file's y
    assert 455_000 < m.volume_mm3 < 457_000 and 56_000 < m.area_mm2 < 57_500
    np.testing.assert_allclose(m.volume_mm3, tm.volume, rtol=1e-12)
    np.testing.assert_allclose(m.centre_mm, m.bounds_mm.mean(axis=0), atol=1e-12)
    assert m.sha256 == hashlib.sha256(shared_file(shared_data, TLEM2).read_bytes()).hexdigest()


def test_open_mesh_refused(tmp_path):
    box = trimesh.creation.box((10.0, 20.0, 30.0))
    p = _export(_raw(box.vertices, box.faces[1:]), tmp_path / "open_box.stl")
    with pytest.raises(ValueError, match=r"open_box\.stl: open mesh, 3 boundary edge\(s\) \(not watertight\)"):
        read_mesh(p)


def test_degenerate_face_refused(tmp_path):
    # split face (a, b, c) at the midpoint M of a-b and close the seam with the zero-area face (a, b, M):
    # still closed, manifold and consistently wound, but one face has no area
    box = trimesh.creation.box((10.0, 20.0, 30.0))
    v = np.vstack([box.vertices, box.vertices[box.faces[0, :2]].mean(axis=0)])
    a, b, c = box.faces[0]
    M = len(v) - 1
    faces = np.vstack([box.faces[1:], [[a, M, c], [M, b, c], [a, b, M]]])
    assert _raw(v, faces).is_watertight
    p = _export(_raw(v, faces), tmp_path / "sliver.ply")
    with pytest.raises(ValueError, match=r"sliver\.ply: 1 degenerate \(zero-area\) face\(s\) of 14"):
        read_mesh(p)


def test_non_manifold_and_inconsistent_winding_refused(tmp_path):
    box = trimesh.creation.box((10.0, 20.0, 30.0))
    a, b = box.faces[0, :2]
    v = np.vstack([box.vertices, [[40.0, 40.0, 40.0]]])
    fin = np.vstack([box.faces, [[b, a, len(v) - 1]]])  # a third face on edge a-b
    p = _export(_raw(v, fin), tmp_path / "fin.ply")
    with pytest.raises(ValueError, match=r"fin\.ply: 1 non-manifold edge\(s\)"):
        read_mesh(p)
    flipped = box.faces.copy()
    flipped[3] = flipped[3, ::-1]
    p = _export(_raw(box.vertices, flipped), tmp_path / "flipped.obj")
    with pytest.raises(ValueError, match=r"flipped\.obj: inconsistent winding"):
        read_mesh(p)


def test_inward_normals_turned_outward(tmp_path):
    box = trimesh.creation.box((10.0, 20.0, 30.0))
    p = _export(_raw(box.vertices, box.faces[:, ::-1]), tmp_path / "inward.ply")
    m = read_mesh(p)
    assert m.volume_mm3 == pytest.approx(6000.0, rel=1e-9)
    np.testing.assert_array_equal(m.faces, box.faces)


def test_unreadable_and_empty_refused(tmp_path):
    rng = np.random.default_rng(0)
    (tmp_path / "noise.ply").write_bytes(rng.bytes(3000))
    with pytest.raises(ValueError, match=r"noise\.ply: unreadable mesh file"):
        read_mesh(tmp_path / "noise.ply")
    (tmp_path / "empty.stl").write_text("solid")
    with pytest.raises(ValueError, match=r"empty\.stl: empty mesh \(0 vertices, 0 faces\)"):
        read_mesh(tmp_path / "empty.stl")
    trimesh.PointCloud(rng.random((10, 3))).export(str(tmp_path / "cloud.ply"))
    with pytest.raises(ValueError, match=r"cloud\.ply: empty mesh"):
        read_mesh(tmp_path / "cloud.ply")
    (tmp_path / "bone.vtk").write_text("x")
    with pytest.raises(ValueError, match=r"bone\.vtk: unknown mesh format"):
        read_mesh(tmp_path / "bone.vtk")
    with pytest.raises(FileNotFoundError, match=r"missing\.stl"):
        read_mesh(tmp_path / "missing.stl")


def test_stl_ply_obj_read_back_alike(tmp_path):
    ico = trimesh.creation.icosphere(2, 10.0)
    got = {ext: read_mesh(_export(ico, tmp_path / f"ico.{ext}")) for ext in ("stl", "ply", "obj")}
    for ext in ("ply", "obj"):  # these keep the vertex order; PLY stores float32 coordinates
        np.testing.assert_array_equal(got[ext].faces, ico.faces)
        np.testing.assert_allclose(got[ext].vertices_mm, ico.vertices, atol=1e-6)
    for m in got.values():
        assert (m.n_vertices, m.n_faces) == (162, 320)
        assert m.volume_mm3 == pytest.approx(ico.volume, rel=1e-6)
        assert m.area_mm2 == pytest.approx(ico.area, rel=1e-6)
        np.testing.assert_allclose(m.bounds_mm, ico.bounds, atol=1e-6)
    assert len({m.sha256 for m in got.values()}) == 3


# --- voxelisation --------------------------------------------------------------------------------------


def _rotated(tm: trimesh.Trimesh, seed: int, shift=(0.0, 0.0, 0.0)) -> SurfaceMesh:
    R = trimesh.transformations.random_rotation_matrix(np.random.default_rng(seed).random(3))[:3, :3]
    return _surface(tm.vertices @ R.T + np.asarray(shift), tm.faces)


@pytest.mark.parametrize(("name", "voxel_mm"), [("sphere", 0.8), ("sphere", 1.0), ("box", 0.8), ("box", 0.37)])
def test_volume_agrees_with_the_mesh(name, voxel_mm):
    tm = trimesh.creation.icosphere(3, 20.0) if name == "sphere" else trimesh.creation.box((30.0, 17.0, 11.0))
    m = _rotated(tm, 0, shift=(10.3, -20.7, 55.1))
    v = mesh_to_volume(m, voxel_mm=voxel_mm)
    assert v.data.dtype == np.float32 and v.data.min() >= 0.0 and v.data.max() == 1.0
    # measured: sphere 6e-5 (0.8 mm) and 3e-4 (1.0 mm), rotated box 2e-5 and 5e-6
    assert abs(float(v.data.sum(dtype=np.float64)) * voxel_mm**3 / m.volume_mm3 - 1.0) < 5e-4


def test_grid_is_centred_on_the_bounding_box():
    m = _rotated(trimesh.creation.icosphere(3, 20.0), 1, shift=(10.3, -20.7, 55.1))
    for voxel_mm, margin in ((0.8, 2.0), (0.7, 0.0), (1.3, 5.0)):
        v = mesh_to_volume(m, voxel_mm=voxel_mm, margin_mm=margin)
        assert isinstance(v, Volume) and v.mesh is m and v.path == m.path
        np.testing.assert_array_equal(v.spacing_mm, [voxel_mm] * 3)
        # the volume centre is the AABB centre, so bone frame = mesh coordinates - centre_mm
        np.testing.assert_allclose(v.affine_ras @ np.r_[v.centre_ijk, 1.0], np.r_[m.centre_mm, 1.0], atol=1e-9)
        ijk = np.random.default_rng(2).uniform(0, 20, (30, 3))
        scanner = (v.affine_ras @ np.c_[ijk, np.ones(30)].T).T[:, :3]
        np.testing.assert_allclose(v.voxel_to_bone(ijk), scanner - m.centre_mm, atol=1e-9)
        # the grid holds the AABB plus the margin (voxel edges), and the bone is centred in it
        assert np.all(np.asarray(v.shape) * voxel_mm >= m.extent_mm + 2 * margin - 1e-9)
        assert np.all((np.asarray(v.shape) - 1) * voxel_mm < m.extent_mm + 2 * margin + voxel_mm)
        w = v.data.astype(np.float64)
        centroid = (v.bone_points(np.ones(v.shape, bool)) * w.reshape(-1, 1)).sum(axis=0) / w.sum()
        true_centroid = _raw(m.vertices_mm, m.faces).center_mass - m.centre_mm
        np.testing.assert_allclose(centroid, true_centroid, atol=0.02 * voxel_mm)


def test_sample_aligned_box_has_no_holes():
    # faces and corners exactly on column positions (voxel 0.5 mm, one column per voxel at its centre):
    # columns on the x = min, y = min faces count as inside, those on x = max, y = max as outside (the
    # (eps, eps**2) rule), so every column holds exactly 0 or the full 6 mm and the volume is exact; the
    # top and bottom face diagonals also pass exactly through columns
    box = trimesh.creation.box((10.5, 7.5, 6.0))
    m = _surface(box.vertices + np.array([10.0, -20.0, 30.0]), box.faces)
    v = mesh_to_volume(m, voxel_mm=0.5, margin_mm=1.75, subsamples=1)
    ux = (np.arange(v.shape[0]) - v.centre_ijk[0]) * 0.5
    assert np.isin([-5.25, 5.25], ux).all()
    chord = v.data.sum(axis=2, dtype=np.float64) * 0.5
    assert set(np.round(np.unique(chord), 9)) == {0.0, 6.0}
    assert np.count_nonzero(chord) == 21 * 15
    assert float(v.data.sum(dtype=np.float64)) * 0.125 == pytest.approx(10.5 * 7.5 * 6.0, abs=1e-9)
    full = mesh_to_volume(m, voxel_mm=1.0, subsamples=2)
    assert float(full.data.sum(dtype=np.float64)) == pytest.approx(10.5 * 7.5 * 6.0, abs=1e-9)


def test_octahedron_columns_through_vertices_and_edges():
    # columns at x = 0 and y = 0 run along projected edges and through both apexes: each column must
    # still hold exactly the chord 2 (r - |x| - |y|)
    r = 5.0
    octa = _surface([[r, 0, 0], [-r, 0, 0], [0, r, 0], [0, -r, 0], [0, 0, r], [0, 0, -r]],
                    [[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]])
    v = mesh_to_volume(octa, voxel_mm=0.5, margin_mm=1.25, subsamples=1)
    x = (np.arange(v.shape[0]) - v.centre_ijk[0]) * 0.5
    y = (np.arange(v.shape[1]) - v.centre_ijk[1]) * 0.5
    assert 0.0 in x and r in x
    expected = 2 * np.maximum(0.0, r - np.abs(x)[:, None] - np.abs(y)[None, :])
    np.testing.assert_allclose(v.data.sum(axis=2, dtype=np.float64) * 0.5, expected, atol=1e-6)


def _on_the_column_lattice(tm: trimesh.Trimesh, seed: int, voxel_mm: float, sub: int, margin: float):
    """A rotated sphere with every vertex's x and y moved onto a column of the grid it will get."""
    h = voxel_mm / sub
    R = trimesh.transformations.random_rotation_matrix(np.random.default_rng(seed).random(3))[:3, :3]
    v = tm.vertices @ R.T
    v[:, :2] = np.round(v[:, :2] / h) * h
    for ax in (0, 1):  # columns sit at half steps about the grid centre: fix the parity of the extent
        for _ in range(4):
            m = _surface(v, tm.faces)
            n = int(np.ceil((m.extent_mm[ax] + 2 * margin) / voxel_mm - 1e-9)) * sub
            cols = (np.arange(n) + 0.5 - n / 2) * h + m.centre_mm[ax]
            if np.isin(v[:, ax], cols).all():
                break
            v[np.argmax(v[:, ax]), ax] += h
    return _surface(v, tm.faces)


@pytest.mark.parametrize("seed", range(4))
def test_vertices_on_columns_do_not_leak(seed):
    m = _on_the_column_lattice(trimesh.creation.icosphere(3, 15.0), seed, 1.0, 2, 2.0)
    f = _winding_fraction(m, 1.0, 2.0, 2)  # before clipping: a missed or doubled crossing shows here
    assert f.min() > -1e-9 and f.max() < 1 + 1e-9
    assert np.abs(f[:, :, [0, -1]]).max() < 1e-9
    assert abs(f.sum() / m.volume_mm3 - 1.0) < 2e-3


def test_voxelisation_arguments_checked():
    m = _surface(trimesh.creation.box((1.0, 1.0, 1.0)).vertices, trimesh.creation.box((1.0, 1.0, 1.0)).faces)
    for kwargs, message in (({"voxel_mm": 0.0}, "voxel_mm"), ({"margin_mm": -1.0}, "margin_mm"),
                            ({"subsamples": 0}, "subsamples"), ({"subsamples": 1.5}, "subsamples")):
        with pytest.raises(ValueError, match=message):
            mesh_to_volume(m, **kwargs)


def test_tlem2_voxelisation_time_and_volume(tlem2):
    t0 = time.perf_counter()
    v = mesh_to_volume(tlem2)
    elapsed = time.perf_counter() - t0
    assert elapsed < 10.0, f"voxelising 75k triangles at 0.8 mm took {elapsed:.1f} s"  # measured 0.75 s
    assert v.shape == (94, 523, 148)
    assert abs(float(v.data.sum(dtype=np.float64)) * 0.8**3 / tlem2.volume_mm3 - 1) < 1e-4  # measured 1.6e-5
    f = _winding_fraction(tlem2, 0.8, 2.0, 2)
    assert f.min() > -1e-9 and f.max() < 1 + 1e-9 and np.abs(f[:, :, [0, -1]]).max() < 1e-9


def test_read_volume_takes_a_mesh(tmp_path):
    box = trimesh.creation.box((12.0, 8.0, 20.0))
    p = _export(_raw(box.vertices + np.array([100.0, 50.0, -30.0]), box.faces), tmp_path / "bone.STL")
    v = read_volume(p)
    assert v.mesh is not None and v.mesh.path == p and v.path == p
    np.testing.assert_allclose(v.spacing_mm, 0.8)
    np.testing.assert_allclose(v.affine_ras @ np.r_[v.centre_ijk, 1], [100.0, 50.0, -30.0, 1.0], atol=1e-9)
    pts = v.bone_points(v.data >= 0.5)
    assert np.abs(pts).max(axis=0) == pytest.approx([6.0, 4.0, 10.0], abs=0.8)
    with pytest.raises(ValueError, match=r"open\.obj: open mesh"):
        read_volume(_export(_raw(box.vertices, box.faces[2:]), tmp_path / "open.obj"))


def test_session_with_a_mesh_bone_loads(tmp_path):
    d = tmp_path / "walk"
    (d / "bone").mkdir(parents=True)
    shutil.copy(FIX / "tiny_walk.c3d", d / "trial.c3d")
    shutil.copy(FIX / "tiny_fluoro.dcm", d / "fluoro.dcm")
    _export(trimesh.creation.icosphere(2, 10.0), d / "bone" / "femur.stl")
    raw = yaml.safe_load((FIX / "session" / "session.yaml").read_text())
    raw["files"] = {"c3d": "trial.c3d", "fluoro": "fluoro.dcm", "bone": "bone/femur.stl"}
    (d / "session.yaml").write_text(yaml.safe_dump(raw))
    s = load_session(d)
    assert s.bone_path == (d / "bone" / "femur.stl").resolve()
    v = read_volume(s.bone_path)
    assert v.mesh is not None and v.mesh.n_faces == 320


# --- the bone model downstream -------------------------------------------------------------------------


def test_bone_model_from_the_tlem2_mesh(tlem2, shared_data):
    from fluo_init.pose import BoneModel, InitConfig

    # the file's own axes as RAS, straight through read_volume: builds (the numbers mean little, its
    # y is the long axis)
    bone = BoneModel.from_volume(read_volume(shared_file(shared_data, TLEM2)), InitConfig(leg="right"))
    assert np.isfinite(bone.cube.length_mm) and bone.cube.length_mm > 0
    # TLEM 2.0 axes are x anterior, y superior, z to the right: RAS = (z, x, y). The thesis' epicondyle
    # search takes the x extremes of a y band over the whole model, so it needs a distal femur, as an MRI
    # segmentation is: keep the distal 150 mm of the voxelised bone.
    ras = SurfaceMesh(tlem2.path, tlem2.vertices_mm[:, [2, 0, 1]].copy(), tlem2.faces, tlem2.sha256)
    v = mesh_to_volume(ras)
    z = (np.arange(v.shape[2]) - v.centre_ijk[2]) * v.spacing_mm[2]
    bone_z = z[np.flatnonzero(v.data.max(axis=(0, 1)) >= 0.5)]
    distal = v.data.copy()
    distal[:, :, z > bone_z.min() + 150.0] = 0
    model = BoneModel.from_volume(Volume(v.path, distal, v.spacing_mm, v.affine_ras, mesh=ras),
                                  InitConfig(leg="right", band_centre_y_mm=None))
    assert 75.0 < model.cube.length_mm < 80.0  # measured 77.0 mm (TLEM 2.0 epicondyles ~ 83 mm apart)
    assert abs(model.cube.u[0]) > 0.99  # the epicondylar axis is medial -> lateral along R
