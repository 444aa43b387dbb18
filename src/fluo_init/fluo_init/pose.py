"""The MoCap-based initial femur pose: cube alignment, chaining with the camera pose, 6-DoF (thesis 2.2).

Chain of transforms (thesis 2.2.2 - 2.2.4, names as in :mod:`fluo_common.transforms`)::

    T_bone_from_mocap = least-squares fit of the MoCap cube onto the bone cube   (kabsch)
    T_cam_from_bone   = T_cam_from_mocap @ T_bone_from_mocap.inverse()
    T_bone_from_cam   = T_cam_from_bone.inverse()         (the thesis' T_cam^bone, DiffDRR's pose)
    6-DoF             = Pose6.from_T_cam_from_bone(T_cam_from_bone)
                        (z-y-x Euler angles of R of T_bone_from_cam, t_used = -R^T t)

The renderer gets the inverse back with ``Pose6.T_bone_from_cam()``; DiffDRR's own ``convert`` takes
``Pose6.diffdrr_convert_args()``. Nothing here re-implements the convention: it lives in fluo_common.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fluo_common.frames import BONE, CAM, MOCAP
from fluo_common.transforms import AlignmentResult, Pose6, RigidTransform, kabsch
from fluo_init.cubes import (
    CONSTRUCTIONS,
    DISTAL_MM,
    LEGS,
    SHAFT_METHODS,
    MissingMarkersError,
    ReferenceCube,
    bone_cube,
    cube_anchors,
    mocap_cube,
    required_markers,
)
from fluo_init.shaft_axis import ShaftAxis, bone_shaft_axis

__all__ = [
    "BONE_AXES",
    "BoneModel",
    "InitConfig",
    "InitialPose",
    "Initializer",
    "align_cubes",
    "chain_camera",
]

#: Bone-cube shaft axis choices: ``auto`` = principal axis of the shaft part with the documented
#: fallback (:mod:`fluo_init.shaft_axis`), ``ras_superior`` = the thesis' ``[0, 0, 1]``.
BONE_AXES = ("auto", "ras_superior")


@dataclass(frozen=True)
class InitConfig:
    """Every default of the initial-pose estimate; ROS parameters and CLI flags fill it.

    Attributes
    ----------
    leg : {"left", "right"}
        Target leg (decides the marker prefix and which x extreme of the bone is medial).
    shaft_method : {"AD_AP", "THI"}
        MoCap shaft definition (thesis 2.2.4; the thesis kept AD_AP).
    construction : {"midpoint", "thesis"}
        Cube anchors (:mod:`fluo_init.cubes`); ``thesis`` reproduces its half-width depth offset.
    bone_axis : {"auto", "ras_superior"}
        Bone-cube shaft direction.
    band_halfwidth_mm, fraction : float
        Epicondyle extraction (thesis: 10 mm, 1 %).
    band_centre_y_mm : float or None
        0 = the thesis' band about the volume centre; None = centred on the distal bone (see
        :func:`fluo_init.cubes.epicondyles_from_points`).
    epicondyle_distal_mm : float or None
        The epicondyles are searched within this many mm of the bone's distal end
        (:data:`fluo_init.cubes.DISTAL_MM`, 50); None = the whole band, as the thesis.
    """

    leg: str = "left"
    shaft_method: str = "AD_AP"
    construction: str = "midpoint"
    bone_axis: str = "auto"
    band_halfwidth_mm: float = 10.0
    band_centre_y_mm: float | None = 0.0
    fraction: float = 0.01
    epicondyle_distal_mm: float | None = DISTAL_MM

    def __post_init__(self) -> None:
        for name, allowed in (("leg", LEGS), ("shaft_method", SHAFT_METHODS),
                              ("construction", CONSTRUCTIONS), ("bone_axis", BONE_AXES)):
            v = getattr(self, name)
            if v not in allowed:
                raise ValueError(f"InitConfig.{name} must be one of {', '.join(allowed)}; got {v!r}")
        if not self.band_halfwidth_mm > 0:
            raise ValueError(f"InitConfig.band_halfwidth_mm must be positive, got {self.band_halfwidth_mm}")
        if not 0 < self.fraction <= 0.5:
            raise ValueError(f"InitConfig.fraction must be in (0, 0.5], got {self.fraction}")
        if self.epicondyle_distal_mm is not None and not self.epicondyle_distal_mm > 0:
            raise ValueError(f"InitConfig.epicondyle_distal_mm must be positive or None, got "
                             f"{self.epicondyle_distal_mm}")

    @property
    def prefix(self) -> str:
        return "L" if self.leg == "left" else "R"


@dataclass(frozen=True)
class BoneModel:
    """What the initial pose needs of the segmented bone, computed once per session.

    Attributes
    ----------
    cube : ReferenceCube
        The bone cube (frame ``bone``).
    shaft : ShaftAxis
        The shaft direction used and how it was found.
    """

    cube: ReferenceCube
    shaft: ShaftAxis

    @classmethod
    def from_points(cls, points_mm: np.ndarray, config: InitConfig) -> BoneModel:
        """Build from femur voxel coordinates in the bone frame, shape (N, 3)."""
        if config.bone_axis == "auto":
            shaft = bone_shaft_axis(points_mm)
        else:
            shaft = ShaftAxis(np.array([0.0, 0.0, 1.0]), "ras_superior", "requested", 0.0, 0.0)
        anchor = cube_anchors(config.construction)[0]
        cube = bone_cube(
            points_mm, leg=config.leg, shaft_direction=shaft.direction, anchor=anchor,
            band_halfwidth_mm=config.band_halfwidth_mm, band_centre_y_mm=config.band_centre_y_mm,
            fraction=config.fraction, distal_mm=config.epicondyle_distal_mm,
        )
        return cls(cube, shaft)

    @classmethod
    def from_volume(cls, volume, config: InitConfig, *, threshold: float = 0.5, source=None) -> BoneModel:
        """Build from a :class:`fluo_common.io.volume.Volume` holding a femur mask, label map or
        partial-volume bone fraction: voxels with ``data >= threshold`` are bone.

        Parameters
        ----------
        volume : fluo_common.io.volume.Volume
            Read by the caller (:func:`fluo_common.io.volume.read_volume`).
        config : InitConfig
        threshold : float
        source : path or str, optional
            Where the volume came from; errors start with it.

        Raises
        ------
        ValueError
            No bone voxel, or a bone cube that cannot be built (prefixed with ``source``).
        """
        try:
            mask = np.asarray(volume.data) >= threshold
            if not mask.any():
                raise ValueError(f"bone volume has no voxel >= {threshold}: not a segmented femur")
            return cls.from_points(volume.bone_points(mask), config)
        except ValueError as exc:
            if source is None:
                raise
            raise ValueError(f"{source}: {exc}") from None


@dataclass(frozen=True)
class InitialPose:
    """One initial pose estimate; ``ok`` False carries the reason instead of a guess.

    Attributes
    ----------
    ok : bool
    reason : str
        Empty when ok; names the missing markers otherwise.
    missing : tuple[str, ...]
        Missing marker labels (empty when ok or for other failures).
    T_cam_from_bone : RigidTransform or None
    T_bone_from_mocap : RigidTransform or None
    pose6 : Pose6 or None
        DiffDRR-convention 6-DoF of ``T_bone_from_cam``.
    cube_rms_mm : float
        RMS residual of the cube fit (0 up to rounding: the cubes are congruent by construction).
    """

    ok: bool
    reason: str = ""
    missing: tuple[str, ...] = ()
    T_cam_from_bone: RigidTransform | None = None
    T_bone_from_mocap: RigidTransform | None = None
    pose6: Pose6 | None = None
    cube_rms_mm: float = float("nan")
    mocap_cube: ReferenceCube | None = field(default=None, repr=False)

    def __bool__(self) -> bool:
        return self.ok


def align_cubes(mocap: ReferenceCube, bone: ReferenceCube) -> AlignmentResult:
    """Least-squares rigid fit of the MoCap cube's vertices onto the bone cube's: ``T_bone_from_mocap``
    (thesis 2.2.4, "point-based registration"), via :func:`fluo_common.transforms.kabsch`."""
    if mocap.frame != MOCAP or bone.frame != BONE:
        raise ValueError(f"align_cubes needs a '{MOCAP}' cube and a '{BONE}' cube, got "
                         f"{mocap.frame!r} and {bone.frame!r}")
    return kabsch(mocap.vertices(), bone.vertices(), to_frame=BONE, from_frame=MOCAP)


def chain_camera(T_bone_from_mocap: RigidTransform, T_cam_from_mocap: RigidTransform) -> RigidTransform:
    """``T_cam_from_bone = T_cam_from_mocap @ T_mocap_from_bone`` (thesis 2.2.2; its
    ``T_cam^bone = T_MC^bone . T_cam^MC`` is the inverse of this, ``T_bone_from_cam``)."""
    if T_cam_from_mocap.to_frame != CAM:
        raise ValueError(f"camera pose must be T_cam_from_mocap, got {T_cam_from_mocap.name}")
    return T_cam_from_mocap @ T_bone_from_mocap.inverse()


class Initializer:
    """The initial-pose estimator of one session: the bone cube is built once, then every synced
    frame costs a cube and an 8-point fit.

    Parameters
    ----------
    bone : BoneModel
    config : InitConfig
    """

    def __init__(self, bone: BoneModel, config: InitConfig):
        self.bone = bone
        self.config = config
        self._mocap_anchor = cube_anchors(config.construction)[1]

    @property
    def required_markers(self) -> tuple[str, ...]:
        return required_markers(self.config.shaft_method, self.config.prefix)

    def estimate(
        self, markers_mm: dict[str, np.ndarray], T_cam_from_mocap: RigidTransform, *,
        shaft_method: str | None = None,
    ) -> InitialPose:
        """Initial ``T_cam_from_bone`` from the markers of one instant.

        Parameters
        ----------
        markers_mm : dict[str, ndarray (3,)]
            Marker positions in the MoCap frame (mm); absent or NaN = occluded.
        T_cam_from_mocap : RigidTransform
            The calibrated camera pose (inverse of ``/calib/camera``'s ``T_mocap_from_cam``).
        shaft_method : {"AD_AP", "THI"}, optional
            Overrides the configured method (evaluation runs both).

        Returns
        -------
        InitialPose
            ``ok`` False, naming the missing markers, when one is absent: nothing is guessed.
        """
        method = shaft_method or self.config.shaft_method
        try:
            cube = mocap_cube(
                markers_mm, prefix=self.config.prefix, method=method, length_mm=self.bone.cube.length_mm,
                anchor=self._mocap_anchor,
            )
        except MissingMarkersError as exc:
            return InitialPose(False, str(exc), exc.labels)
        except ValueError as exc:
            return InitialPose(False, f"degenerate marker geometry: {exc}")
        fit = align_cubes(cube, self.bone.cube)
        if not fit.ok:
            return InitialPose(False, f"cube alignment failed: {fit.reason}")
        T_cam_from_bone = chain_camera(fit.transform, T_cam_from_mocap)
        return InitialPose(
            True, T_cam_from_bone=T_cam_from_bone, T_bone_from_mocap=fit.transform,
            pose6=Pose6.from_T_cam_from_bone(T_cam_from_bone), cube_rms_mm=fit.rms_mm, mocap_cube=cube,
        )
