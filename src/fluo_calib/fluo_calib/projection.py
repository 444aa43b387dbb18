"""Projection check (thesis 2.1.4 "Verification" and 3.1.2): project the MoCap markers with the
updated camera into the fluoroscopy frames, find the markers in the images and report the distance.

Errors are reported in pixels and in millimetres on the detector (``px * pixel spacing``, as the
thesis converts 16.48 px to 5.3 mm with 0.32 mm pixels), and also in millimetres at the marker
(detector mm scaled by ``depth / SID``), which is what the error means for the bone.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from fluo_calib.detect import detect_discs, expected_radius_px
from fluo_common.camera import Intrinsics, project_points
from fluo_common.constants import BEAD_DIAMETER_MM
from fluo_common.markers import DEFAULT_MAX_GAP_NS, markers_at
from fluo_common.transforms import RigidTransform

__all__ = ["FrameProjection", "ProjectionReport", "projection_check"]


@dataclass(frozen=True)
class FrameProjection:
    """One frame of the check.

    Attributes
    ----------
    index : int
        Acquisition index.
    projected_px, detected_px : dict label -> ndarray (2,)
    errors_px : dict label -> float
    """

    index: int
    projected_px: dict[str, np.ndarray]
    detected_px: dict[str, np.ndarray]
    errors_px: dict[str, float]
    depth_mm: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class ProjectionReport:
    frames: list[FrameProjection]
    pixel_spacing_mm: float
    sid_mm: float

    def all_errors_px(self) -> np.ndarray:
        return np.array([e for f in self.frames for e in f.errors_px.values()], float)

    def summary(self) -> dict:
        """``error_px_mean/min/max/sd/median``, ``error_mm_mean`` (detector), ``error_mm_object_mean``,
        ``frames`` (with a matched marker), ``matches``, ``per_frame``. A marker without a visible
        bead can be matched to a neighbour's disc within the search window: the median tells."""
        e = self.all_errors_px()
        obj = np.array([f.errors_px[k] * self.pixel_spacing_mm * f.depth_mm[k] / self.sid_mm
                        for f in self.frames for k in f.errors_px if k in f.depth_mm], float)
        used = [f for f in self.frames if f.errors_px]
        nan = float("nan")
        return {
            "error_px_mean": float(e.mean()) if e.size else nan,
            "error_px_min": float(e.min()) if e.size else nan,
            "error_px_max": float(e.max()) if e.size else nan,
            "error_px_sd": float(e.std(ddof=1)) if e.size > 1 else nan,
            "error_px_median": float(np.median(e)) if e.size else nan,
            "error_mm_mean": float(e.mean() * self.pixel_spacing_mm) if e.size else nan,
            "error_mm_min": float(e.min() * self.pixel_spacing_mm) if e.size else nan,
            "error_mm_max": float(e.max() * self.pixel_spacing_mm) if e.size else nan,
            "error_mm_object_mean": float(obj.mean()) if obj.size else nan,
            "frames": len(used),
            "frames_without_match": len(self.frames) - len(used),
            "matches": int(e.size),
            "per_frame": [{"index": f.index, "error_px": {k: round(v, 3) for k, v in f.errors_px.items()}}
                          for f in self.frames],
        }


def _assign(projected: dict[str, np.ndarray], found: list[np.ndarray], gate_px: float):
    """One detection per marker and one marker per detection (Hungarian on the distances), so two
    markers close together in the image are not both scored against the same disc."""
    from scipy.optimize import linear_sum_assignment

    labels = list(projected)
    if not labels or not found:
        return {}, {}
    P = np.array([projected[k] for k in labels])
    F = np.array(found)
    D = np.linalg.norm(P[:, None, :] - F[None, :, :], axis=2)
    rows, cols = linear_sum_assignment(np.minimum(D, 1e6))
    det, err = {}, {}
    for r_, c_ in zip(rows, cols, strict=True):
        if D[r_, c_] <= gate_px:
            det[labels[r_]] = F[c_]
            err[labels[r_]] = float(D[r_, c_])
    return det, err


