"""Conformance of the splatting renderer (:mod:`fluo_register.render`) with DiffDRR 0.6.1, the renderer
the thesis used (a pinned test dependency, ``requirements-test.txt``: without it this module fails).

* The pinned mapping from our conventions to DiffDRR's (:func:`diffdrr_setup`, :func:`diffdrr_pose`):
  detector flags, principal point and pose. Checked three ways: every DiffDRR ray passes through the
  centre of the pixel that :func:`fluo_common.camera.project_points` gives; DiffDRR renders one bright
  voxel at that pixel; its ``perspective_projection`` differs by exactly half a pixel (its pixel origin
  is the corner of the first pixel, ours its centre).
* Our render of the phantom femur's bone fraction against DiffDRR's Siddon render of the same volume,
  detector and pose, at 128x128, 256x256 and 324x332 (W x H, the phantom's detector): NCC and the
  centroid of the silhouette (path above 1 mm).

DiffDRR takes 1-10 s per femur render here (2 cores): with the phantom session (15 s) the module takes
about 45 s; three femur renders, the rest are tiny volumes.
"""

from __future__ import annotations

import sys
from pathlib import Path
from types import SimpleNamespace
from typing import TYPE_CHECKING

import numpy as np
import pytest
import torch

from fluo_common.camera import Intrinsics, project_points
from fluo_common.io.volume import Volume, read_volume
from fluo_common.transforms import Pose6, RigidTransform
from fluo_common.truth import load_truth
from fluo_register.render import RenderModel, project_bounds, render

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from _segment_helpers import make_phantoms

if TYPE_CHECKING:
    from diffdrr.drr import DRR
    from diffdrr.pose import RigidTransform as DiffdrrTransform


def _dd() -> SimpleNamespace:
    """DiffDRR and torchio, imported when a test renders: torchio imports SimpleITK, after which ezc3d can
    no longer write a C3D in this process (tests/_segment_helpers.py), and pytest imports every test
    module at collection. A pinned test dependency: missing, the tests fail (ModuleNotFoundError)."""
    from diffdrr.data import read
    from diffdrr.drr import DRR
    from diffdrr.pose import convert
    from torchio import ScalarImage

    return SimpleNamespace(read=read, DRR=DRR, convert=convert, ScalarImage=ScalarImage)

#: DiffDRR 0.6.1's camera with its defaults (``orientation="AP"``, ``reverse_x_axis=True``) is the thesis
#: frame turned 180 deg about the vertical (a mirrored image); these two reproduce ``fluo_common.camera``:
#: ``"PA"``'s reorientation maps DiffDRR's detector frame (x along columns, y up the image, z along the
#: beam) onto ours (x, beam, up), and ``reverse_x_axis=False`` keeps columns increasing with x.
DIFFDRR_ORIENTATION = "PA"
DIFFDRR_REVERSE_X_AXIS = False
#: ``DRR.perspective_projection`` returns ``project_points + 0.5`` px (its pixel origin is the corner).
DIFFDRR_PIXEL_OFFSET_PX = 0.5
#: Source-to-detector distance handed to DiffDRR (mm). Only ``fx = sdd / delx`` matters to the image; the
#: detector plane lies beyond the bone.
DIFFDRR_SDD_MM = 2000.0

#: Conformance bounds (issue 14): NCC of the path-length images, silhouette centroid offset (px).
#: Measured at 128x128, 256x256, 324x332: NCC 0.99967, 0.99993, 0.99996; silhouette offsets 0.28, 0.25,
#: 0.28 px, ours up the image (rows). The silhouette offset is our kernel's tent (1 px wide) against
#: DiffDRR's point samples: it widens the outline most where the path drops most steeply, at the femur's
#: flat proximal cut, the top of the image. The images' mass centroids agree to 0.0054 px and their
#: masses to 2.1e-4 (measured), bounded here by MASS_CENTROID_TOL_PX and MASS_RTOL.
NCC_MIN = 0.99
SILHOUETTE_CENTROID_TOL_PX = 0.5
MASS_CENTROID_TOL_PX = 0.02
MASS_RTOL = 1e-3
#: Silhouette: path above this (mm).
SILHOUETTE_PATH_MM = 1.0
#: One bright voxel: |centroid of DiffDRR's image - project_points| (px): measured 0.0115 px at most (and
#: 0.0015 px for ours); a half-pixel convention error would show as 0.5 px, a mirror as tens.
VOXEL_CENTROID_TOL_PX = 0.05
#: DiffDRR's rays against project_points (px): measured 3.3e-5 px (its geometry is float32).
RAY_TOL_PX = 1e-3
#: The detectors (W, H) of the conformance test.
DETECTORS = [(128, 128), (256, 256), (324, 332)]


