"""Target-leg isolation: keep the femur of the session's leg when both legs are in view (thesis 4.4).

The thesis saw nnU-Net mark whatever femur was visible once both legs entered the field. The MoCap
markers tell us where the target knee is: the knee marker(s) of the target leg, projected with the
calibrated camera, land on the target femur's condyles; the thigh markers give the direction of the
shaft. :func:`isolate_target` keeps the connected component of the mask that holds (or lies nearest
to) the projected knee, fragments aside; when a thigh point is known it first cuts the mask to a corridor around the
knee->thigh line, which separates two femurs that touch in the image.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from fluo_common.camera import Intrinsics, project_points
from fluo_common.transforms import RigidTransform

__all__ = ["IsolationConfig", "IsolationResult", "isolate_target", "knee_and_thigh_uv"]

#: Marker labels (without the L/R prefix) whose mean is the knee point / a point on the thigh.
KNEE_MARKERS = ("KNE", "KNM")
THIGH_MARKERS = ("THI", "THAP", "THAD")


def knee_and_thigh_uv(
    markers_mm: dict[str, np.ndarray],
    leg_prefix: str,
    intrinsics: Intrinsics,
    T_cam_from_mocap: RigidTransform,
) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Projected knee and thigh points of the target leg, ``(u, v)`` pixels each, or None when absent.

    Parameters
    ----------
    markers_mm : dict label -> ndarray (3,)
        Marker positions in the MoCap frame (mm); labels without subject prefix (``LKNE``...).
        Occluded markers are absent or NaN.
    leg_prefix : {"L", "R"}
    intrinsics : Intrinsics
        Of the image the mask belongs to.
    T_cam_from_mocap : RigidTransform
        ``cam`` (or ``cam_cv``) from ``mocap``.

    Notes
    -----
    Knee = mean of ``<P>KNE`` and ``<P>KNM`` (whichever are visible), thigh = mean of ``<P>THI``,
    ``<P>THAP``, ``<P>THAD``. The knee markers sit 11-15 mm off the bone (PHANTOM-FACTS.md), so the
    projected knee point lies on or just beside the condyles: :func:`isolate_target` allows a distance.
    """
    if leg_prefix not in ("L", "R"):
        raise ValueError(f"leg_prefix must be 'L' or 'R', got {leg_prefix!r}")

    def mean_of(names) -> np.ndarray | None:
        pts = [np.asarray(markers_mm[leg_prefix + n], float).reshape(3) for n in names
               if leg_prefix + n in markers_mm]
        pts = [p for p in pts if np.all(np.isfinite(p))]
        if not pts:
            return None
        uv = project_points(np.mean(pts, axis=0)[None], intrinsics, T_cam_from_mocap)[0]
        return uv if np.all(np.isfinite(uv)) else None

    return mean_of(KNEE_MARKERS), mean_of(THIGH_MARKERS)


@dataclass(frozen=True)
class IsolationConfig:
    """Attributes
    ----------
    max_distance_frac : float
        A component farther than this fraction of the image diagonal from the knee point is not the
        target femur (default 0.1).
    corridor_frac : float
        Half-width of the knee->thigh corridor as a fraction of the image diagonal (default 0.12); 0
        disables the corridor.
    min_fragment_frac : float
        Components smaller than this fraction of the largest one (in the corridor) are fragments, not
        a femur, and are never chosen (default 0.05). With the knee just outside the image a few
        edge pixels lay nearer to it than the shaft and were kept instead (phantom frames, Dice 0.01).
    """

    max_distance_frac: float = 0.1
    corridor_frac: float = 0.12
    min_fragment_frac: float = 0.05

    def __post_init__(self) -> None:
        if not self.max_distance_frac > 0:
            raise ValueError(f"max_distance_frac must be positive, got {self.max_distance_frac}")
        if self.corridor_frac < 0:
            raise ValueError(f"corridor_frac must be >= 0, got {self.corridor_frac}")
        if not 0 <= self.min_fragment_frac < 1:
            raise ValueError(f"min_fragment_frac must be in [0, 1), got {self.min_fragment_frac}")