def projection_check(
    get_frame: Callable[[int], np.ndarray],
    frame_positions: Sequence[int],
    frame_indices: Sequence[int],
    sample_times_ns: np.ndarray,
    mocap_times_ns: np.ndarray,
    markers_mm: dict[str, np.ndarray],
    intrinsics: Intrinsics,
    T_cam_from_mocap: RigidTransform,
    *,
    marker_diameter_mm: float = BEAD_DIAMETER_MM,
    search_px: float = 60.0,
    polarity: str = "auto",
    pixel_spacing_mm: float = 1.0,
    sid_mm: float | None = None,
    max_gap_ns: int = DEFAULT_MAX_GAP_NS,
) -> ProjectionReport:
    """Project markers into frames and measure the distance to the detected discs.

    Parameters
    ----------
    get_frame : callable int -> ndarray (H, W)
        Returns the image at a position of the series.
    frame_positions : sequence of int
        Series positions to check.
    frame_indices : sequence of int
        Their acquisition indices (reported).
    sample_times_ns : ndarray, shape (len(frame_positions),)
        Exposure instant of each frame on the MoCap clock (NaN-free; frames without one are skipped
        by the caller).
    mocap_times_ns : ndarray, shape (M,)
    markers_mm : dict label -> ndarray (M, 3)
        Trajectories in the MoCap frame, NaN where occluded; taken to each exposure instant by
        :func:`fluo_common.markers.markers_at` (a marker absent there is not checked).
    intrinsics, T_cam_from_mocap
        The (updated) camera.
    marker_diameter_mm : float
        Diameter of what the X-ray shows of a marker (the phantom's radio-opaque bead: 7 mm); sets the
        radius range searched, 0.5-2.2 times the expected image radius (so a whole 14 mm marker
        is found too).
    search_px : float
        Half-size of the window searched around each projection.
    max_gap_ns : int
        Longest occlusion interpolated across (:func:`fluo_common.markers.markers_at`).
    """
    sid = float(sid_mm if sid_mm is not None else intrinsics.fx_px * pixel_spacing_mm)
    frames: list[FrameProjection] = []
    labels = list(markers_mm)
    traj = np.stack([np.asarray(markers_mm[lab], float).reshape(-1, 3) for lab in labels], axis=1) if labels \
        else np.zeros((len(mocap_times_ns), 0, 3))
    at = markers_at(mocap_times_ns, traj, np.asarray(sample_times_ns, np.int64), max_gap_ns=max_gap_ns)
    interp = {lab: at[:, c] for c, lab in enumerate(labels)}
    for k, (pos, idx) in enumerate(zip(frame_positions, frame_indices, strict=True)):
        img = None
        proj_d, depth_d = {}, {}
        found: list[np.ndarray] = []
        for lab, xyz in interp.items():
            p3 = xyz[k]
            if not np.all(np.isfinite(p3)):
                continue
            uv = project_points(p3[None], intrinsics, T_cam_from_mocap)[0]
            if not np.all(np.isfinite(uv)):
                continue
            if not (-search_px <= uv[0] < intrinsics.width_px + search_px
                    and -search_px <= uv[1] < intrinsics.height_px + search_px):
                continue
            depth = float(T_cam_from_mocap.apply(p3)[1])  # thesis cam frame: y along the beam
            r = expected_radius_px(marker_diameter_mm, depth, intrinsics.fx_px)
            if img is None:
                img = np.asarray(get_frame(pos))
            roi = (int(uv[0] - search_px), int(uv[1] - search_px), int(uv[0] + search_px) + 1,
                   int(uv[1] + search_px) + 1)
            discs = detect_discs(img, min_radius_px=max(1.5, 0.5 * r), max_radius_px=2.2 * r + 1,
                                 polarity=polarity, max_discs=8, roi=roi)
            proj_d[lab] = uv
            depth_d[lab] = depth
            found += [c for c in discs.centres_px if not any(np.hypot(*(c - q)) < 1.0 for q in found)]
        # markers that project onto each other (medial/lateral epicondyle markers in a lateral view)
        # cannot be told apart in the image: not scored
        radius = {lab: expected_radius_px(marker_diameter_mm, depth_d[lab], intrinsics.fx_px) for lab in proj_d}
        close = {a for a in proj_d for b in proj_d
                 if a != b and np.hypot(*(proj_d[a] - proj_d[b])) < 2.5 * max(radius[a], radius[b])}
        det_d, err_d = _assign({k: v for k, v in proj_d.items() if k not in close}, found, search_px)
        frames.append(FrameProjection(int(idx), proj_d, det_d, err_d, depth_d))
    return ProjectionReport(frames, float(pixel_spacing_mm), sid)
