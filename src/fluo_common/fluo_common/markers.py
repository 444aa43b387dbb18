"""Marker positions at an arbitrary instant: the project's one interpolation rule (pure numpy, no ROS).

Every stage that needs the markers at an exposure instant (the sync node's ``/sync/markers``, the
projection check, the initial-pose and segmentation evaluations) uses this rule, so that a marker is
present or absent, and where it is, the same way everywhere (STYLE.md, "say a thing once").

The rule
--------
MoCap frames ``t_0 < t_1 < ... < t_{F-1}`` (int64 ns) hold marker positions (mm), NaN where occluded.
For an instant ``t``:

1. **Outside the recording** (``t < t_0`` or ``t > t_{F-1}``): absent. Never extrapolated.
2. **Linear** between the last visible sample at or before ``t`` and the first visible sample at or
   after ``t``, when those two are at most ``max_gap_ns`` apart (a short occlusion is bridged, a longer
   one is not).
3. Else **absent** (as an occluded marker is on ``/mocap/markers``): never zero-filled.

At a sample instant where the marker is visible the rule returns that sample exactly.

Why linear and not a local cubic (which the initial-pose evaluation used before): at 100 Hz the chord
error of gait trajectories is a tenth of a millimetre or so (``a h^2 / 8`` with ``h`` = 10 ms), the size
of the MoCap noise, and the cubic's negative side weights amplify that noise (noise gain 0.80 against
0.71 at mid-interval). Measured on the demo sessions: the projection check's mean error was 0.296 px
with this rule and 0.312 px with the cubic, the initial pose's per-DoF errors agreed within 0.01 mm and
0.005 deg. Only noise-free markers favour the cubic (the ideal-marker phantom's largest initial-pose
error: 0.13 mm with this rule, under 0.1 mm with the cubic). A global spline would in addition carry an
occlusion's influence far from it.
``max_gap_ns`` defaults to :data:`DEFAULT_MAX_GAP_NS` (30 ms: up to two missing frames at 100 Hz, far
below a gait event).

Two entry points share the rule: :func:`markers_at` over a whole recording (batch, ``(F, N, 3)``
arrays), and the sync's streaming ``MarkerBuffer`` (``fluo_mocap_bringup.sync``), which calls
:func:`markers_at` on the few frames around the instant.
"""

from __future__ import annotations

import bisect
from collections.abc import Sequence

import numpy as np

from fluo_common.constants import NS_PER_MS

__all__ = ["DEFAULT_MAX_GAP_NS", "marker_dicts", "markers_at", "window_bounds"]

#: Default longest span (ns) across which a marker is interpolated (see the module docstring).
DEFAULT_MAX_GAP_NS = 30 * NS_PER_MS

