"""What a session kind contributes to a phantom session: the :class:`Scene` the walk
(:mod:`.generator`), the calibration box (:mod:`.box`) and the pendulum (:mod:`.pendulum`) each build and
:func:`fluo_mocap_bringup.phantom.generator.generate` turns into files. Its own module, so that the scene
builders and the generator do not import each other."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fluo_mocap_bringup.phantom.anatomy import Primitive
from fluo_mocap_bringup.phantom.markers import MarkerSpec

__all__ = ["Scene"]


@dataclass
class Scene:
    """What a session kind contributes (all positions mm, frame ``mocap``)."""

    specs: list[MarkerSpec]
    prefixes: list[str]
    poses: Callable[[np.ndarray], dict[str, np.ndarray]]
    drivers: Callable[[np.ndarray], dict[str, Any]] | None
    render_items: Callable[[float], list[tuple[Primitive, np.ndarray]]]
    bead_labels: set[str]
    aim_mocap_mm: np.ndarray
    trial: str
    T_mocap_from_bone: Callable[[np.ndarray], np.ndarray] | None = None
    extras: dict[str, Any] = field(default_factory=dict)
    n_exposures: int | None = None  # None: seconds * rate
    ideal: bool = False
    fz: Callable[[np.ndarray], np.ndarray] | None = None
    #: (MeshSolid, T_mocap_from_segment) at a MoCap time: closed meshes rendered by exact path lengths
    render_meshes: Callable[[float], list[tuple[Any, np.ndarray]]] | None = None
    #: T_mocap_from_femur (N, 4, 4) at MoCap times, when the femur is a mesh (for T_cam_from_mesh)
    T_mocap_from_femur: Callable[[np.ndarray], np.ndarray] | None = None
