"""Rigid transforms that name their frames, point-set alignment and Euler conventions.

Every numeric convention of the project is stated here once (see also :mod:`fluo_common.camera`).

Conventions
-----------
* A transform ``T_a_from_b`` maps coordinates of a point expressed in frame ``b`` to frame ``a``:
  ``p_a = R @ p_b + t``. Composition reads right to left and the frame names must chain:
  ``T_a_from_c = T_a_from_b @ T_b_from_c``; a mismatch raises ``ValueError``.
* Lengths are millimetres in every core module (``t_mm``); metres appear only on the wire
  (:mod:`fluo_common.ros.messages`).
* Euler angles are a *named* part of a pose (:data:`EULER_ORDERS`); both are intrinsic and compose the
  per-axis matrices left to right, as DiffDRR's ``convert(..., parameterization="euler_angles",
  convention=...)`` (pytorch3d) and scipy's upper-case sequences do:

  - ``"ZXY"``: ``R = Rz(alpha) @ Rx(beta) @ Ry(gamma)``, the default (:data:`DEFAULT_EULER_ORDER`).
    The thesis's text (2.2.4) says z-y-x, but its numbers follow ZXY: in Table 3.1 the lateral trials
    read (96.3, -1.1, 14.7), (93.0, -3.3, -23.0), (91.3, -3.2, -18.2) deg; the *third* angle swings
    with the gait phase (the thigh's tilt in the image plane, a rotation about the beam, camera y) and
    the middle one stays near constant. Under ZXY with the bone's long axis near the image vertical in
    a lateral view, gamma (about y, applied first to the bone) is that in-plane tilt; under z-y-x the
    in-plane tilt would be the *middle* angle. So ZXY is used for thesis comparisons and for DiffDRR.
  - ``"ZYX"``: ``R = Rz(alpha) @ Ry(beta) @ Rx(gamma)``, the thesis's sentence, kept by name.

  Angles are radians in code; reports convert to degrees. The thesis's tables label the three angles
  "x, y, z (bone)": they are (alpha, beta, gamma) in the order DiffDRR takes them.
* The DiffDRR-convention 6-DoF pose (thesis 2.2.1 and 2.2.4): with the camera pose in the bone frame
  ``T_bone_from_cam = [R | t]``, the six parameters are ``(alpha, beta, gamma)`` = Euler angles of
  ``R`` in the pose's order and ``t_used = -R.T @ t``, the position of the bone origin in the camera
  frame, in mm.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = [
    "DEFAULT_EULER_ORDER",
    "EULER_ORDERS",
    "AlignmentResult",
    "Pose6",
    "RigidTransform",
    "euler_from_matrix",
    "euler_zyx_from_matrix",
    "kabsch",
    "matrix_from_euler",
    "matrix_from_euler_zyx",
]


def _as_rotation(R: np.ndarray) -> np.ndarray:
    R = np.asarray(R, dtype=float)
    if R.shape != (3, 3):
        raise ValueError(f"rotation must have shape (3, 3), got {R.shape}")
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise ValueError("rotation is not a proper orthonormal matrix (R R^T != I or det(R) < 0)")
    return R


@dataclass(frozen=True)
class RigidTransform:
    """A rigid transform ``T_{to}_from_{frm}`` in millimetres.

    Parameters
    ----------
    R : ndarray, shape (3, 3)
        Proper rotation matrix.
    t_mm : ndarray, shape (3,)
        Translation in mm.
    to_frame, from_frame : str
        Names of the target and source frames, for example ``"cam"`` and ``"mocap"``.

    Notes
    -----
    ``p_to = R @ p_from + t_mm``. ``a @ b`` composes (``a.from_frame`` must equal ``b.to_frame``);
    ``inverse()`` swaps the frame names.
    """

    R: np.ndarray
    t_mm: np.ndarray
    to_frame: str
    from_frame: str

    def __post_init__(self) -> None:
        object.__setattr__(self, "R", _as_rotation(self.R))
        t = np.asarray(self.t_mm, dtype=float).reshape(-1)
        if t.shape != (3,):
            raise ValueError(f"t_mm must have 3 elements, got shape {np.shape(self.t_mm)}")
        if not np.all(np.isfinite(t)):
            raise ValueError("t_mm contains non-finite values")
        object.__setattr__(self, "t_mm", t)
        if not self.to_frame or not self.from_frame:
            raise ValueError("a RigidTransform needs non-empty to_frame and from_frame names")

    @property
    def name(self) -> str:
        """The transform's name, ``T_<to>_from_<from>``."""
        return f"T_{self.to_frame}_from_{self.from_frame}"

    @classmethod
    def identity(cls, to_frame: str, from_frame: str) -> RigidTransform:
        return cls(np.eye(3), np.zeros(3), to_frame, from_frame)

    @classmethod
    def from_matrix(cls, M: np.ndarray, *, to_frame: str, from_frame: str) -> RigidTransform:
        """Build from a 4x4 homogeneous matrix (translation in mm)."""
        M = np.asarray(M, dtype=float)
        if M.shape != (4, 4):
            raise ValueError(f"matrix must have shape (4, 4), got {M.shape}")
        if not np.allclose(M[3], [0, 0, 0, 1], atol=1e-9):
            raise ValueError("last row of a rigid 4x4 matrix must be [0, 0, 0, 1]")
        return cls(M[:3, :3], M[:3, 3], to_frame, from_frame)

    @classmethod
    def from_rotvec(cls, rotvec_rad, t_mm, *, to_frame: str, from_frame: str) -> RigidTransform:
        """Build from a rotation vector (axis * angle, rad), as OpenCV's ``rvec``."""
        R = Rotation.from_rotvec(np.asarray(rotvec_rad, float).reshape(3)).as_matrix()
        return cls(R, t_mm, to_frame, from_frame)

    @classmethod
    def from_quaternion(cls, xyzw, t_mm, *, to_frame: str, from_frame: str) -> RigidTransform:
        """Build from a unit quaternion in ROS order ``(x, y, z, w)``."""
        q = np.asarray(xyzw, float).reshape(4)
        n = np.linalg.norm(q)
        if not np.isfinite(n) or n < 1e-9:
            raise ValueError(f"quaternion {q.tolist()} has zero or non-finite norm")
        return cls(Rotation.from_quat(q / n).as_matrix(), t_mm, to_frame, from_frame)

    def as_matrix(self) -> np.ndarray:
        """4x4 homogeneous matrix, translation in mm."""
        M = np.eye(4)
        M[:3, :3] = self.R
        M[:3, 3] = self.t_mm
        return M

    def as_quaternion(self) -> np.ndarray:
        """Unit quaternion ``(x, y, z, w)`` (ROS order), with ``w >= 0``."""
        q = Rotation.from_matrix(self.R).as_quat()
        return -q if q[3] < 0 else q

    def as_rotvec(self) -> np.ndarray:
        return Rotation.from_matrix(self.R).as_rotvec()

    def inverse(self) -> RigidTransform:
        return RigidTransform(self.R.T, -self.R.T @ self.t_mm, self.from_frame, self.to_frame)

    def __matmul__(self, other: RigidTransform) -> RigidTransform:
        if not isinstance(other, RigidTransform):
            return NotImplemented
        if self.from_frame != other.to_frame:
            raise ValueError(
                f"cannot compose {self.name} @ {other.name}: frames do not chain "
                f"({self.from_frame!r} != {other.to_frame!r})"
            )
        return RigidTransform(
            self.R @ other.R, self.R @ other.t_mm + self.t_mm, self.to_frame, other.from_frame
        )

    def apply(self, points_mm: np.ndarray) -> np.ndarray:
        """Map points, shape (..., 3) in ``from_frame`` mm, to ``to_frame``."""
        p = np.asarray(points_mm, dtype=float)
        if p.shape[-1] != 3:
            raise ValueError(f"points must have a last dimension of 3, got shape {p.shape}")
        return p @ self.R.T + self.t_mm

    def rotation_angle_deg(self) -> float:
        """Angle of the rotation part in degrees (0 for identity)."""
        c = np.clip((np.trace(self.R) - 1.0) / 2.0, -1.0, 1.0)
        return float(np.degrees(np.arccos(c)))

    def distance_to(self, other: RigidTransform) -> tuple[float, float]:
        """(translation difference in mm, rotation difference in degrees) between two transforms
        of the same frames."""
        if (self.to_frame, self.from_frame) != (other.to_frame, other.from_frame):
            raise ValueError(f"cannot compare {self.name} with {other.name}")
        dR = self.R @ other.R.T
        c = np.clip((np.trace(dR) - 1.0) / 2.0, -1.0, 1.0)
        return float(np.linalg.norm(self.t_mm - other.t_mm)), float(np.degrees(np.arccos(c)))

    def relabel(self, *, to_frame: str | None = None, from_frame: str | None = None) -> RigidTransform:
        """Same numbers, other frame names (use only where two names denote one frame)."""
        return RigidTransform(self.R, self.t_mm, to_frame or self.to_frame, from_frame or self.from_frame)


