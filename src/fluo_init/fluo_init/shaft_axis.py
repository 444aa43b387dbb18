"""The femoral shaft direction of a segmented bone model (beyond the thesis, issue 7 (a)).

The thesis builds the bone cube with the RAS superior axis ``[0, 0, 1]`` as the femur's long axis
(2.2.4) and names that approximation as one cause of its rotation errors (4.2): an MRI volume is not
aligned with the femur, and a tilt between the scanner's z axis and the shaft goes straight into the
initial pose. When the segmented bone reaches far enough above the condyles we use the principal
axis of its shaft part instead.

Method
------
1. Cut the bone into axial slices ``slice_mm`` thick and take each slice's cross-section area (point
   count per distinct voxel layer) and centre (mean x, y).
2. Shaft part: the run of slices, going down from the most proximal one, whose area stays within
   ``area_ratio`` times the proximal area (the median of the most proximal quarter of the slices).
   The metaphyseal flare and the condyles are wider and end the run; they would otherwise tilt the
   axis towards whichever side they bulge.
3. Principal axis of the shaft part: the first principal direction of the slice centres (weighted by
   area), oriented proximally. For a straight shaft of any cross-section the slice centres lie on its
   axis, so a tilted cylinder is recovered exactly, which a principal axis of all the shaft's points
   is only for a long one.
4. Documented fallback to ``[0, 0, 1]`` (``method = "ras_superior"``, with the reason) when the shaft
   part is shorter than ``min_length_mm`` or has fewer than ``min_slices`` slices, or the axis is more
   than ``max_tilt_deg`` from superior (then the volume is probably not RAS and the fallback is as
   good as any guess). The thesis' short distal femurs end up here, as it found (4.2).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["ShaftAxis", "bone_shaft_axis"]

_SUPERIOR = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class ShaftAxis:
    """A proximal direction of the femur in the bone frame.

    Attributes
    ----------
    direction : ndarray, shape (3,)
        Unit vector, proximal.
    method : str
        ``"pca_shaft"`` or ``"ras_superior"`` (the thesis' choice, also the fallback).
    reason : str
        Why the fallback was taken (empty for the principal axis).
    shaft_length_mm : float
        Height of the shaft part (0 if there is none).
    tilt_deg : float
        Angle between ``direction`` and the RAS superior axis.
    """

    direction: np.ndarray
    method: str
    reason: str
    shaft_length_mm: float
    tilt_deg: float


def _fallback(reason: str, length: float = 0.0) -> ShaftAxis:
    return ShaftAxis(_SUPERIOR.copy(), "ras_superior", reason, float(length), 0.0)


def bone_shaft_axis(
    points_mm: np.ndarray,
    *,
    slice_mm: float = 2.0,
    area_ratio: float = 1.1,
    min_length_mm: float = 40.0,
    min_slices: int = 10,
    max_tilt_deg: float = 30.0,
) -> ShaftAxis:
    """Principal axis of the shaft part of a segmented femur, or the documented fallback.

    Parameters
    ----------
    points_mm : ndarray, shape (N, 3)
        Femur voxel coordinates in the bone frame (RAS, mm).
    slice_mm : float
        Axial slice thickness.
    area_ratio : float
        A slice belongs to the shaft while its area is at most this times the proximal area.
    min_length_mm, min_slices, max_tilt_deg
        Acceptance limits (module docstring).

    Returns
    -------
    ShaftAxis

    Notes
    -----
    With slice centres ``c_k`` and areas ``a_k``: ``C = sum a_k (c_k - c)(c_k - c)^T / sum a_k``,
    direction = the eigenvector of the largest eigenvalue of ``C``, with a positive z component.
    """
    p = np.asarray(points_mm, float)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] == 0:
        raise ValueError(f"points_mm must have shape (N, 3) with N > 0, got {p.shape}")
    if not slice_mm > 0 or not area_ratio > 1:
        raise ValueError(f"need slice_mm > 0 and area_ratio > 1, got {slice_mm}, {area_ratio}")
    k = np.floor((p[:, 2] - p[:, 2].min()) / slice_mm).astype(int)
    npts = np.bincount(k)
    # Voxel grids put 2 or 3 voxel layers into a slice whose thickness is not a multiple of the
    # voxel size: the area of a slice is its point count per distinct z layer.
    _, first = np.unique(np.round(p[:, 2], 4), return_index=True)
    layers = np.bincount(k[first], minlength=npts.size)
    counts = npts / np.maximum(layers, 1)
    used = np.flatnonzero(npts)
    if used.size < min_slices:
        return _fallback(f"the bone model spans only {used.size} slices of {slice_mm:g} mm")
    sums = np.stack([np.bincount(k, weights=p[:, j], minlength=counts.size) for j in range(3)], axis=1)
    # the most proximal slice is cut by the volume's edge; leave it out of the reference area
    top = used[:-1] if used.size > 1 else used
    ref = float(np.median(counts[top[-max(1, top.size // 4):]]))
    shaft = []
    for i in top[::-1]:
        if counts[i] > area_ratio * ref:
            break
        shaft.append(i)
    shaft = np.array(sorted(shaft), dtype=int)
    length = float(shaft.size * slice_mm)
    if shaft.size < min_slices or length < min_length_mm:
        return _fallback(
            f"shaft part is {length:.0f} mm long ({shaft.size} slices; need {min_length_mm:g} mm and "
            f"{min_slices} slices): the bone model is too short for a shaft axis", length)
    a = counts[shaft].astype(float)
    c = sums[shaft] / npts[shaft][:, None]
    w = a / a.sum()
    X = c - w @ c
    _evals, evecs = np.linalg.eigh((X * w[:, None]).T @ X)
    e1 = evecs[:, 2]
    if e1[2] < 0:
        e1 = -e1
    tilt = float(np.degrees(np.arccos(np.clip(e1 @ _SUPERIOR, -1.0, 1.0))))
    if tilt > max_tilt_deg:
        return _fallback(
            f"shaft axis is {tilt:.0f} deg from superior (limit {max_tilt_deg:g}); is the volume RAS?", length)
    return ShaftAxis(e1, "pca_shaft", "", length, tilt)
