"""Marker discs in X-ray images: detection (Hough circles, thesis 2.1.2), sub-pixel centres, and
matching detections to known 3D markers without clicking.

Detection
    ``cv2.HoughCircles`` (the gradient variant that scores circle completeness, so it works for dark
    and bright discs alike) finds candidates; each centre is then refined to sub-pixel accuracy, first
    by the contrast-weighted centroid against a plane fitted to a surrounding annulus, then by a
    circle fitted to the disc's edge with outlier rejection (robust to a box wall or a bone border
    crossing the neighbourhood, which biases a centroid by up to a pixel). The Hough
    centre alone is quantised to about a pixel, the refined one is well below that on a clean disc,
    which matters for a 2 px projection budget.
Matching
    With no prior pose, three 3D markers and three detections fix the pose up to four P3P solutions;
    every hypothesis is scored by how many of the other markers it projects onto a detection
    (``gate_px``), and the best one is refined by PnP on all matched pairs. A box whose marker layout
    is symmetric gives equally good hypotheses: ``ambiguous`` is then True.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment

from fluo_common.camera import Intrinsics, T_cam_from_cam_cv, project_points
from fluo_common.constants import MAD_TO_SIGMA
from fluo_common.transforms import RigidTransform

__all__ = [
    "Discs",
    "MatchResult",
    "detect_discs",
    "disc_score",
    "edge_circle",
    "expected_radius_px",
    "match_to_markers",
    "nearest_disc",
    "refine_centre",
]


@dataclass(frozen=True)
class Discs:
    """Detected discs.

    Attributes
    ----------
    centres_px : ndarray, shape (K, 2)
        Sub-pixel centres ``(u, v)``.
    radii_px : ndarray, shape (K,)
    contrast : ndarray, shape (K,)
        Mean |disc - background| in image units (used to rank detections).
    """

    centres_px: np.ndarray
    radii_px: np.ndarray
    contrast: np.ndarray

    def __len__(self) -> int:
        return int(self.centres_px.shape[0])


def expected_radius_px(diameter_mm: float, depth_mm: float, f_px: float) -> float:
    """Image radius of a sphere of ``diameter_mm`` at ``depth_mm`` from the source (pinhole)."""
    return 0.5 * diameter_mm * f_px / depth_mm


def _to_u8(image: np.ndarray) -> np.ndarray:
    a = np.asarray(image, float)
    lo, hi = np.percentile(a, [0.5, 99.5])
    if hi <= lo:
        hi = lo + 1.0
    return np.clip((a - lo) * (255.0 / (hi - lo)), 0, 255).astype(np.uint8)


def refine_centre(image: np.ndarray, centre_px, radius_px: float, *, iterations: int = 3) -> tuple[np.ndarray, float]:
    """Sub-pixel disc centre: contrast-weighted centroid inside ``1.25 r`` against a plane fitted to
    the annulus ``[1.6 r, 2.4 r]``.

    Returns
    -------
    (centre (2,), contrast)
        ``contrast`` is the signed mean of ``disc - background`` (negative for a dark disc); the
        centre is returned unchanged with contrast 0 when the window leaves the image.
    """
    a = np.asarray(image, float)
    c = np.asarray(centre_px, float).copy()
    r = max(float(radius_px), 1.0)
    contrast = 0.0
    for _ in range(iterations):
        R = int(np.ceil(2.5 * r)) + 1
        u0, v0 = round(c[0]), round(c[1])
        x0, x1 = max(u0 - R, 0), min(u0 + R + 1, a.shape[1])
        y0, y1 = max(v0 - R, 0), min(v0 + R + 1, a.shape[0])
        if x1 - x0 < 3 or y1 - y0 < 3:
            return c, 0.0
        win = a[y0:y1, x0:x1]
        yy, xx = np.mgrid[y0:y1, x0:x1]
        d = np.hypot(xx - c[0], yy - c[1])
        ring = (d >= 1.6 * r) & (d <= 2.4 * r)
        inner = d <= 1.25 * r
        if ring.sum() < 8 or inner.sum() < 3:
            return c, 0.0
        # background: a plane fitted to the annulus (handles the heel effect / soft-tissue gradients)
        A = np.column_stack([xx[ring] - c[0], yy[ring] - c[1], np.ones(int(ring.sum()))])
        coef, *_ = np.linalg.lstsq(A, win[ring], rcond=None)
        diff = win - (coef[0] * (xx - c[0]) + coef[1] * (yy - c[1]) + coef[2])
        contrast = float(np.mean(diff[d <= 0.8 * r])) if np.any(d <= 0.8 * r) else float(np.mean(diff[inner]))
        w = np.where(inner, np.clip(np.sign(contrast) * diff, 0, None), 0.0)
        if w.sum() <= 0:
            return c, contrast
        c = np.array([(w * xx).sum() / w.sum(), (w * yy).sum() / w.sum()])
    return c, contrast


def disc_score(image: np.ndarray, centre_px, radius_px: float) -> float:
    """How disc-like the neighbourhood is: the correlation (-1..1, sign-free) between the
    background-subtracted patch within ``1.6 r`` and a sphere's path-length profile of radius ``r``.
    A bead scores ~0.9-1; a straight edge, a noise blob or a bone border much less."""
    a = np.asarray(image, float)
    c = np.asarray(centre_px, float)
    r = max(float(radius_px), 1.0)
    R = int(np.ceil(2.4 * r)) + 1
    u0, v0 = round(c[0]), round(c[1])
    x0, x1 = max(u0 - R, 0), min(u0 + R + 1, a.shape[1])
    y0, y1 = max(v0 - R, 0), min(v0 + R + 1, a.shape[0])
    if x1 - x0 < 3 or y1 - y0 < 3:
        return 0.0
    win = a[y0:y1, x0:x1]
    yy, xx = np.mgrid[y0:y1, x0:x1]
    d = np.hypot(xx - c[0], yy - c[1])
    ring = (d >= 1.6 * r) & (d <= 2.4 * r)
    if ring.sum() < 8:
        return 0.0
    A = np.column_stack([xx[ring] - c[0], yy[ring] - c[1], np.ones(int(ring.sum()))])
    coef, *_ = np.linalg.lstsq(A, win[ring], rcond=None)
    diff = win - (coef[0] * (xx - c[0]) + coef[1] * (yy - c[1]) + coef[2])
    m = d <= 1.6 * r
    t = np.sqrt(np.clip(1.0 - (d[m] / r) ** 2, 0.0, None))
    x = diff[m]
    if x.std() <= 0 or t.std() <= 0:
        return 0.0
    return float(abs(np.corrcoef(x, t)[0, 1]))


def edge_circle(image: np.ndarray, centre_px, radius_px: float, *, n_rays: int = 72,
                max_residual_px: float = 0.5) -> tuple[np.ndarray, float, int] | None:
    """Sub-pixel circle fitted to the disc's edge: along ``n_rays`` rays from ``centre_px`` the radius
    of steepest intensity change in ``[0.5 r, 1.6 r]`` (parabolic peak), then an algebraic circle fit
    with iterative rejection of edge points farther than ``max_residual_px`` from the circle.

    Rays that cross another edge (a box wall, an overlapping bone border) give outlying edge points
    and are rejected, so the centre is not pulled the way a centroid is.

    Returns
    -------
    (centre (2,), radius, n_inliers) or None when fewer than half the rays survive.
    """
    from scipy.ndimage import gaussian_filter, map_coordinates

    a = np.asarray(image, float)
    c = np.asarray(centre_px, float)
    r = max(float(radius_px), 2.0)
    R = int(np.ceil(1.8 * r)) + 3
    u0, v0 = round(c[0]), round(c[1])
    x0, y0 = max(u0 - R, 0), max(v0 - R, 0)
    x1, y1 = min(u0 + R + 1, a.shape[1]), min(v0 + R + 1, a.shape[0])
    if x1 - x0 < 8 or y1 - y0 < 8:
        return None
    win = gaussian_filter(a[y0:y1, x0:x1], 0.7)
    ang = np.linspace(0, 2 * np.pi, n_rays, endpoint=False)
    rad = np.linspace(0.5 * r, 1.6 * r, max(int(4 * 1.1 * r), 12))
    xs = c[0] - x0 + np.cos(ang)[:, None] * rad[None, :]
    ys = c[1] - y0 + np.sin(ang)[:, None] * rad[None, :]
    prof = map_coordinates(win, [ys.ravel(), xs.ravel()], order=1, mode="nearest").reshape(xs.shape)
    g = np.abs(np.gradient(prof, rad, axis=1))
    j = np.argmax(g[:, 1:-1], axis=1) + 1
    gm, g0, g1 = g[np.arange(n_rays), j], g[np.arange(n_rays), j - 1], g[np.arange(n_rays), j + 1]
    den = g0 - 2 * gm + g1
    frac = np.where(den < 0, 0.5 * (g0 - g1) / np.where(den < 0, den, -1), 0.0)
    re = rad[j] + np.clip(frac, -0.5, 0.5) * (rad[1] - rad[0])
    pts = np.column_stack([c[0] + np.cos(ang) * re, c[1] + np.sin(ang) * re])
    keep = np.ones(n_rays, bool)
    for _ in range(5):
        if keep.sum() < n_rays // 2:
            return None
        P = pts[keep]
        A = np.column_stack([2 * P[:, 0], 2 * P[:, 1], np.ones(len(P))])
        sol, *_ = np.linalg.lstsq(A, (P**2).sum(axis=1), rcond=None)
        cc = sol[:2]
        rr = float(np.sqrt(max(sol[2] + cc @ cc, 1e-9)))
        res = np.abs(np.linalg.norm(pts - cc, axis=1) - rr)
        new = res <= max(max_residual_px, 2.5 * MAD_TO_SIGMA * np.median(res[keep]))
        new &= res <= 3 * max_residual_px
        if np.array_equal(new, keep):
            break
        keep = new
    if keep.sum() < n_rays // 2:
        return None
    return cc, rr, int(keep.sum())


def _log_candidates(a: np.ndarray, r_min: float, r_max: float, polarity: str, noise: float,
                    k_sigma: float = 5.0, max_n: int = 200) -> list[np.ndarray]:
    """(u, v, r) of scale-normalised LoG extrema for radii in [r_min, r_max] (disc radius ~ sqrt(2)
    sigma)."""
    from scipy.ndimage import gaussian_laplace, maximum_filter

    sig = np.geomspace(max(r_min, 1.0) / np.sqrt(2), max(r_max, r_min + 0.5) / np.sqrt(2), 4)
    stack = np.stack([-(s_**2) * gaussian_laplace(a, s_) for s_ in sig])  # dark disc -> negative
    out = []
    for sign in ((-1.0, 1.0) if polarity == "auto" else ((1.0,) if polarity == "bright" else (-1.0,))):
        resp = -sign * stack  # positive at the disc of the wanted polarity
        peak = (resp == maximum_filter(resp, size=(3, 5, 5))) & (resp > k_sigma * noise)
        zs, ys, xs = np.nonzero(peak)
        order = np.argsort(-resp[zs, ys, xs])[:max_n]
        out += [np.array([xs[i], ys[i], np.sqrt(2) * sig[zs[i]]], float) for i in order]
    return out


def _candidates(af: np.ndarray, u8: np.ndarray, r_lo: float, r_hi: float, polarity: str,
                circularity: float) -> list[np.ndarray]:
    """(u, v, r) candidates for radii in [r_lo, r_hi]: Hough circles plus LoG blobs, both on a grid
    downsampled by ``k`` (big discs need no full resolution; centres are refined later)."""
    k = max(1, min(int(r_hi // 16), int(r_lo // 2)))
    if k > 1:
        u8 = cv2.resize(u8, (u8.shape[1] // k, u8.shape[0] // k), interpolation=cv2.INTER_AREA)
        af = cv2.resize(af, (af.shape[1] // k, af.shape[0] // k), interpolation=cv2.INTER_AREA)
    shift = np.array([0.5 * (k - 1), 0.5 * (k - 1), 0.0])
    blur = cv2.GaussianBlur(u8, (0, 0), max(0.6, r_lo / (4 * k)))
    min_r, max_r = max(int(np.floor(r_lo / k)), 1), max(int(np.ceil(r_hi / k)), 2)
    circles = None
    if max_r >= 5:  # below that the completeness Hough finds nothing and costs the most
        circles = cv2.HoughCircles(blur, cv2.HOUGH_GRADIENT_ALT, dp=1.5, minDist=max(2.0, 1.5 * min_r),
                                   param1=150, param2=float(circularity), minRadius=max(min_r, 4), maxRadius=max_r)
    out = [] if circles is None else [c * k + shift for c in circles.reshape(-1, 3)]
    # the circle-completeness Hough misses discs of a few pixels and some discs next to strong
    # edges: scale-space blobs (Laplacian of Gaussian) fill in; all are checked the same way
    noise = MAD_TO_SIGMA * np.median(np.abs(np.diff(af, axis=1))) / np.sqrt(2) + 1e-9
    out += [q * [k, k, k] + shift for q in _log_candidates(af, r_lo / k, r_hi / k, polarity, noise)]
    return out


def detect_discs(
    image: np.ndarray,
    *,
    min_radius_px: float = 3.0,
    max_radius_px: float = 60.0,
    polarity: str = "auto",
    max_discs: int = 64,
    circularity: float = 0.75,
    min_contrast_sigma: float = 4.0,
    roi: tuple[int, int, int, int] | None = None,
    edge_refine: bool = True,
    edge_tol_px: float = 0.2,
    min_score: float = 0.8,
) -> Discs:
    """Find marker discs.

    Parameters
    ----------
    image : ndarray, shape (H, W)
        uint8/uint16/float image.
    min_radius_px, max_radius_px : float
        Radius range searched.
    polarity : {"auto", "dark", "bright"}
        Keep dark discs (attenuating markers on a raw X-ray), bright ones, or both.
    max_discs : int
        Keep at most this many, strongest contrast first.
    circularity : float
        ``param2`` of ``HOUGH_GRADIENT_ALT`` (1.0 = a perfect circle).
    min_contrast_sigma : float
        Drop candidates whose contrast is below this many robust noise sigmas of the image.
    roi : (u0, v0, u1, v1), optional
        Search only this window (pixel bounds, end exclusive).
    edge_refine : bool
        Replace the centroid by the centre of a circle fitted to the disc edge (:func:`edge_circle`),
        which is not biased by a background edge next to the disc, when the two differ by more
        than ``edge_tol_px``.
    min_score : float
        Drop candidates whose :func:`disc_score` is below this (box walls, noise, bone borders).

    Returns
    -------
    Discs
        In decreasing order of |contrast|.
    """
    if polarity not in ("auto", "dark", "bright"):
        raise ValueError(f"polarity must be 'auto', 'dark' or 'bright', got {polarity!r}")
    a = np.asarray(image)
    if a.ndim != 2:
        raise ValueError(f"image must be 2-D, got shape {a.shape}")
    off = np.zeros(2)
    if roi is not None:
        u0, v0, u1, v1 = (int(x) for x in roi)
        u0, v0 = max(u0, 0), max(v0, 0)
        u1, v1 = min(u1, a.shape[1]), min(v1, a.shape[0])
        if u1 - u0 < 8 or v1 - v0 < 8:
            return Discs(np.zeros((0, 2)), np.zeros(0), np.zeros(0))
        a = a[v0:v1, u0:u1]
        off = np.array([u0, v0], float)
    af = a.astype(float)
    # robust noise level from the Laplacian-free difference of neighbours
    noise = MAD_TO_SIGMA * np.median(np.abs(np.diff(af, axis=1))) / np.sqrt(2) + 1e-9
    u8 = _to_u8(af)
    cands: list[np.ndarray] = []
    lo = float(min_radius_px)
    while True:  # one radius octave at a time: Hough cost grows fast with the range
        hi = min(2.5 * lo, float(max_radius_px))
        cands += _candidates(af, u8, lo, hi, polarity, circularity)
        if hi >= max_radius_px:
            break
        lo = hi
    centres, radii, contrast = [], [], []
    for u, v, r in cands:
        c, k = refine_centre(af, (u, v), r)
        if abs(k) < min_contrast_sigma * noise:
            continue
        if min_score > 0 and disc_score(af, c, r) < min_score:
            continue
        if edge_refine:
            ec = edge_circle(af, c, r)
            # the centroid is the more precise of the two on a clean background; where they disagree
            # by more than edge_tol_px, a neighbouring edge is biasing the centroid: take the circle
            if (ec is not None and edge_tol_px < np.hypot(*(ec[0] - c)) < 0.5 * r
                    and 0.5 * r < ec[1] < 1.6 * r):
                c, r = ec[0], ec[1]
        if (polarity == "dark" and k > 0) or (polarity == "bright" and k < 0):
            continue
        if any(np.hypot(*(c - q)) < 0.8 * min(r, rr) for q, rr in zip(centres, radii, strict=True)):
            continue
        centres.append(c)
        radii.append(float(r))
        contrast.append(k)
    if not centres:
        return Discs(np.zeros((0, 2)), np.zeros(0), np.zeros(0))
    order = np.argsort(-np.abs(np.array(contrast)))[:max_discs]
    return Discs(np.array(centres)[order] + off, np.array(radii)[order], np.array(contrast)[order])


def nearest_disc(discs: Discs, point_px, *, gate_px: float) -> int | None:
    """Index of the detection nearest ``point_px`` within ``gate_px``, or None."""
    if len(discs) == 0 or not np.all(np.isfinite(point_px)):
        return None
    d = np.linalg.norm(discs.centres_px - np.asarray(point_px, float), axis=1)
    i = int(np.argmin(d))
    return i if d[i] <= gate_px else None


@dataclass(frozen=True)
class MatchResult:
    """Detections matched to 3D markers.

    Attributes
    ----------
    ok : bool
    pairs : dict label -> (u, v)
        Matched image position per 3D marker label.
    T_cam_from_mocap : RigidTransform or None
        The pose of the winning hypothesis (coarse; refine with :func:`fluo_calib.pnp.solve_pnp`).
    n_matched : int
    mean_error_px : float
    ambiguous : bool
        Another hypothesis matched as many markers with a different assignment about as well.
    reason : str
    """

    ok: bool
    pairs: dict[str, np.ndarray] = field(default_factory=dict)
    T_cam_from_mocap: RigidTransform | None = None
    n_matched: int = 0
    mean_error_px: float = float("nan")
    ambiguous: bool = False
    reason: str = ""

    def __bool__(self) -> bool:
        return self.ok


def _assign(proj: np.ndarray, det: np.ndarray, gate: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    ok = np.all(np.isfinite(proj), axis=1)
    D = np.full((proj.shape[0], det.shape[0]), 1e6)
    D[ok] = np.linalg.norm(proj[ok, None, :] - det[None, :, :], axis=2)
    rows, cols = linear_sum_assignment(np.minimum(D, 1e6))
    keep = D[rows, cols] <= gate
    return rows[keep], cols[keep], D[rows[keep], cols[keep]]


def match_to_markers(
    markers_mm: dict[str, np.ndarray],
    discs: Discs | np.ndarray,
    intrinsics: Intrinsics,
    *,
    gate_px: float = 10.0,
    n_triples: int = 6,
    min_matched: int = 6,
) -> MatchResult:
    """Match detected discs to 3D markers with no prior pose (P3P hypotheses, see module notes).

    Parameters
    ----------
    markers_mm : dict label -> ndarray (3,)
        Visible 3D markers (MoCap frame, mm).
    discs : Discs or ndarray (K, 2)
        Detections.
    intrinsics : Intrinsics
    gate_px : float
        A projected marker counts as matched when a detection lies within this distance.
    n_triples : int
        Number of well-spread 3D triples tried (largest triangles first).
    min_matched : int
        Fewer matched markers than this is a failure.
    """
    det = discs.centres_px if isinstance(discs, Discs) else np.asarray(discs, float).reshape(-1, 2)
    labels = [k for k, v in markers_mm.items() if np.all(np.isfinite(v))]
    P = np.array([markers_mm[k] for k in labels], float).reshape(-1, 3)
    n, m = len(labels), det.shape[0]
    if n < 4 or m < 4:
        return MatchResult(False, reason=f"need at least 4 markers and 4 detections, got {n} and {m}")
    need = min(min_matched, n)
    K = intrinsics.K
    tri = sorted(itertools.combinations(range(n), 3),
                 key=lambda t: -np.linalg.norm(np.cross(P[t[1]] - P[t[0]], P[t[2]] - P[t[0]])))[:n_triples]
    best = None  # (n_matched, -mean_err, rows, cols, T)
    second = None
    seen_assign = set()
    for t in tri:
        obj = np.ascontiguousarray(P[list(t)], np.float64)
        for d3 in itertools.permutations(range(m), 3):
            img = np.ascontiguousarray(det[list(d3)], np.float64)
            try:
                cnt, rvecs, tvecs = cv2.solveP3P(obj, img, K, np.zeros(5), flags=cv2.SOLVEPNP_P3P)
            except cv2.error:
                continue
            for rv, tv in zip(rvecs[:cnt], tvecs[:cnt], strict=True):
                if tv[2, 0] <= 0:
                    continue
                T_cv = RigidTransform.from_rotvec(rv.ravel(), tv.ravel(), to_frame="cam_cv", from_frame="mocap")
                proj = project_points(P, intrinsics, T_cv)
                rows, cols, dist = _assign(proj, det, gate_px)
                if rows.size < need:
                    continue
                key = (rows.size, -float(dist.mean()))
                sig = tuple(sorted(zip(rows.tolist(), cols.tolist(), strict=True)))
                if best is None or key > best[0]:
                    if best is not None and best[4] != sig:
                        second = best
                    best = (key, rows, cols, T_cv, sig)
                elif sig != best[4] and (second is None or key > second[0]):
                    second = (key, rows, cols, T_cv, sig)
                seen_assign.add(sig)
        if best is not None and best[0][0] == n and -best[0][1] < 0.25 * gate_px:
            break
    if best is None:
        return MatchResult(False, reason=f"no pose hypothesis matched {need} markers within {gate_px:g} px")
    (cnt, neg_err), rows, cols, T_cv, sig = best
    ambiguous = second is not None and second[0][0] == cnt and -second[0][1] < max(2 * -neg_err, 1.0)
    pairs = {labels[r]: det[c].copy() for r, c in zip(rows, cols, strict=True)}
    return MatchResult(True, pairs, T_cam_from_cam_cv() @ T_cv, int(cnt), float(-neg_err), bool(ambiguous))