@dataclass(frozen=True)
class AlignmentResult:
    """Result of a least-squares rigid (or similarity) fit.

    Attributes
    ----------
    ok : bool
        False when the fit could not be made; ``reason`` says why and ``transform`` is None.
    transform : RigidTransform or None
        ``T_dst_from_src``.
    scale : float
        Similarity scale (1.0 for a rigid fit).
    residuals_mm : ndarray, shape (N,)
        Distance of every transformed source point to its target.
    rms_mm : float
        Root-mean-square of the residuals.
    reason : str
        Empty when ``ok``.
    """

    ok: bool
    transform: RigidTransform | None
    scale: float
    residuals_mm: np.ndarray
    rms_mm: float
    reason: str = ""

    def __bool__(self) -> bool:
        return self.ok


def kabsch(
    src_mm: np.ndarray,
    dst_mm: np.ndarray,
    *,
    to_frame: str,
    from_frame: str,
    with_scale: bool = False,
    weights: np.ndarray | None = None,
) -> AlignmentResult:
    """Least-squares rigid (Kabsch) or similarity (Umeyama) fit ``dst ~ s R src + t``.

    Parameters
    ----------
    src_mm, dst_mm : ndarray, shape (N, 3)
        Corresponding points in ``from_frame`` and ``to_frame`` (mm). Rows with a NaN in either
        array are refused, not skipped: mask them before calling.
    to_frame, from_frame : str
        Frame names of the result ``T_{to}_from_{from}``.
    with_scale : bool
        Estimate a similarity scale (Umeyama 1991) instead of a pure rigid fit.
    weights : ndarray, shape (N,), optional
        Non-negative point weights.

    Returns
    -------
    AlignmentResult
        ``ok`` is False (with a reason) for fewer than three points or a degenerate (collinear)
        configuration.

    Notes
    -----
    With centred point sets ``X`` (src) and ``Y`` (dst), ``H = X^T W Y``, ``H = U S V^T``,
    ``R = V diag(1, 1, det(V U^T)) U^T``; ``s = trace(S D) / sum(w |x|^2)`` for Umeyama.
    Used for the reference-cube alignment (thesis 2.2.4) and the tube-cluster update (2.1.4).
    """
    src = np.asarray(src_mm, dtype=float)
    dst = np.asarray(dst_mm, dtype=float)
    empty = np.zeros(0)
    if src.ndim != 2 or src.shape[1] != 3 or src.shape != dst.shape:
        raise ValueError(f"src and dst must both have shape (N, 3); got {src.shape} and {dst.shape}")
    if not (np.all(np.isfinite(src)) and np.all(np.isfinite(dst))):
        raise ValueError("src or dst contains NaN/inf; remove occluded points before fitting")
    n = src.shape[0]
    if n < 3:
        return AlignmentResult(False, None, 1.0, empty, float("nan"), f"need at least 3 points, got {n}")
    w = np.ones(n) if weights is None else np.asarray(weights, dtype=float).reshape(n)
    if np.any(w < 0) or w.sum() <= 0:
        raise ValueError("weights must be non-negative with a positive sum")
    w = w / w.sum()
    mu_s = w @ src
    mu_d = w @ dst
    X = src - mu_s
    Y = dst - mu_d
    H = (X * w[:, None]).T @ Y
    U, S, Vt = np.linalg.svd(H)
    # Degenerate when the source points are (nearly) collinear: the second singular value vanishes.
    spread = np.sqrt(np.linalg.svd(X * np.sqrt(w)[:, None], compute_uv=False))
    if spread[1] < 1e-6 * max(spread[0], 1e-12) or spread[0] < 1e-9:
        return AlignmentResult(False, None, 1.0, empty, float("nan"), "points are collinear or coincident")
    d = np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0
    D = np.diag([1.0, 1.0, d])
    R = Vt.T @ D @ U.T
    s = 1.0
    if with_scale:
        var_s = np.sum(w * np.sum(X**2, axis=1))
        s = float(np.trace(np.diag(S) @ D) / var_s)
    t = mu_d - s * R @ mu_s
    res = np.linalg.norm((s * src @ R.T + t) - dst, axis=1)
    T = RigidTransform(R, t, to_frame, from_frame)
    return AlignmentResult(True, T, s, res, float(np.sqrt(np.mean(res**2))))


