"""Independent X-ray image formation: exact ray / primitive path lengths, detector physics.

The renderer never samples a voxel volume. For every detector pixel a ray leaves the source (origin
of the thesis ``cam`` frame) towards the pixel centre (or ``supersample**2`` points inside the pixel)
and is intersected analytically with every convex primitive of :mod:`.anatomy`; the path length of
a ray through a *group* of primitives is the length of the union of their intervals (so overlapping
shapes are not counted twice). The attenuation line integral is
``sum_groups mu[tissue] * L_group``, with bone cores entered as negative excess (see
:data:`TISSUE_MU`).

Detector model (:func:`detector_image`): primary intensity ``N0 exp(-int mu)`` with a heel-effect /
vignetting gain, a low-frequency scatter term, optionally an image-intensifier field and an exposure
gain (:mod:`.detector`), a Gaussian detector PSF, quantum noise (Gaussian approximation of Poisson),
then the logarithmic 12-bit display mapping used by fluoroscopes (fixed reference photon count, so
automatic exposure changes move the grey levels).

Intensity convention (stated once): stored pixel values increase with transmitted intensity, so the
background (air) is brightest, soft tissue is mid-grey, bone is darker than soft tissue and the
metal marker beads are darkest (MONOCHROME2). This is how a fluoroscopy monitor shows the detector
signal after its usual log transform and inversion of the radiograph look ("black bone").
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
from scipy import ndimage

from fluo_common.camera import Intrinsics
from fluo_mocap_bringup.phantom.anatomy import MU_PER_MM, Primitive
from fluo_mocap_bringup.phantom.detector import IntensifierField

__all__ = ["TISSUE_MU", "detector_image", "line_integral", "ray_directions", "render_paths"]

#: Attenuation per tissue label (1/mm). ``inner`` is cancellous bone minus cortical bone (negative).
TISSUE_MU = {
    "soft": MU_PER_MM["soft"],
    "bone": MU_PER_MM["cortical"],
    "inner": MU_PER_MM["cancellous"] - MU_PER_MM["cortical"],
    "marker": MU_PER_MM["marker"],
    "pmma": MU_PER_MM["pmma"],
    "pmma_inner": -MU_PER_MM["pmma"],
    # Insulated copper lead (shielded EMG / sensor cable, ~2 mm) averaged over its cross-section:
    # copper (mu ~1.43 /mm at 60 keV) fills ~12 % (stranded core plus shield braid), PVC / silicone
    # insulation (~0.04 /mm) the rest: 0.12 * 1.43 + 0.88 * 0.04 ~ 0.21 -> 0.20 /mm, ten times soft
    # tissue. Real knee frames (L_Hop_Cam1_001_UND.0138) show ~2 mm leads at <= 0.67 of the
    # (saturated) air level, i.e. mu L >= 0.4 over ~2 mm, so >= 0.2 /mm; a lead with 4 % copper
    # (0.10 /mm) would be fainter than the real ones.
    "cable": 0.20,
}

_BIG = 1e9


def ray_directions(intrinsics: Intrinsics, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Unit ray directions (N, 3) in the thesis ``cam`` frame through pixel points ``(cols, rows)``.

    Notes
    -----
    In OpenCV coordinates the ray is ``((u - cx) / fx, (v - cy) / fy, 1)``; the thesis frame has
    ``(x, y, z)_cam = (x_cv, z_cv, -y_cv)`` (:mod:`fluo_common.camera`).
    """
    u = np.asarray(cols, float)
    v = np.asarray(rows, float)
    d = np.stack([(u - intrinsics.cx_px) / intrinsics.fx_px, np.ones_like(u),
                  -(v - intrinsics.cy_px) / intrinsics.fy_px], axis=-1)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def _intervals(prim: Primitive, T_cam_from_seg: np.ndarray, d_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Entry and exit distances (mm from the source) of rays ``d_cam`` (N, 3) through ``prim``;
    ``(+BIG, -BIG)`` where a ray misses."""
    R_sc = T_cam_from_seg[:3, :3]
    t_sc = T_cam_from_seg[:3, 3]
    o_seg = -R_sc.T @ t_sc
    inv_s = 1.0 / prim.semi_mm
    o = (prim.R.T @ (o_seg - prim.center_mm)) * inv_s
    M = (prim.R.T @ R_sc.T) * inv_s[:, None]
    d = d_cam @ M.T
    if prim.kind == "cuboid":
        with np.errstate(divide="ignore", invalid="ignore"):
            t_a = (-1.0 - o) / d
            t_b = (1.0 - o) / d
        lo = np.nanmax(np.minimum(t_a, t_b), axis=1)
        hi = np.nanmin(np.maximum(t_a, t_b), axis=1)
        hit = hi > lo
        return np.where(hit, lo, _BIG), np.where(hit, hi, -_BIG)
    if prim.kind == "ellipsoid":
        a = np.einsum("ij,ij->i", d, d)
        b = 2.0 * (d @ o)
        c = o @ o - 1.0
    else:  # cylinder along local z
        a = d[:, 0] ** 2 + d[:, 1] ** 2
        b = 2.0 * (d[:, 0] * o[0] + d[:, 1] * o[1])
        c = o[0] ** 2 + o[1] ** 2 - 1.0
    disc = b * b - 4.0 * a * c
    hit = (disc > 0) & (a > 1e-18)
    sq = np.sqrt(np.where(hit, disc, 0.0))
    a2 = np.where(hit, 2.0 * a, 1.0)
    lo = (-b - sq) / a2
    hi = (-b + sq) / a2
    if prim.kind == "cylinder":
        dz = d[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            z_a = (-1.0 - o[2]) / dz
            z_b = (1.0 - o[2]) / dz
        par = np.abs(dz) < 1e-15
        inside_slab = abs(o[2]) <= 1.0
        z_lo = np.where(par, -_BIG if inside_slab else _BIG, np.minimum(z_a, z_b))
        z_hi = np.where(par, _BIG if inside_slab else -_BIG, np.maximum(z_a, z_b))
        lo = np.maximum(lo, z_lo)
        hi = np.minimum(hi, z_hi)
        hit &= hi > lo
    lo = np.maximum(lo, 0.0)
    hit &= hi > lo
    return np.where(hit, lo, _BIG), np.where(hit, hi, -_BIG)


def _union_length(starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """Total length of the union of K intervals per ray; ``starts, ends`` shape (K, N)."""
    if starts.shape[0] == 1:
        return np.maximum(ends[0] - starts[0], 0.0)
    order = np.argsort(starts, axis=0)
    s = np.take_along_axis(starts, order, axis=0)
    e = np.take_along_axis(ends, order, axis=0)
    total = np.zeros(s.shape[1])
    cur_s, cur_e = s[0].copy(), e[0].copy()
    for k in range(1, s.shape[0]):
        new = s[k] > cur_e
        total += np.where(new, np.maximum(cur_e - cur_s, 0.0), 0.0)
        cur_s = np.where(new, s[k], cur_s)
        cur_e = np.where(new, e[k], np.maximum(cur_e, e[k]))
    total += np.maximum(cur_e - cur_s, 0.0)
    return total


def _bbox_px(prim: Primitive, T_cam_from_seg: np.ndarray, intr: Intrinsics) -> tuple[int, int, int, int] | None:
    """Pixel bounding box (r0, r1, c0, c1), half-open, of the primitive's bounding sphere; None if it
    is outside the image; the whole image if the sphere reaches the source plane."""
    c = T_cam_from_seg[:3, :3] @ prim.center_mm + T_cam_from_seg[:3, 3]
    r = prim.bounding_radius_mm
    W, H = intr.width_px, intr.height_px
    # The projection of the cube around the bounding sphere contains the projection of the sphere.
    corners = c + r * np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], float)
    if np.any(corners[:, 1] <= 1.0):
        return (0, H, 0, W) if np.any(corners[:, 1] > 0) else None
    u = intr.fx_px * corners[:, 0] / corners[:, 1] + intr.cx_px
    v = -intr.fy_px * corners[:, 2] / corners[:, 1] + intr.cy_px
    c0, c1 = int(np.floor(u.min())) - 1, int(np.ceil(u.max())) + 2
    r0, r1 = int(np.floor(v.min())) - 1, int(np.ceil(v.max())) + 2
    c0, c1, r0, r1 = max(c0, 0), min(c1, W), max(r0, 0), min(r1, H)
    if c0 >= c1 or r0 >= r1:
        return None
    return (r0, r1, c0, c1)


def render_paths(
    intrinsics: Intrinsics,
    items: Iterable[tuple[Primitive, np.ndarray]],
    *,
    supersample: int = 1,
    marker_supersample: int = 4,
    tile_rows: int = 96,
) -> dict[str, np.ndarray]:
    """Path length (mm) of every pixel's ray through every group of primitives.

    Parameters
    ----------
    intrinsics : Intrinsics
        The TRUE camera (the image is formed with the true SID).
    items : iterable of (Primitive, T_cam_from_segment (4, 4))
        Each primitive with the pose of its segment in the camera frame.
    supersample : int
        Rays per pixel along each axis (path lengths are averaged over the pixel area).
    marker_supersample : int
        Same for the small marker beads (group names starting with ``marker``), which are summed,
        not united.

    Returns
    -------
    dict group -> ndarray (H, W) float32
        Mean path length over the pixel, plus ``"<group>@cover"`` (fraction of sub-rays that hit) for
        groups named ``femur``.
    """
    H, W = intrinsics.height_px, intrinsics.width_px
    by_group: dict[str, list[tuple[Primitive, np.ndarray, tuple]]] = {}
    for prim, T in items:
        bb = _bbox_px(prim, np.asarray(T, float), intrinsics)
        if bb is not None:
            by_group.setdefault(prim.group, []).append((prim, np.asarray(T, float), bb))
    out: dict[str, np.ndarray] = {}
    for group, plist in by_group.items():
        is_marker = group.startswith("marker")
        ss = marker_supersample if is_marker else supersample
        offs = (np.arange(ss) + 0.5) / ss - 0.5
        acc = np.zeros((H, W), np.float32)
        cover = np.zeros((H, W), np.float32) if group == "femur" else None
        if is_marker:
            for prim, T, (r0, r1, c0, c1) in plist:
                rr, cc, dr, dc = np.meshgrid(np.arange(r0, r1), np.arange(c0, c1), offs, offs, indexing="ij")
                d = ray_directions(intrinsics, (rr + dr).ravel(), (cc + dc).ravel())
                lo, hi = _intervals(prim, T, d)
                L = np.maximum(hi - lo, 0.0).reshape(r1 - r0, c1 - c0, ss * ss).mean(axis=2)
                acc[r0:r1, c0:c1] += L.astype(np.float32)
            out[group] = acc
            continue
        R0 = min(b[0] for *_, b in plist)
        R1 = max(b[1] for *_, b in plist)
        for t0 in range(R0, R1, tile_rows):
            t1 = min(t0 + tile_rows, R1)
            act = [(p, T, b) for p, T, b in plist if b[0] < t1 and b[1] > t0]
            if not act:
                continue
            c0 = min(b[2] for *_, b in act)
            c1 = max(b[3] for *_, b in act)
            rr, cc, dr, dc = np.meshgrid(np.arange(t0, t1), np.arange(c0, c1), offs, offs, indexing="ij")
            d = ray_directions(intrinsics, (rr + dr).ravel(), (cc + dc).ravel())
            S = np.empty((len(act), d.shape[0]))
            E = np.empty((len(act), d.shape[0]))
            for k, (p, T, _) in enumerate(act):
                S[k], E[k] = _intervals(p, T, d)
            L = _union_length(S, E).reshape(t1 - t0, c1 - c0, ss * ss)
            acc[t0:t1, c0:c1] = L.mean(axis=2)
            if cover is not None:
                cover[t0:t1, c0:c1] = (L > 0).mean(axis=2)
        out[group] = acc
        if cover is not None:
            out[group + "@cover"] = cover
    return out


def line_integral(paths: dict[str, np.ndarray], tissue_of_group: dict[str, str], shape) -> np.ndarray:
    """``sum_g mu[tissue(g)] * L_g`` (dimensionless), shape (H, W)."""
    total = np.zeros(shape, np.float32)
    for g, L in paths.items():
        if "@" in g:
            continue
        total += np.float32(TISSUE_MU[tissue_of_group[g]]) * L
    return total


def detector_image(
    mu_integral: np.ndarray,
    *,
    rng: np.random.Generator,
    pixel_mm: float,
    photons_per_mm2: float = 20000.0,
    psf_sigma_mm: float = 0.30,
    scatter_fraction: float = 0.18,
    noise: bool = True,
    field: IntensifierField | None = None,
    exposure_gain: float = 1.0,
) -> np.ndarray:
    """Detector signal to stored 12-bit pixels (uint16, MONOCHROME2, bright = more transmission).

    Parameters
    ----------
    mu_integral : ndarray (H, W)
        Attenuation line integral per pixel (dimensionless).
    rng : numpy.random.Generator
        Draws the quantum noise (one (H, W) float32 normal field when ``noise``).
    pixel_mm : float
        Stored pixel size at the detector (mm); sets photons per pixel and the PSF width in pixels.
    photons_per_mm2 : float
        Unattenuated photons per mm^2 at exposure gain 1; ``N0 = photons_per_mm2 pixel_mm^2``.
    psf_sigma_mm : float
        Gaussian detector PSF (mm at the detector).
    scatter_fraction : float
        Weight of the low-frequency scatter term relative to the primary.
    noise : bool
        Add quantum noise (Gaussian approximation of Poisson), at full resolution.
    field : IntensifierField or None
        Image-intensifier field (circular aperture, dark surround, measured vignetting) replacing the
        generic radial vignetting ``1 - 0.12 r^2``; the heel effect is kept. ``None``: the generic
        flat-panel-like gain (the behaviour before fields existed, bit for bit at gain 1).
    exposure_gain : float
        Tube output relative to the reference (from :class:`~.detector.AutoExposure`): multiplies
        the photons, so primary, scatter and the signal-to-noise ratio. The grey mapping keeps the
        reference ``N0`` of gain 1, so a gain ``k`` shifts grey levels by ``560 ln k``.

    Returns
    -------
    ndarray (H, W) uint16
        Values in [0, 4095].

    Notes
    -----
    ``P = k N0 h(u) g(u, v) exp(-mu_int)`` (``k`` the exposure gain, ``h`` the heel effect,
    ``g = 1 - 0.12 r^2`` without a field); ``I = P + s G_big * P``; with a field ``I = g_field I``;
    ``I = G_psf * I``; ``I += sqrt(I) n``; stored value ``= clip(3700 + 560 ln(I / N0), 0, 4095)``.
    """
    H, W = mu_integral.shape
    n0 = photons_per_mm2 * pixel_mm * pixel_mm
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    heel = 1.0 + 0.06 * (xx / max(W - 1, 1) - 0.5)
    if field is None:
        r2 = ((xx - (W - 1) / 2) / (W / 2)) ** 2 + ((yy - (H - 1) / 2) / (H / 2)) ** 2
        gain = (1.0 - 0.12 * r2) * heel  # vignetting + heel effect
    else:
        gain = heel
    primary = (n0 * float(exposure_gain)) * gain * np.exp(-mu_integral.astype(np.float32))
    small = ndimage.zoom(primary, 1 / 8, order=1) if min(H, W) >= 64 else primary
    scat = ndimage.gaussian_filter(small, sigma=max(2.0, 60.0 / (pixel_mm * 8)))
    if small is not primary:
        scat = ndimage.zoom(scat, (H / scat.shape[0], W / scat.shape[1]), order=1)[:H, :W]
    intensity = primary + scatter_fraction * scat
    if field is not None:
        intensity = intensity * field.gain(H, W)
    sigma_px = psf_sigma_mm / pixel_mm
    if sigma_px > 0.2:
        intensity = ndimage.gaussian_filter(intensity, sigma_px)
    if noise:
        intensity = intensity + np.sqrt(np.maximum(intensity, 0)) * rng.standard_normal((H, W), dtype=np.float32)
    intensity = np.maximum(intensity, 0.5)
    value = 3700.0 + 560.0 * np.log(intensity / n0)
    return np.clip(np.rint(value), 0, 4095).astype(np.uint16)
