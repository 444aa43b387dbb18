"""A synthetic distal femur and CGM2.5 thigh markers placed on it, for tests and examples.

Not a phantom session (that is :mod:`fluo_mocap_bringup.phantom`): just enough anatomy to exercise
the cubes with known answers. The femur is a voxelised union of a shaft cylinder and two condyle
ellipsoids in the bone frame (RAS, origin at the grid centre, as
:func:`fluo_common.io.volume.read_volume` defines it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fluo_common.transforms import RigidTransform
from fluo_init.cubes import LEGS, ReferenceCube

__all__ = ["SyntheticFemur", "place_markers", "synthetic_femur"]


@dataclass(frozen=True)
class SyntheticFemur:
    """Mask volume and what is known about it.

    Attributes
    ----------
    mask : ndarray bool, shape (I, J, K)
        Axes R, A, S.
    spacing_mm : ndarray, shape (3,)
    points_mm : ndarray, shape (N, 3)
        Bone-frame coordinates of the mask voxels.
    shaft_direction : ndarray, shape (3,)
        True (unit, proximal) shaft axis.
    medial_centre_mm, lateral_centre_mm : ndarray, shape (3,)
        Condyle ellipsoid centres.
    leg : str
    """

    mask: np.ndarray
    spacing_mm: np.ndarray
    points_mm: np.ndarray
    shaft_direction: np.ndarray
    medial_centre_mm: np.ndarray
    lateral_centre_mm: np.ndarray
    leg: str

    def bone_points(self, mask: np.ndarray) -> np.ndarray:
        """Same contract as ``Volume.bone_points``."""
        idx = np.argwhere(mask)
        n = np.asarray(mask.shape)
        return (idx - (n - 1) / 2.0) * self.spacing_mm

    @property
    def data(self) -> np.ndarray:
        return self.mask.astype(np.uint8)


def synthetic_femur(
    *, leg: str = "left", shaft_length_mm: float = 150.0, tilt_deg: float = 0.0, spacing_mm: float = 1.0,
    condyle_offset_mm: float = 22.0,
) -> SyntheticFemur:
    """Voxelise a simple distal femur.

    Parameters
    ----------
    leg : {"left", "right"}
        A left femur has its medial condyle at +x (RAS).
    shaft_length_mm : float
        Shaft length above the condyles (short, 20 mm, like the thesis' MRI; long for the PCA axis).
    tilt_deg : float
        Shaft tilt about the anterior (y) axis, towards +x for positive angles.
    spacing_mm : float
        Isotropic voxel size.
    condyle_offset_mm : float
        Distance of each condyle centre from the midline.
    """
    if leg not in LEGS:
        raise ValueError(f"leg must be one of {', '.join(LEGS)}; got {leg!r}")
    sp = float(spacing_mm)
    ext = np.array([120.0, 90.0, 60.0 + shaft_length_mm])
    n = np.maximum(np.round(ext / sp).astype(int), 8)
    axes = [(np.arange(k) - (k - 1) / 2.0) * sp for k in n]
    X, Y, Z = np.meshgrid(*axes, indexing="ij")
    z0 = axes[2][0] + 28.0  # condyle centres 28 mm above the grid bottom
    a = np.radians(tilt_deg)
    d = np.array([np.sin(a), 0.0, np.cos(a)])
    side = 1.0 if leg == "left" else -1.0  # medial at +x for a left femur
    med = np.array([side * condyle_offset_mm, -5.0, z0])
    lat = np.array([-side * condyle_offset_mm, -5.0, z0])
    radii = np.array([15.0, 26.0, 21.0])
    mask = np.zeros(n, dtype=bool)
    for c in (med, lat):
        mask |= (((X - c[0]) / radii[0]) ** 2 + ((Y - c[1]) / radii[1]) ** 2 + ((Z - c[2]) / radii[2]) ** 2) <= 1
    base = np.array([0.0, 0.0, z0 + 5.0])
    P = np.stack([X - base[0], Y - base[1], Z - base[2]], axis=-1)
    s = P @ d
    radial = np.linalg.norm(P - s[..., None] * d, axis=-1)
    mask |= (s >= 0) & (s <= shaft_length_mm + 15.0) & (radial <= 13.0)
    # the metaphysis: a block joining the condyles to the shaft
    mask |= (np.abs(X) <= condyle_offset_mm) & (np.abs(Y + 5.0) <= 18.0) & (Z >= z0) & (Z <= z0 + 18.0)
    femur = SyntheticFemur(mask, np.full(3, sp), np.zeros((0, 3)), d, med, lat, leg)
    return SyntheticFemur(mask, femur.spacing_mm, femur.bone_points(mask), d, med, lat, leg)


def place_markers(
    cube: ReferenceCube,
    T_mocap_from_bone: RigidTransform,
    *,
    prefix: str,
    skin_mm: float = 0.0,
    rng: np.random.Generator | None = None,
    noise_mm: float = 0.0,
) -> dict[str, np.ndarray]:
    """CGM2.5 knee and thigh markers for a bone cube, in the MoCap frame.

    ``KNM`` / ``KNE`` sit ``skin_mm`` outside the cube's medial / lateral points along the epicondylar
    axis; ``THAD`` / ``THAP`` on a line parallel to the cube's ``v`` axis in front of the thigh; ``THI``
    lateral, 200 mm up. With ``skin_mm = 0`` and no noise the MoCap cube equals the bone cube.
    """
    u, v = cube.u, cube.v
    anterior = np.array([0.0, 1.0, 0.0])
    anterior = anterior - (anterior @ u) * u - (anterior @ v) * v
    anterior /= np.linalg.norm(anterior)
    mid = cube.midpoint_mm
    bone = {
        prefix + "KNM": cube.medial_mm - skin_mm * u,
        prefix + "KNE": cube.lateral_mm + skin_mm * u,
        prefix + "THAD": mid + 110.0 * v + 55.0 * anterior,
        prefix + "THAP": mid + 260.0 * v + 55.0 * anterior,
        prefix + "THI": mid + 200.0 * v + (0.5 * cube.length_mm + 45.0) * u,
    }
    out = {}
    for lab, p in bone.items():
        q = T_mocap_from_bone.apply(p)
        if noise_mm and rng is not None:
            q = q + rng.normal(0.0, noise_mm, 3)
        out[lab] = q
    return out