#: Euler orders a :class:`Pose6` may use (intrinsic, scipy / DiffDRR upper-case names; module docstring).
EULER_ORDERS = ("ZXY", "ZYX")
#: The order of the thesis's numbers and of DiffDRR's ``convention=`` (module docstring).
DEFAULT_EULER_ORDER = "ZXY"


def _check_order(order: str) -> str:
    if order not in EULER_ORDERS:
        raise ValueError(f"Euler order must be one of {', '.join(EULER_ORDERS)}; got {order!r}")
    return order


def matrix_from_euler(angles_rad, order: str = DEFAULT_EULER_ORDER) -> np.ndarray:
    """Rotation matrix of intrinsic Euler angles ``(alpha, beta, gamma)`` (radians) in ``order``:
    ``"ZXY"`` gives ``Rz(alpha) @ Rx(beta) @ Ry(gamma)``, ``"ZYX"`` ``Rz(alpha) @ Ry(beta) @ Rx(gamma)``."""
    return Rotation.from_euler(_check_order(order), np.asarray(angles_rad, float).reshape(3)).as_matrix()


def euler_from_matrix(R: np.ndarray, order: str = DEFAULT_EULER_ORDER) -> np.ndarray:
    """Inverse of :func:`matrix_from_euler`: ``(alpha, beta, gamma)`` in radians, the middle angle in
    [-pi/2, pi/2], the others in (-pi, pi]."""
    return Rotation.from_matrix(_as_rotation(R)).as_euler(_check_order(order))