def diffdrr_setup(volume: Volume, intrinsics: Intrinsics, *, renderer: str = "siddon",
                  values: np.ndarray | None = None) -> DRR:
    """DiffDRR 0.6.1 set up to render ``volume`` in the camera ``intrinsics`` (the pinned mapping).

    The density is ``values`` (default the volume's data, a bone fraction) as it is: DiffDRR's ``read``
    rescales HU into [0, 1], which is replaced. The affine is the voxel spacing, so that ``read``'s
    centring (the volume's centre voxel at the world origin) makes DiffDRR's world our bone frame.
    DiffDRR puts pixel ``(c, r)`` at ``x = delx (c - (W - 1) / 2) + x0`` and ``y = dely ((H - 1) / 2 - r)
    + y0`` on its detector, so our principal point ``(cx, cy)`` is ``x0 = delx ((W - 1) / 2 - cx)`` and
    ``y0 = dely (cy - (H - 1) / 2)``.
    """
    data = np.asarray(volume.data if values is None else values, dtype=np.float32)
    affine = np.diag([*np.asarray(volume.spacing_mm, float), 1.0])
    dd = _dd()
    subject = dd.read(dd.ScalarImage(tensor=torch.from_numpy(data)[None], affine=affine),
                      orientation=DIFFDRR_ORIENTATION)
    subject.density.set_data(torch.from_numpy(data)[None])
    K = intrinsics
    delx, dely = DIFFDRR_SDD_MM / K.fx_px, DIFFDRR_SDD_MM / K.fy_px
    return _dd().DRR(subject, sdd=DIFFDRR_SDD_MM, height=K.height_px, width=K.width_px, delx=delx, dely=dely,
               x0=delx * ((K.width_px - 1) / 2.0 - K.cx_px), y0=dely * (K.cy_px - (K.height_px - 1) / 2.0),
               reverse_x_axis=DIFFDRR_REVERSE_X_AXIS, renderer=renderer)


def diffdrr_pose(T_cam_from_bone: RigidTransform) -> DiffdrrTransform:
    """DiffDRR's pose of the camera for our ``T_cam_from_bone``: its ``convert(rotation, translation,
    parameterization="euler_angles", convention="ZXY")`` builds ``T_bone_from_cam = [R | R x]``, so the
    arguments are :meth:`fluo_common.transforms.Pose6.diffdrr_convert_args`."""
    rotation, translation, convention = Pose6.from_T_cam_from_bone(T_cam_from_bone).diffdrr_convert_args()
    return _dd().convert(torch.tensor(rotation, dtype=torch.float32)[None],
                   torch.tensor(translation, dtype=torch.float32)[None],
                   parameterization="euler_angles", convention=convention)


def diffdrr_render(drr: DRR, T_cam_from_bone: RigidTransform) -> np.ndarray:
    """DiffDRR's image (H, W), float64."""
    with torch.no_grad():
        return drr(diffdrr_pose(T_cam_from_bone))[0, 0].double().numpy()


def _ncc(a: np.ndarray, b: np.ndarray) -> float:
    a, b = a - a.mean(), b - b.mean()
    return float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum()))


def _centroid(image: np.ndarray) -> np.ndarray:
    rows, cols = np.mgrid[0:image.shape[0], 0:image.shape[1]]
    return np.array([(image * cols).sum(), (image * rows).sum()]) / image.sum()


def phantom_detector(K: Intrinsics, width: int, height: int) -> Intrinsics:
    """The phantom's view on a ``width x height`` detector: the same field of view, scaled to fit."""
    s = min(width / K.width_px, height / K.height_px)
    return Intrinsics(K.fx_px * s, K.fy_px * s, (width - 1) / 2.0 + (K.cx_px - (K.width_px - 1) / 2.0) * s,
                      (height - 1) / 2.0 + (K.cy_px - (K.height_px - 1) / 2.0) * s, width, height)


def phantom_femur(session: Path) -> tuple[Volume, RenderModel, Intrinsics, RigidTransform]:
    """A phantom session's femur (bone fraction), its model, its camera and the true pose of the frame
    whose femur lies inside the image and nearest its centre."""
    truth = load_truth(session)
    K = Intrinsics(**truth.info["intrinsics"])
    volume = read_volume(session / "bone" / "femur.nii.gz")
    model = RenderModel.from_volume(volume)
    best = None
    for i in range(len(truth.T_cam_from_bone)):
        T = truth.T_cam_from_bone_at(i)
        b = project_bounds(model, T, K, margin_px=0)
        if b is None or b[0] == 0 or b[2] == 0 or b[1] == K.height_px or b[3] == K.width_px:
            continue  # the femur must lie inside the image
        off = np.hypot((b[2] + b[3]) / 2 - K.cx_px, (b[0] + b[1]) / 2 - K.cy_px)
        if best is None or off < best[0]:
            best = (off, T)
    if best is None:
        raise AssertionError(f"{session}: no frame of the phantom session shows the whole femur")
    return volume, model, K, best[1]


#: The phantom session of the conformance test and of the render benchmark.
PHANTOM_CONFIG = {"seed": 3, "scale": 0.25, "seconds": 1.0}