@dataclass(frozen=True)
class IsolationResult:
    """``mask``: the kept femur (empty when ``ok`` is False); ``reason`` says why not."""

    ok: bool
    mask: np.ndarray
    n_components: int
    distance_px: float
    reason: str = ""


def _corridor(shape, knee_uv, thigh_uv, half_width_px: float) -> np.ndarray:
    rows, cols = shape
    v, u = np.mgrid[0:rows, 0:cols].astype(float)
    k = np.asarray(knee_uv, float)
    d = np.asarray(thigh_uv, float) - k
    n = np.linalg.norm(d)
    if n < 1e-6:
        return np.ones(shape, bool)
    d /= n
    s = (u - k[0]) * d[0] + (v - k[1]) * d[1]
    perp = np.abs(-(u - k[0]) * d[1] + (v - k[1]) * d[0])
    # beyond the knee (s < 0) allow a condyle-sized margin; towards and past the thigh point keep the band
    return (perp <= half_width_px) & (s >= -half_width_px)


def isolate_target(
    mask: np.ndarray,
    knee_uv: np.ndarray | None,
    *,
    thigh_uv: np.ndarray | None = None,
    config: IsolationConfig | None = None,
) -> IsolationResult:
    """Keep the target femur's connected component.

    Parameters
    ----------
    mask : ndarray of bool, shape (rows, cols)
        Femur mask (possibly both legs).
    knee_uv : (u, v) or None
        Projected target knee; None returns the mask unchanged (``ok`` True, reason says so).
    thigh_uv : (u, v), optional
        Projected thigh point of the same leg (enables the corridor).

    Returns
    -------
    IsolationResult
    """
    cfg = config or IsolationConfig()
    m = np.asarray(mask, dtype=bool)
    if m.ndim != 2:
        raise ValueError(f"mask must be 2-D, got shape {m.shape}")
    if knee_uv is None or not np.all(np.isfinite(knee_uv)):
        return IsolationResult(True, m.copy(), -1, float("nan"), "no knee position: mask kept as is")
    diag = float(np.hypot(*m.shape))
    work = m
    if thigh_uv is not None and np.all(np.isfinite(thigh_uv)) and cfg.corridor_frac > 0:
        work = m & _corridor(m.shape, knee_uv, thigh_uv, cfg.corridor_frac * diag)
    labels, n = ndimage.label(work, structure=np.ones((3, 3), bool))
    if n == 0:
        return IsolationResult(False, np.zeros_like(m), 0, float("inf"), "mask is empty near the target leg")
    ku, kv = float(knee_uv[0]), float(knee_uv[1])
    r, c = round(kv), round(ku)
    sizes = np.bincount(labels.ravel(), minlength=n + 1)[1:]
    big = sizes >= cfg.min_fragment_frac * sizes.max()  # candidates: not fragments
    if 0 <= r < m.shape[0] and 0 <= c < m.shape[1] and labels[r, c] > 0 and big[labels[r, c] - 1]:
        best, dist = int(labels[r, c]), 0.0
    else:
        # distance from the knee point to each candidate component's nearest pixel
        rr, cc = np.nonzero(labels)
        d2 = (rr - kv) ** 2 + (cc - ku) ** 2
        lab = labels[rr, cc]
        mins = ndimage.minimum(d2, labels=lab, index=np.arange(1, n + 1))
        mins = np.where(big, mins, np.inf)
        best = int(np.argmin(mins)) + 1
        dist = float(np.sqrt(mins[best - 1]))
    if dist > cfg.max_distance_frac * diag:
        return IsolationResult(False, np.zeros_like(m), n, dist,
                               f"no femur within {cfg.max_distance_frac * diag:.0f} px of the projected knee")
    keep = labels == best
    # the corridor may have cut the kept femur's own condyles: restore the pixels of the original
    # mask connected to the kept part
    if work is not m:
        full, _ = ndimage.label(m, structure=np.ones((3, 3), bool))
        ids = np.unique(full[keep])
        ids = ids[ids > 0]
        if len(ids) == 1 and np.count_nonzero(full == ids[0]) <= 1.6 * np.count_nonzero(keep):
            keep = full == ids[0]
    return IsolationResult(True, keep, n, dist)