def matrix_from_euler_zyx(alpha: float, beta: float, gamma: float) -> np.ndarray:
    """Rotation ``Rz(alpha) @ Ry(beta) @ Rx(gamma)`` (intrinsic z-y-x, radians; the thesis's sentence in
    2.2.4; :func:`matrix_from_euler` with ``"ZYX"``)."""
    return matrix_from_euler((alpha, beta, gamma), "ZYX")


def euler_zyx_from_matrix(R: np.ndarray) -> np.ndarray:
    """Inverse of :func:`matrix_from_euler_zyx`: ``(alpha, beta, gamma)`` in radians, beta in
    [-pi/2, pi/2]."""
    return euler_from_matrix(R, "ZYX")


@dataclass(frozen=True)
class Pose6:
    """The 6-DoF pose handed to the DRR renderer, in the thesis' DiffDRR convention (2.2.4).

    Attributes
    ----------
    rotation_rad : ndarray, shape (3,)
        ``(alpha, beta, gamma)``, Euler angles in ``order`` of ``R`` where ``T_bone_from_cam = [R | t]``.
    translation_mm : ndarray, shape (3,)
        ``t_used = -R^T t``: the bone origin in the camera frame (thesis axes: x in-plane horizontal,
        y out-of-plane along the beam, z in-plane vertical).
    order : {"ZXY", "ZYX"}
        The Euler order (:data:`EULER_ORDERS`); ``"ZXY"`` (default) is DiffDRR's and the thesis
        tables'. :meth:`with_order` converts.
    """

    rotation_rad: np.ndarray
    translation_mm: np.ndarray
    order: str = DEFAULT_EULER_ORDER

    def __post_init__(self) -> None:
        object.__setattr__(self, "rotation_rad", np.asarray(self.rotation_rad, float).reshape(3))
        object.__setattr__(self, "translation_mm", np.asarray(self.translation_mm, float).reshape(3))
        _check_order(self.order)

    @classmethod
    def from_T_bone_from_cam(cls, T_bone_from_cam: RigidTransform, *, order: str = DEFAULT_EULER_ORDER) -> Pose6:
        _check_frames(T_bone_from_cam, "bone", "cam")
        R = T_bone_from_cam.R
        return cls(euler_from_matrix(R, order), -R.T @ T_bone_from_cam.t_mm, order)

    @classmethod
    def from_T_cam_from_bone(cls, T_cam_from_bone: RigidTransform, *, order: str = DEFAULT_EULER_ORDER) -> Pose6:
        return cls.from_T_bone_from_cam(T_cam_from_bone.inverse(), order=order)

    def T_bone_from_cam(self) -> RigidTransform:
        R = matrix_from_euler(self.rotation_rad, self.order)
        return RigidTransform(R, -R @ self.translation_mm, "bone", "cam")

    def T_cam_from_bone(self) -> RigidTransform:
        """The pose of the bone in the camera frame, ``p_cam = R^T p_bone + t_used``."""
        return self.T_bone_from_cam().inverse()

    def with_order(self, order: str) -> Pose6:
        """The same pose with its angles in another Euler order."""
        return Pose6.from_T_bone_from_cam(self.T_bone_from_cam(), order=order)

    def as_array(self) -> np.ndarray:
        """``[alpha, beta, gamma (rad), tx, ty, tz (mm)]``, shape (6,) (the order is not included)."""
        return np.concatenate([self.rotation_rad, self.translation_mm])

    @classmethod
    def from_array(cls, a, *, order: str = DEFAULT_EULER_ORDER) -> Pose6:
        a = np.asarray(a, float).reshape(6)
        return cls(a[:3], a[3:], order)

    def diffdrr_convert_args(self) -> tuple[np.ndarray, np.ndarray, str]:
        """``(rotation, translation, convention)`` for DiffDRR's ``convert(rotation, translation,
        parameterization="euler_angles", convention=convention)``, which builds ``[R | R x]``:
        the translation argument that yields ``T_bone_from_cam`` is ``x = R^T t = -t_used``."""
        return self.rotation_rad.copy(), -self.translation_mm, self.order


def _check_frames(T: RigidTransform, to_frame: str, from_frame: str) -> None:
    if (T.to_frame, T.from_frame) != (to_frame, from_frame):
        raise ValueError(f"expected T_{to_frame}_from_{from_frame}, got {T.name}")