def markers_at(
    frame_times_ns: np.ndarray,
    points_mm: np.ndarray,
    times_ns: np.ndarray | Sequence[int] | int,
    *,
    max_gap_ns: int = DEFAULT_MAX_GAP_NS,
) -> np.ndarray:
    """Marker positions at arbitrary instants, by the rule of the module docstring.

    Parameters
    ----------
    frame_times_ns : ndarray of int64, shape (F,)
        MoCap frame instants, strictly increasing (``C3DTrial.frame_times_ns()``).
    points_mm : ndarray, shape (F, N, 3)
        Marker positions in mm; NaN (any coordinate) where occluded.
    times_ns : int or array_like of int64, shape (T,)
        The instants wanted, on the same clock (e.g. exposures on the MoCap clock).
    max_gap_ns : int, optional
        Longest span between the two samples interpolated across.

    Returns
    -------
    ndarray, shape (T, N, 3)
        Positions in mm; NaN where the marker is absent at that instant (occluded too long, or the
        instant outside the recording).

    Raises
    ------
    ValueError
        Shapes that do not match, times not strictly increasing, a non-positive ``max_gap_ns``.

    Notes
    -----
    ``(1 - w) p_a + w p_b`` with ``w = (t - t_a) / (t_b - t_a)``, exact for straight-line motion. Time
    differences are taken in int64 before any float, so epoch-sized stamps lose nothing.
    """
    ft = np.asarray(frame_times_ns, dtype=np.int64).reshape(-1)
    pts = np.asarray(points_mm, dtype=float)
    if pts.ndim != 3 or pts.shape[2] != 3 or pts.shape[0] != ft.size:
        raise ValueError(f"points_mm must have shape (F, N, 3) with F = {ft.size} frame times; got {pts.shape}")
    if int(max_gap_ns) <= 0:
        raise ValueError(f"max_gap_ns must be positive, got {max_gap_ns}")
    gap = int(max_gap_ns)
    q = np.atleast_1d(np.asarray(times_ns, dtype=np.int64)).reshape(-1)
    F, N = pts.shape[:2]
    out = np.full((q.size, N, 3), np.nan)
    if F == 0 or q.size == 0 or N == 0:
        return out
    if F > 1 and np.any(np.diff(ft) <= 0):
        raise ValueError("frame_times_ns must be strictly increasing")
    rows = np.flatnonzero((q >= ft[0]) & (q <= ft[-1]))
    if rows.size == 0:
        return out
    t = q[rows]
    vis = np.isfinite(pts).all(axis=2)  # (F, N)
    cols = np.arange(N)
    i = np.searchsorted(ft, t, side="right") - 1  # last frame <= t
    j = np.searchsorted(ft, t, side="left")  # first frame >= t

    # linear between the bracketing visible samples
    frame = np.arange(F)[:, None]
    prev_vis = np.maximum.accumulate(np.where(vis, frame, -1), axis=0)
    next_vis = np.minimum.accumulate(np.where(vis, frame, F)[::-1], axis=0)[::-1]
    a, b = prev_vis[i], next_vis[j]  # (K, N)
    ok = (a >= 0) & (b < F)
    a, b = np.where(ok, a, 0), np.where(ok, b, 0)
    t_a, t_b = ft[a], ft[b]
    span = t_b - t_a
    ok &= span <= gap
    w = np.where(span > 0, (t[:, None] - t_a) / np.where(span > 0, span, 1).astype(float), 0.0)[..., None]
    value = (1.0 - w) * pts[a, cols] + w * pts[b, cols]
    value[~ok] = np.nan

    out[rows] = value
    return out


def marker_dicts(values_mm: np.ndarray, labels: Sequence[str], *,
                 wanted: Sequence[str] | None = None) -> list[dict[str, np.ndarray]]:
    """The rows of :func:`markers_at` as ``{label: (3,) mm}`` dicts, absent markers left out.

    Parameters
    ----------
    values_mm : ndarray, shape (T, N, 3)
        NaN where absent.
    labels : sequence of str, length N
    wanted : sequence of str, optional
        Only these labels (default all).

    Returns
    -------
    list of dict, length T
        The form ``/mocap/markers`` and the stage cores use (an occluded marker is absent, never NaN).
    """
    v = np.asarray(values_mm, dtype=float)
    if v.ndim != 3 or v.shape[1] != len(labels):
        raise ValueError(f"values_mm must have shape (T, {len(labels)}, 3); got {v.shape}")
    keep = [c for c, lab in enumerate(labels) if wanted is None or lab in wanted]
    ok = np.isfinite(v).all(axis=2)
    return [{labels[c]: v[r, c].copy() for c in keep if ok[r, c]} for r in range(v.shape[0])]


def window_bounds(frame_times_ns: Sequence[int], t_ns: int, *, max_gap_ns: int = DEFAULT_MAX_GAP_NS
                  ) -> tuple[int, int]:
    """Index range ``[lo, hi)`` of the frames the value at ``t_ns`` can depend on.

    :func:`markers_at` on ``frame_times_ns[lo:hi]`` gives the same answer at ``t_ns`` as on all frames
    (the chord's two samples lie within ``max_gap_ns`` of ``t_ns``; the frames bracketing ``t_ns`` are
    always included).

    Parameters
    ----------
    frame_times_ns : sorted sequence of int, length F
    t_ns : int
    max_gap_ns : int, optional

    Returns
    -------
    (int, int)
    """
    n = len(frame_times_ns)
    i = bisect.bisect_right(frame_times_ns, t_ns) - 1
    lo = min(bisect.bisect_left(frame_times_ns, t_ns - max_gap_ns), i)
    hi = max(bisect.bisect_right(frame_times_ns, t_ns + max_gap_ns), i + 2)
    return max(lo, 0), min(hi, n)
