"""Which bone model a session's registration renders, and how its frame relates to ``files.bone``.

A session names the segmented femur (``files.bone``: the initializer's model, whose bone frame every
pose on the wire uses) and may add a CT-like intensity volume of the same bone (``files.bone_ct``). The
image metrics (WEMS, NED, NCC) need the CT: the radiograph shows a dense cortex around a lighter
cancellous core, and a uniform bone fraction puts the model's edges and intensity profile where the
image has none. Measured on realistic phantom frames (the minimum of the cost along the viewing ray
through the knee, 4 frames): NCC at -20, -20, -25, -25 mm with the bone fraction, 0, +15, 0, +5 mm with
the CT; NED at -35..-40 mm with the fraction, -10..+15 mm with the CT. SM compares silhouettes and keeps
the fraction (its silhouette level is set on it, :data:`fluo_register.render.SILHOUETTE_MM`).

The CT's bone frame is its own (RAS axes, origin at its volume centre, :mod:`fluo_common.io.volume`);
both volumes carry their scanner position (``affine_ras``), so ``T_bone_from_model`` is the shift between
the two volume centres in scanner coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fluo_common.io.volume import Volume, read_volume
from fluo_common.session import Session
from fluo_common.transforms import RigidTransform
from fluo_register.metrics import parse_metric
from fluo_register.render import RenderModel

__all__ = ["SessionModel", "session_model"]

#: Metrics that render the CT when the session has one.
_IMAGE_METRICS = ("wems", "ned", "ncc", "gc")


@dataclass(frozen=True, eq=False)
class SessionModel:
    """The model a registration renders and its frame.

    Attributes
    ----------
    model : RenderModel
    T_bone_from_model : RigidTransform
        From the rendered volume's bone frame to ``files.bone``'s (identity when it is ``files.bone``).
    source : str
        ``files.bone`` or ``files.bone_ct``, and why.
    """

    model: RenderModel
    T_bone_from_model: RigidTransform
    source: str

    def to_model(self, T_cam_from_bone: RigidTransform) -> RigidTransform:
        """A pose of ``files.bone`` as the pose of the rendered model."""
        # frames named "bone" on both sides: the renderer takes a T_cam_from_bone of its own volume
        return T_cam_from_bone @ self.T_bone_from_model

    def to_bone(self, T_cam_from_model: RigidTransform) -> RigidTransform:
        """The inverse of :meth:`to_model`."""
        return T_cam_from_model @ self.T_bone_from_model.inverse()

    @property
    def centre_in_bone_mm(self) -> np.ndarray:
        """The model's rotation centre in ``files.bone``'s frame (mm)."""
        return self.T_bone_from_model.apply(self.model.centre_mm)


def _scanner_centre(v: Volume) -> np.ndarray:
    A = np.asarray(v.affine_ras, float)
    lin = A[:3, :3]
    if not np.allclose(np.abs(lin), np.diag(np.abs(np.diag(lin))), atol=1e-3 * float(np.abs(lin).max())):
        raise ValueError(f"{v.path}: the volume's axes are oblique to the scanner's; its frame cannot be related "
                         "to files.bone by a shift")
    return (A @ np.r_[v.centre_ijk, 1.0])[:3]


def session_model(session: Session, metric: str) -> SessionModel:
    """The model to render for ``metric``: ``files.bone_ct`` (kind ``ct``) for the image metrics when the
    session has it, else ``files.bone`` (a bone fraction or mask).

    Raises
    ------
    ValueError
        No ``files.bone`` (the message names the field), or volumes whose frames cannot be related.
    """
    if session.bone_path is None:
        raise ValueError(f"{session.root / 'session.yaml'}: field 'files.bone' is missing: the registration "
                         "needs the segmented femur")
    parts = parse_metric(metric)
    bone = read_volume(session.bone_path)
    identity = RigidTransform.identity("bone", "bone")
    if session.bone_ct_path is None or not any(p in _IMAGE_METRICS for p in parts):
        why = "no files.bone_ct" if session.bone_ct_path is None else f"metric {metric} compares silhouettes"
        return SessionModel(RenderModel.from_volume(bone), identity, f"files.bone ({why})")
    ct = read_volume(session.bone_ct_path)
    shift = _scanner_centre(ct) - _scanner_centre(bone)
    return SessionModel(RenderModel.from_volume(ct, kind="ct"), RigidTransform(np.eye(3), shift, "bone", "bone"),
                        f"files.bone_ct (the image metrics need the cortex; shift {np.round(shift, 2).tolist()} mm "
                        "to files.bone)")
