"""Depth-bias correction of MoCap-based initial poses (beyond the thesis, issue 7 (b)).

The thesis found MoCap-based initial poses 30-40 mm too close to the source (out-of-plane ``y``) in
every trial (3.2.2): a *systematic* offset. Once some frames are registered (2D-3D, ``/register/pose``)
or one reference frame is aligned by hand, the offset between the MoCap-based and the registered pose
of the same frames is measured and removed from the following frames.

Models
------
``camera`` (default, what the thesis' table shows): a constant translation in the camera frame,
    ``d = mean_k (T_reg,k p - T_init,k p)`` measured at a bone point ``p`` (``pivot_mm``; the bone
    origin by default, i.e. ``t_reg - t_init`` of ``T_cam_from_bone.t_mm``, the DiffDRR ``t_used``);
    corrected ``t = t_init + d``, rotation kept. Exact for an error of the camera pose's translation (an
    SID error seen through PnP is mostly that) at any ``p``, and for a bone-frame offset while the bone
    does not rotate much. Where the initial rotation is off, the offset of a point far from the knee is
    mostly that rotation times the lever arm: on the realistic phantom (seed 5, initial poses 8 deg off
    about the bone's x axis, the origin 62 mm above the knee) the origin's offset of 20 registered
    frames, applied to the next six, moved their knee 5.7 mm further off in x and took five of six
    outside the registration's Normal bounds.
``depth`` (the initializer node's default): the ``camera`` offset measured at ``pivot_mm`` (the node
    gives the epicondyle midpoint, where the registration measures), and only its depth component
    (camera y) applied. The thesis's bias is a depth bias, and depth is what a single-plane
    registration hardly sees; the in-plane offset between MoCap and registered poses follows the
    soft-tissue artefact through the gait cycle (seed 5: -7 to +10 mm in x at the knee), so a mean of
    it is no constant to remove, and the registration finds the in-plane position from the image
    anyway. In the graph on seed 5 (20 frames, NCC, MoCap starts), the registration succeeded on 12
    frames with ``camera`` at the origin, 14 with ``camera`` at the knee, 15 with ``rigid`` and 16
    with no correction (the phantom has no systematic depth bias to remove).
``rigid``: a constant rigid offset in the bone frame, ``C_k = T_init,k^-1 T_reg,k``, averaged
    (rotation mean of the ``C_k``, mean translation); corrected ``T_init C``. Exact for cube
    construction errors (a constant misplacement of the anatomical frame on the bone) whatever the
    bone does; also removes constant rotation errors.

Averaging: the mean (default), or the component-wise median (``average="median"``: of the offsets, and
for ``rigid`` of the correction's rotation vector and translation), which a few wrong registrations
among the pairs do not move; the registration's corrected starts use it
(:func:`fluo_register.stream.corrected_start`: the node's ``start:=corrected`` and tracking's fall-back,
``fluo eval register``'s ``mocap_corrected`` and ``mocap_online``).

Which pairs: all pairs seen so far (``max_pairs=None``), the first ``max_pairs`` (a reference set that
is then frozen, ``keep="first"``; ``max_pairs=1`` is the one-reference-frame case), or the last
``max_pairs`` (a running window, ``keep="last"``, for slow drift such as soft-tissue artefact).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from fluo_common.transforms import RigidTransform

__all__ = ["BIAS_AVERAGES", "BIAS_MODES", "BiasEstimate", "DepthBiasCorrector", "estimate_bias"]

BIAS_MODES = ("camera", "rigid", "depth")
BIAS_AVERAGES = ("mean", "median")
_KEEP = ("first", "last")


@dataclass(frozen=True)
class BiasEstimate:
    """A systematic offset between initial and registered poses.

    Attributes
    ----------
    mode : {"camera", "rigid", "depth"}
    n_pairs : int
        Pairs it was estimated from.
    offset_cam_mm : ndarray, shape (3,)
        Mean (or median, :func:`estimate_bias`'s ``average``) camera-frame translation offset
        ``t_reg - t_init`` (every mode reports it), mm.
    correction : RigidTransform or None
        ``rigid`` mode: the bone-frame correction ``C`` (frames ``bone`` -> ``bone``).
    spread_cam_mm : ndarray, shape (3,)
        Standard deviation of the per-pair camera-frame offsets (how systematic it is).
    """

    mode: str
    n_pairs: int
    offset_cam_mm: np.ndarray
    correction: RigidTransform | None
    spread_cam_mm: np.ndarray

    def apply(self, T_cam_from_bone: RigidTransform) -> RigidTransform:
        """Corrected ``T_cam_from_bone``."""
        if self.mode in ("camera", "depth"):
            d = self.offset_cam_mm if self.mode == "camera" else np.array([0.0, self.offset_cam_mm[1], 0.0])
            return RigidTransform(T_cam_from_bone.R, T_cam_from_bone.t_mm + d,
                                  T_cam_from_bone.to_frame, T_cam_from_bone.from_frame)
        C = self.correction.relabel(to_frame=T_cam_from_bone.from_frame, from_frame=T_cam_from_bone.from_frame)
        return T_cam_from_bone @ C


def estimate_bias(
    initial: list[RigidTransform], registered: list[RigidTransform], *, mode: str = "camera",
    pivot_mm: np.ndarray | None = None, average: str = "mean",
) -> BiasEstimate:
    """Offset between paired initial and registered ``T_cam_from_bone`` (module docstring).

    Parameters
    ----------
    initial, registered : list of RigidTransform
        Same length, same frames (pair k = the same fluoroscopy frame).
    mode : {"camera", "rigid", "depth"}
    pivot_mm : ndarray, shape (3,), optional
        The bone point (bone frame, mm) the camera-frame offset is measured at; None: the bone origin.
    average : {"mean", "median"}
        How the pairs are averaged (module docstring): ``median`` is component-wise, of the camera-frame
        offsets and, for ``rigid``, of the corrections' rotation vectors (deg) and translations (mm).

    Raises
    ------
    ValueError
        No pairs, unequal lengths, a bad mode or average.
    """
    if mode not in BIAS_MODES:
        raise ValueError(f"bias mode must be one of {', '.join(BIAS_MODES)}; got {mode!r}")
    if average not in BIAS_AVERAGES:
        raise ValueError(f"bias average must be one of {', '.join(BIAS_AVERAGES)}; got {average!r}")
    if len(initial) != len(registered) or not initial:
        raise ValueError(f"need equal, non-zero numbers of initial and registered poses, got "
                         f"{len(initial)} and {len(registered)}")
    p = np.zeros(3) if pivot_mm is None else np.asarray(pivot_mm, float).reshape(3)
    d = np.array([r.apply(p) - i.apply(p) for i, r in zip(initial, registered, strict=True)])
    correction = None
    if mode == "rigid":
        Cs = [(i.inverse() @ r) for i, r in zip(initial, registered, strict=True)]
        rots = Rotation.from_matrix(np.stack([C.R for C in Cs]))
        if average == "median":
            R = Rotation.from_rotvec(np.median(rots.as_rotvec(), axis=0)).as_matrix()
            t = np.median([C.t_mm for C in Cs], axis=0)
        else:
            R = rots.mean().as_matrix()
            t = np.mean([C.t_mm for C in Cs], axis=0)
        correction = RigidTransform(R, t, Cs[0].to_frame, Cs[0].from_frame)
    centre = np.median(d, axis=0) if average == "median" else d.mean(axis=0)
    return BiasEstimate(mode, len(initial), centre, correction, d.std(axis=0))


class DepthBiasCorrector:
    """Online bias correction: feed (initial, registered) pairs as registrations arrive, correct the
    following initial poses.

    Parameters
    ----------
    mode : {"camera", "rigid", "depth"}
    max_pairs : int, optional
        How many pairs to keep (None = all).
    keep : {"first", "last"}
        With ``max_pairs``: freeze on the first pairs (reference frames) or keep a running window.
    pivot_mm : ndarray, shape (3,), optional
        Where the ``camera`` offset is measured (:func:`estimate_bias`); None: the bone origin.
    """

    def __init__(self, *, mode: str = "camera", max_pairs: int | None = None, keep: str = "last",
                 pivot_mm: np.ndarray | None = None):
        if mode not in BIAS_MODES:
            raise ValueError(f"bias mode must be one of {', '.join(BIAS_MODES)}; got {mode!r}")
        if keep not in _KEEP:
            raise ValueError(f"keep must be one of {', '.join(_KEEP)}; got {keep!r}")
        if max_pairs is not None and max_pairs < 1:
            raise ValueError(f"max_pairs must be at least 1 or None, got {max_pairs}")
        self.mode = mode
        self.pivot_mm = None if pivot_mm is None else np.asarray(pivot_mm, float).reshape(3)
        self.max_pairs = max_pairs
        self.keep = keep
        self._pairs: deque[tuple[RigidTransform, RigidTransform]] = deque(
            maxlen=max_pairs if keep == "last" else None)
        self._estimate: BiasEstimate | None = None

    @property
    def n_pairs(self) -> int:
        return len(self._pairs)

    @property
    def estimate(self) -> BiasEstimate | None:
        """The current estimate (None before the first pair)."""
        return self._estimate

    def add_pair(self, initial: RigidTransform, registered: RigidTransform) -> bool:
        """Add one frame's (initial, registered) ``T_cam_from_bone``; False when it was not used
        (``keep="first"`` and the reference set is full)."""
        if self.keep == "first" and self.max_pairs is not None and len(self._pairs) >= self.max_pairs:
            return False
        self._pairs.append((initial, registered))
        ini, reg = zip(*self._pairs, strict=True)
        self._estimate = estimate_bias(list(ini), list(reg), mode=self.mode, pivot_mm=self.pivot_mm)
        return True

    def correct(self, T_cam_from_bone: RigidTransform) -> RigidTransform:
        """The corrected pose (unchanged before the first pair)."""
        return T_cam_from_bone if self._estimate is None else self._estimate.apply(T_cam_from_bone)