@pytest.fixture(scope="module")
def femur(tmp_path_factory):
    (session,) = make_phantoms([(tmp_path_factory.mktemp("diffdrr") / "walk", PHANTOM_CONFIG)])
    return phantom_femur(session)


def _voxel_pose(volume: Volume, ijk: tuple[int, int, int], K: Intrinsics, uv: tuple[int, int],
                depth_mm: float) -> RigidTransform:
    """A pose (rotated about the beam) putting voxel ``ijk``'s centre on the ray of pixel ``uv``."""
    c, s = np.cos(0.4), np.sin(0.4)
    R = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    p_cam = np.array([(uv[0] - K.cx_px) * depth_mm / K.fx_px, depth_mm, -(uv[1] - K.cy_px) * depth_mm / K.fy_px])
    return RigidTransform(R, p_cam - R @ volume.voxel_to_bone(np.array([ijk]))[0], "cam", "bone")


@pytest.mark.parametrize(("width", "height"), DETECTORS)
def test_diffdrr_rays_pass_through_the_pixels_project_points_gives(width, height):
    volume = Volume(path=Path("synthetic"), data=np.ones((3, 4, 5), np.float32), spacing_mm=np.full(3, 2.0),
                    affine_ras=np.eye(4))
    K = Intrinsics(1000.0 * width / 324, 1000.0 * width / 324, 0.4 * width, 0.55 * height, width, height)
    drr = diffdrr_setup(volume, K)
    T = _voxel_pose(volume, (1, 2, 3), K, (width // 3, height // 2), 900.0)
    _, target = drr.detector(diffdrr_pose(T), None)  # world (= bone) points on each pixel's ray, row-major
    uv = project_points(target[0].double().numpy(), K, T)
    rows, cols = np.divmod(np.arange(width * height), width)
    np.testing.assert_allclose(uv, np.stack([cols, rows], axis=1), atol=RAY_TOL_PX)


@pytest.mark.parametrize(("width", "height"), DETECTORS)
def test_diffdrr_renders_one_bright_voxel_where_project_points_puts_it(width, height):
    """One voxel projecting to ~5.4 px, its centre on a pixel centre: the pixels it covers lie
    symmetrically about it, so the centroid of DiffDRR's (point-sampled) image is that pixel exactly
    when the conventions agree, and off by the shift (0.5 px, or a mirror) when they do not."""
    K = phantom_detector(Intrinsics(1093.75, 1093.75, 161.5, 165.5, 324, 332), width, height)
    depth = 1000.0
    spacing = 5.4 * depth / K.fx_px
    data = np.zeros((5, 5, 5), np.float32)
    ijk = (3, 1, 2)
    data[ijk] = 1.0
    volume = Volume(path=Path("synthetic"), data=data, spacing_mm=np.full(3, spacing), affine_ras=np.eye(4))
    target = (round(0.3 * width), round(0.7 * height))
    T = _voxel_pose(volume, ijk, K, target, depth)
    p_bone = volume.voxel_to_bone(np.array([ijk]))
    uv = project_points(p_bone, K, T)[0]
    np.testing.assert_allclose(uv, target, atol=1e-9)
    drr = diffdrr_setup(volume, K)
    image = diffdrr_render(drr, T)
    assert np.hypot(*(_centroid(image) - uv)) < VOXEL_CENTROID_TOL_PX
    ours = render(RenderModel.from_volume(volume), T, K).full()
    assert np.hypot(*(_centroid(ours) - uv)) < VOXEL_CENTROID_TOL_PX
    # DiffDRR's own projection of a point: pixel corners at integers
    projected = drr.perspective_projection(diffdrr_pose(T), torch.tensor(p_bone, dtype=torch.float32)[None])
    np.testing.assert_allclose(projected[0, 0].double().numpy() - DIFFDRR_PIXEL_OFFSET_PX, uv, atol=RAY_TOL_PX)


@pytest.mark.parametrize(("width", "height"), DETECTORS)
def test_render_conforms_to_diffdrr_siddon_on_the_phantom_femur(femur, width, height, record_property):
    volume, model, K_phantom, T = femur
    K = phantom_detector(K_phantom, width, height)
    reference = diffdrr_render(diffdrr_setup(volume, K), T)
    ours = render(model, T, K).full()
    ncc = _ncc(ours, reference)
    offset = _centroid(ours > SILHOUETTE_PATH_MM) - _centroid(reference > SILHOUETTE_PATH_MM)
    record_property("ncc", ncc)
    record_property("silhouette_centroid_offset_px", offset.tolist())
    print(f"{width}x{height}: NCC {ncc:.5f}, silhouette centroid offset {offset.round(3)} px, "
          f"mass ratio {ours.sum() / reference.sum():.5f}")
    assert ncc >= NCC_MIN
    assert np.hypot(*offset) < SILHOUETTE_CENTROID_TOL_PX
    assert np.hypot(*(_centroid(ours) - _centroid(reference))) < MASS_CENTROID_TOL_PX
    assert abs(ours.sum() / reference.sum() - 1.0) < MASS_RTOL
