"""Similarity metrics between a rendered bone and a fluoroscopy frame: WEMS, NED, SM, NCC, GC (thesis 2.2.5).

The thesis registered with three metrics (2.2.5): WEMS "assigns higher weights to strong edges in the DRR
and compares them to edges in the fluoroscopy" [34, Tsai et al. 2010], NED "computes the average
distance between detected edges in the DRR and those in the fluoroscopy" [33, Fregly et al. 2005], SM
"quantifies the contour overlap between the fluoroscopy segmentation mask and the DRR-rendered bone
silhouette". The papers' exact equations were not available to us; the definitions below are ours, each
following what the thesis and the cited papers describe. NCC is added as the classical intensity metric
of DRR registration, GC (gradient correlation) as its edge-weighted variant. Every cost is *lower is
better* and bounded, so that a bounded Powell search can compare any two poses.

Shared preparation
------------------
Both images go through the *same* blur and edge detector: Fregly et al. (2005) showed that edges found at
different scales in the model image and in the radiograph bias the out-of-plane (depth) estimate, as
the blur moves the edge of a non-step profile (a bone's path length grows like the square root of the
distance from its outline) by an amount that depends on the blur. Let ``G_s`` be a Gaussian of
``sigma_s = max(blur_sigma_px * s, min_sigma_px)`` pixels at image scale ``s`` (the fixed frame's
resampling blur is added to the rendering's, so both carry the same total blur). For an image ``I``:

* gradient ``g = |grad(G_s * I)|`` (central differences);
* non-maximum suppression along the gradient direction quantised to 4 directions (Canny 1986), with a
  sub-pixel edge position from a parabola through ``g`` at the maximum and its two neighbours;
* thresholds relative to the image's own gradient distribution: for the fixed frame the noise level
  ``n = median(g)`` over the field of view (most pixels of a radiograph are flat, so the median
  gradient measures the noise, as in the usual "automatic Canny" thresholds around the median), edges
  start at ``fixed_high_noise * n`` and continue by hysteresis down to ``fixed_low_noise * n``;
  8-connected chains shorter than ``min_chain_px`` are dropped (noise, marker beads). Percentiles of
  ``g`` were tried first: the skin outline, the contralateral leg and the field of view's circle hold
  the strongest edges and pushed the femur's (2-4 times the noise) below any useful percentile. For
  the noise-free rendering a soft ramp replaces the hysteresis so that the cost stays continuous:
  ``w = clip((g / g_ref - a) / (b - a), 0, 1)``, ``g_ref`` the 99th percentile of ``g`` over the
  explainable part of the rendering, ``a, b = render_low, render_high``.

The fixed frame's preparation (resampling, blur, edges, chains, weight and distance maps, field of
view) is done once per frame and scale (:meth:`FixedImage.from_image`); a cost evaluation blurs and
differentiates only the rendering's box (padded by ``pad_px``) and samples the fixed maps bilinearly
at the rendered edges' sub-pixel positions.

Every metric is restricted to what the bone model can explain: the explainable mask of the rendering's
box (:func:`fluo_register.render.explainable_mask`, the knee side of the model's proximal cut,
replicated into the padding) and the detector's field of view (the exposed circle). Rendered edge
weight outside the field of view counts as unmatched, so a bone that slides out of the image gets
worse, never better.

Definitions
-----------
Let ``E`` be the rendered edge points (sub-pixel positions ``p``, weights ``w_p``) inside the
explainable region.

WEMS (weighted edge-matching score; follows Tsai et al. 2010, which favours long, strong edges)::

    W(q)     = min(g(q) / (k n), 1) * min(L(q) / chain_full_px, 1)    fixed edge pixel q, chain length L,
                                                                      k = wems_saturation_noise
    W_tol(x) = max_q W(q) exp(-|x - q|^2 / (2 tol^2))                 distance-tolerant weight map
    WEMS     = sum_p w_p W_tol(p) [p in FOV] / sum_p w_p               in [0, 1]
    cost     = 1 - WEMS                                               worst 1

The rendered weights ``w_p`` are the DRR's edge strengths (thesis: "higher weights to strong edges in the
DRR"); the fixed weights favour long strong chains over the short ones of noise and marker beads.

NED (normalised edge distance; follows the distance-map matching of Fregly et al. 2005)::

    D(x) = distance from x to the nearest fixed edge pixel (scipy.ndimage.distance_transform_edt)
    NED  = sum_p w_p min(D(p), d_max) / (d_max sum_p w_p)             in [0, 1], D = d_max outside FOV
    cost = NED                                                        worst 1

SM (shape matching; thesis 2.2.5), a soft Dice so that line searches do not stall on a binary mask's
plateaus::

    s = 1 - exp(-path / silhouette_mm)        rendered soft silhouette
    m = segmentation mask resampled to the scale (area-weighted, so soft at its outline)
    SM = 2 sum(s m) / (sum(s) + sum(m))       over the padded box, explainable pixels only
    cost = 1 - SM                             worst 1

NCC (normalised cross-correlation of intensities, high-passed, robustly weighted)::

    a = path - G_h * path             rendered path (mm, bone bright), high-passed
    b = -(I - G_h * I)                fixed frame negated (bone dark -> bright), high-passed
    w = 1, then ncc_robust_iterations times:
        r = (b - m_w b) - k (a - m_w a),  k = S_ab / S_aa     residual of the weighted linear fit
        s = sqrt((S_bb - S_ab^2 / S_aa) / sum w)              its weighted RMS
        w = min(1, c s / |r|)                                 Huber weights, c = ncc_robust_c
    NCC  = S_ab / sqrt(S_aa S_bb),    S_xy = sum w (x - m_w x)(y - m_w y),  m_w the weighted mean
           over the padded box, explainable pixels inside the (eroded) field of view
    cost = 1 - min(NCC, NCC f_fov)    in [0, 2], worst 2

with ``G_h`` a Gaussian of ``ncc_highpass_px`` and ``f_fov`` the fraction of the rendered path
(explainable part) that lies in the field of view. The high-pass removes the soft tissue's smooth
thickness variation (the thigh is thickest where the femur is, so plain NCC correlates the bone with
the thigh: on the realistic phantom the plain NCC's in-plane minimum was 2-8 mm off and rose by less
than 0.01 at 3 mm; high-passed, its minimum is within 0.5 mm). It is the difference-image idea of
Penney et al. (1998, IEEE TMI 17:586) reduced to a Gaussian high-pass. The phantom's frames are already
logarithmic (``3700 + 560 ln(I / N0)``); a linear detector's frame would be log-transformed first.

GC (gradient correlation; after Penney et al. 1998, who found it among the most accurate of six
similarity measures for DRR registration)::

    g_a = grad(a),  g_b = grad(b)      central differences of the high-passed images above
    GC  = the (robust) NCC above of the stacked components (g_a,row, g_a,col) and (g_b,row, g_b,col)
          over the same pixels, less the box's own border
    cost = 1 - min(GC, GC f_fov)      in [0, 2], worst 2

Penney et al. averaged one NCC per gradient component; one NCC of both stacked weighs the two
directions by their own gradient energy and reweights their residuals together. A gradient is large
at outlines, so GC counts the bone's edges (the condyles' outlines, the articular rims) more than NCC,
which the uniform interior of a shaft dominates. Measured with NCC's robust weights and defaults:
seed 5's walk, MoCap-Normal 19 of 20 frames, strict band 17 (NCC 19 and 15), tracking 19 (17) against
19 (12); docs/registration.md, "Gradient correlation".

The weights make it an M-estimator (iteratively reweighted least squares) of the correlation: pixels whose
intensity the model cannot explain, above all the other knee where the legs cross in a lateral view (most
of NCC's misses on seed 5's walk: frames 0, 9, 25 and 26), have large residuals after the best linear fit
and count less. ``ncc_robust_c = 0`` is the plain NCC. The scale is the weighted RMS of the residual, not
its median: a median of the box's changing pixel set jumps as the pose moves (31 sign changes of the
slope along a 2 mm scan of x on frame 9, against 5 for plain NCC and 3 with the RMS), and Powell then ran
every fine search to its evaluation limit. Measured on seed 5 (20 frames) and seed 8 (24 frames),
``fluo eval register --exposure-ms 6``, docs/registration.md "Robust NCC".

Motion smear
------------
A pulsed fluoroscope's frame integrates the bone over its exposure (a few ms): on the fast frames of a
gait cycle the femur is smeared by several pixels along its motion, and a sharp rendering matched to it
moves to the wrong pose (most of NCC's misses on seed 5's walk). With ``smear_px`` (the bone's image motion
during the exposure, :func:`fluo_register.optimise.exposure_smear_px`) every rendering's padded box is
averaged over that segment, centred on its pose, before any metric (docs/registration.md, "motion blur").

Behaviour (realistic phantom, seed 7, scale 1 of 324 x 332 px, bone-fraction model with 0.5 mm
RMS error; tests/register/test_metrics.py)
--------------------------------------------------------------------------------------------------------
All four have their in-plane minimum at the truth (0.5 mm scan) with one local minimum within +-6 mm.
The weakest DoF is the rotation about the femur's long axis, which barely changes a lateral projection
(-3 deg raises sm by only 0.0016); at scale 0.5 (2.6 mm pixels) the edge metrics and SM sometimes
prefer -3 deg, by up to 0.008 (wems, ned) and 0.0005 (sm). Depth (camera y) is determined to a few
mm, with a bias: WEMS and NED put the minimum 2-9 mm towards the source, NCC 2-5 mm, SM 1-3 mm away
from it. The edge and NCC biases come from the model's uniform bone fraction (the radiograph's cortex
is denser than its cancellous bone): with the CT model (``RenderModel.from_volume(ct, kind="ct")``)
the minima move to within -3..+4 mm and every metric prefers the truth over every +-3 mm / +-3 deg
perturbation, at the same render cost.

Units: pixel lengths in :class:`MetricConfig` are pixels of the image passed to
:meth:`FixedImage.from_image` at scale 1 and are multiplied by the scale; the defaults were tuned on
phantom frames of 324 x 332 pixels of 1.28 mm (a 1296 x 1328 detector of 0.32 mm binned by 4). For a
detector read at another pixel size use :meth:`MetricConfig.for_pixel_mm`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import numba
import numpy as np
from scipy import ndimage

from fluo_register.render import SILHOUETTE_MM, Rendering

__all__ = [
    "METRICS",
    "WORST",
    "FixedImage",
    "MetricConfig",
    "cost",
    "cost_all",
    "parse_metric",
]

#: The metrics :func:`cost` knows, in the order :func:`cost_all` reports them.
METRICS = ("wems", "ned", "sm", "ncc", "gc")

#: The worst (largest) value of each cost: a missing, empty or out-of-view rendering gets it.
WORST = {"wems": 1.0, "ned": 1.0, "sm": 1.0, "ncc": 2.0, "gc": 2.0}

#: Pixel size (mm) of the images the defaults were tuned on.
REFERENCE_PIXEL_MM = 1.28

_TAN_22_5 = math.tan(math.pi / 8.0)


@dataclass(frozen=True)
class MetricConfig:
    """Every default of the metrics (ROS parameters and CLI flags fill it).

    Pixel lengths are pixels of the full-resolution image (scale 1); they are multiplied by the scale.

    Attributes
    ----------
    blur_sigma_px : float
        Gaussian blur applied to both images before edge detection, px at scale 1.
    min_sigma_px : float
        Floor of the blur at any scale, px (below ~0.7 px the gradient aliases).
    fixed_high_noise, fixed_low_noise : float
        Canny high and low (hysteresis) thresholds of the fixed frame, multiples of its noise level
        (the median gradient magnitude inside the field of view).
    wems_saturation_noise : float
        Gradient (multiple of the noise level) from which a fixed edge gets the full WEMS strength
        weight.
    min_chain_px : float
        Fixed edge chains shorter than this (px at scale 1) are dropped (noise, beads).
    chain_full_px : float
        Chain length (px at scale 1) from which a fixed edge gets the full WEMS length weight.
    wems_tolerance_px : float
        Gaussian distance tolerance of the WEMS weight map, px at scale 1.
    ned_truncation_px : float
        Distance (px at scale 1) at which NED's edge distance saturates.
    render_low, render_high : float
        Soft ramp of the rendered edge weight, fractions of the rendering's 99th-percentile gradient.
    ncc_highpass_px : float
        Sigma of the Gaussian whose blur is subtracted from both images before NCC, px at scale 1.
    ncc_robust_c : float
        Huber threshold of the reweighted NCC, a multiple of the residual's weighted RMS (module
        docstring, "NCC"); 0: plain NCC. Measured with the 3 mm depth prior and the 3 x 3 x 3 probe grid
        (MoCap-Normal and tracking successes over seeds 5 and 8, 44 frames): 0 gave 22 and 33, 0.5 28 and 36,
        0.7 24 and 38; 1.0 15 and 19 on seed 5 alone (plain: 15 and 19). 0.5 also needed the fewest
        evaluations (536 a frame in the benchmark, 605 plain).
    ncc_robust_iterations : int
        Reweighting passes of the robust NCC (each one weighted fit and one set of weights).
    pad_px : float
        Padding of the rendering's box (px at scale 1) for blur, SM and NCC.
    min_pad_px : int
        Padding floor at any scale, px.
    fov_threshold : float
        Field of view: pixels brighter than this fraction of the frame's 99.5th percentile (outside the
        exposed circle the frame is ~0), holes filled, largest component.
    fov_margin_px : float
        The field of view for edges is eroded by this (px at scale 1) plus 3 blur sigmas, so the
        circle's own outline is never an edge.
    silhouette_mm : float
        Path length (mm) of the soft silhouette's 1 - 1/e level (SM) at scale 1.
    silhouette_scale_exponent : float
        At scale ``s`` the level is ``silhouette_mm * s ** -silhouette_scale_exponent``: the splat's
        1 px tent widens the outline by a fixed fraction of a pixel, i.e. more mm at coarser scales,
        and a too-wide silhouette reads as depth (a 1 px wider femur is ~25 mm closer to the source).
        Measured on realistic phantom frames (1.28 mm pixels) with exact masks, the SM minimum along
        the viewing ray sat at 0, 0, 0, -2.5 mm for 4 mm at scale 1 (+12.5..+15 mm for 2 mm, -5 mm for
        5 mm) and at 0, 0, +2.5, 0 mm for 5 mm at scale 0.5 (+5..+10 mm for 4 mm); 0.32 maps 4 mm at
        scale 1 to 5 mm at 0.5.
    min_edge_weight : float
        A rendering whose explainable edge weight is below this (sum of weights, px) gets the worst WEMS
        and NED.
    smear_min_px : float
        A motion smear (:meth:`FixedImage.from_image`, ``smear_px``) shorter than this (px at scale 1) is not
        applied. Measured on seed 5's walk (docs/registration.md, "motion blur"): smearing every frame gave
        MoCap-Normal 13 of 20, smearing from 2.5 px 15 of 20 (tracking 19 of 20 both).
    smear_mu_per_mm : float
        Attenuation per mm of the rendering's path (1/mm) with which a smear averages what the detector
        integrates, the transmitted intensity ``exp(-mu L)``, instead of the path ``L`` itself: the smeared path
        is ``-ln(mean(exp(-mu L_shifted))) / mu``. A CT model's path is in mm of water-equivalent attenuation,
        so water's ~0.02 /mm at fluoroscopy energies (about 60 keV); 0 averages the path (a linear smear).
    """

    blur_sigma_px: float = 1.5
    min_sigma_px: float = 0.8
    fixed_high_noise: float = 3.0
    fixed_low_noise: float = 1.5
    wems_saturation_noise: float = 6.0
    min_chain_px: float = 6.0
    chain_full_px: float = 30.0
    wems_tolerance_px: float = 1.5
    ned_truncation_px: float = 8.0
    render_low: float = 0.05
    render_high: float = 0.3
    ncc_highpass_px: float = 2.0
    ncc_robust_c: float = 0.5
    ncc_robust_iterations: int = 2
    pad_px: float = 8.0
    min_pad_px: int = 4
    fov_threshold: float = 0.05
    fov_margin_px: float = 2.0
    silhouette_mm: float = SILHOUETTE_MM
    silhouette_scale_exponent: float = 0.32
    min_edge_weight: float = 5.0
    smear_min_px: float = 2.5
    smear_mu_per_mm: float = 0.0

    def __post_init__(self) -> None:
        positive = ("blur_sigma_px", "min_sigma_px", "chain_full_px", "wems_tolerance_px", "ncc_highpass_px",
                    "ned_truncation_px", "silhouette_mm", "min_edge_weight")
        for name in positive:
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"MetricConfig.{name} must be a positive number, got {v!r}")
        for name in ("min_chain_px", "pad_px", "fov_margin_px", "smear_min_px", "smear_mu_per_mm"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"MetricConfig.{name} must be >= 0, got {v!r}")
        if not 0.0 < self.fixed_low_noise <= self.fixed_high_noise:
            raise ValueError(f"MetricConfig needs 0 < fixed_low_noise <= fixed_high_noise, "
                             f"got {self.fixed_low_noise!r}, {self.fixed_high_noise!r}")
        if not self.wems_saturation_noise > 0:
            raise ValueError(f"MetricConfig.wems_saturation_noise must be positive, "
                             f"got {self.wems_saturation_noise!r}")
        if not 0.0 <= self.render_low < self.render_high <= 1.0:
            raise ValueError(f"MetricConfig needs 0 <= render_low < render_high <= 1, "
                             f"got {self.render_low!r}, {self.render_high!r}")
        if not 0.0 < self.fov_threshold < 1.0:
            raise ValueError(f"MetricConfig.fov_threshold must be in (0, 1), got {self.fov_threshold!r}")
        if not (isinstance(self.ncc_robust_c, (int, float)) and math.isfinite(self.ncc_robust_c)
                and self.ncc_robust_c >= 0):
            raise ValueError(f"MetricConfig.ncc_robust_c must be >= 0 (0: plain NCC), got {self.ncc_robust_c!r}")
        if int(self.ncc_robust_iterations) != self.ncc_robust_iterations or self.ncc_robust_iterations < 1:
            raise ValueError(f"MetricConfig.ncc_robust_iterations must be a positive integer, "
                             f"got {self.ncc_robust_iterations!r}")
        if int(self.min_pad_px) != self.min_pad_px or self.min_pad_px < 0:
            raise ValueError(f"MetricConfig.min_pad_px must be a non-negative integer, got {self.min_pad_px!r}")

    @classmethod
    def for_pixel_mm(cls, pixel_mm: float, **overrides) -> MetricConfig:
        """The defaults with every pixel length rescaled to images of ``pixel_mm`` mm pixels at scale 1
        (the same lengths in mm as the defaults have on :data:`REFERENCE_PIXEL_MM` pixels)."""
        if not (pixel_mm > 0 and math.isfinite(pixel_mm)):
            raise ValueError(f"pixel_mm must be a positive number, got {pixel_mm!r}")
        k = REFERENCE_PIXEL_MM / float(pixel_mm)
        base = cls()
        px = ("blur_sigma_px", "min_chain_px", "chain_full_px", "wems_tolerance_px", "ned_truncation_px",
              "ncc_highpass_px",
              "pad_px", "fov_margin_px", "min_edge_weight")
        scaled = {f.name: getattr(base, f.name) * k for f in fields(cls) if f.name in px}
        return replace(base, **(scaled | overrides))


# --------------------------------------------------------------------------------------------------
# image helpers

def _resample(image: np.ndarray, shape: tuple[int, int]) -> tuple[np.ndarray, float]:
    """Resize to ``shape`` with the pixel-centre convention of :meth:`Intrinsics.scaled`
    (``x' = (x + 0.5) s - 0.5``), anti-aliased by a Gaussian of ``(1/s - 1)/2`` px when shrinking.
    Returns the image and the anti-aliasing sigma in output pixels."""
    H, W = image.shape
    h, w = shape
    if (h, w) == (H, W):
        return image, 0.0
    sy, sx = h / H, w / W
    sig_in = (max(0.0, (1.0 / sy - 1.0) / 2.0), max(0.0, (1.0 / sx - 1.0) / 2.0))
    src = ndimage.gaussian_filter(image, sig_in, mode="nearest") if max(sig_in) > 0 else image
    rows = (np.arange(h) + 0.5) / sy - 0.5
    cols = (np.arange(w) + 0.5) / sx - 0.5
    out = ndimage.map_coordinates(src, np.meshgrid(rows, cols, indexing="ij"), order=1, mode="nearest")
    sig_out = math.hypot(sig_in[0] * sy, sig_in[1] * sx) / math.sqrt(2.0)
    return out, sig_out


def _edges(img: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Gradient magnitude and non-maximum suppression along the gradient direction quantised to 4
    directions (Canny 1986), with a parabolic sub-pixel position along the step.

    Parameters
    ----------
    img : ndarray, shape (h, w)
        The blurred image.

    Returns
    -------
    mag : ndarray, shape (h, w)
        Central-difference gradient magnitude (zero on the border).
    keep : ndarray of bool, shape (h, w)
        Local maxima along the gradient (never on the border).
    offset : ndarray, shape (h, w)
        Sub-pixel position of the maximum along the step, in steps, in [-0.5, 0.5]:
        ``0.5 (m- - m+) / (m- - 2 m0 + m+)``.
    step_r, step_c : ndarray of int8, shape (h, w)
        The quantised step (rows, cols) along the gradient.
    """
    img = np.ascontiguousarray(img, dtype=np.float64)
    h, w = img.shape
    mag = np.zeros((h, w))
    keep = np.zeros((h, w), np.bool_)
    off = np.zeros((h, w))
    sr = np.zeros((h, w), np.int8)
    sc = np.zeros((h, w), np.int8)
    if h >= 3 and w >= 3:
        _edges_kernel(img, _TAN_22_5, mag, keep, off, sr, sc)
    return mag, keep, off, sr, sc


@numba.njit(cache=True, nogil=True)
def _edges_kernel(img, tan, mag, keep, off, sr, sc):  # pragma: no cover - compiled
    h, w = img.shape
    for r in range(1, h - 1):
        for c in range(1, w - 1):
            gr = 0.5 * (img[r + 1, c] - img[r - 1, c])
            gc = 0.5 * (img[r, c + 1] - img[r, c - 1])
            mag[r, c] = np.sqrt(gr * gr + gc * gc)
            ar = abs(gr)
            ac = abs(gc)
            if ar <= tan * ac:          # gradient along the columns
                sr[r, c] = 0
                sc[r, c] = 1
            elif ac <= tan * ar:        # gradient along the rows
                sr[r, c] = 1
                sc[r, c] = 0
            else:
                sr[r, c] = 1
                sc[r, c] = 1 if gr * gc > 0 else -1
    for r in range(1, h - 1):
        for c in range(1, w - 1):
            m0 = mag[r, c]
            if m0 <= 0.0:
                continue
            dr = sr[r, c]
            dc = sc[r, c]
            mp = mag[r + dr, c + dc]
            mm = mag[r - dr, c - dc]
            if m0 > mp and m0 >= mm:
                keep[r, c] = True
                den = mm - 2.0 * m0 + mp
                if den < 0.0:
                    o = 0.5 * (mm - mp) / den
                    off[r, c] = min(max(o, -0.5), 0.5)


def _gradient(img: np.ndarray) -> np.ndarray:
    """Central-difference gradient ``(d/drow, d/dcol)`` of ``img`` (h, w), shape (2, h, w); zero on the
    border rows and columns."""
    g = np.zeros((2, *img.shape))
    g[0, 1:-1, :] = 0.5 * (img[2:, :] - img[:-2, :])
    g[1, :, 1:-1] = 0.5 * (img[:, 2:] - img[:, :-2])
    return g


def _bilinear(img: np.ndarray, r: np.ndarray, c: np.ndarray, outside: float) -> np.ndarray:
    """Bilinear samples of ``img`` (H, W) at float positions; ``outside`` beyond the image."""
    H, W = img.shape
    inside = (r >= 0) & (r <= H - 1) & (c >= 0) & (c <= W - 1)
    rr = np.clip(r, 0, H - 1)
    cc = np.clip(c, 0, W - 1)
    r0 = np.minimum(np.floor(rr).astype(np.intp), H - 2) if H > 1 else np.zeros(rr.shape, np.intp)
    c0 = np.minimum(np.floor(cc).astype(np.intp), W - 2) if W > 1 else np.zeros(cc.shape, np.intp)
    a = rr - r0
    b = cc - c0
    r1 = np.minimum(r0 + 1, H - 1)
    c1 = np.minimum(c0 + 1, W - 1)
    v = ((1 - a) * (1 - b) * img[r0, c0] + (1 - a) * b * img[r0, c1]
         + a * (1 - b) * img[r1, c0] + a * b * img[r1, c1])
    return np.where(inside, v, outside)


def _largest_component(mask: np.ndarray) -> np.ndarray:
    lab, n = ndimage.label(mask)
    if n <= 1:
        return mask
    sizes = np.bincount(lab.ravel())
    sizes[0] = 0
    return lab == int(np.argmax(sizes))


# --------------------------------------------------------------------------------------------------
# the fixed image

@dataclass(frozen=True, eq=False)
class FixedImage:
    """One fluoroscopy frame prepared once per pyramid scale for :func:`cost`.

    Build with :meth:`from_image`. Every array has shape ``shape``.

    Attributes
    ----------
    shape : (int, int)
        ``(round(H * scale), round(W * scale))``, the size of ``Intrinsics.scaled(scale)``.
    scale : float
    config : MetricConfig
    sigma_px : float
        Gaussian blur (px at this scale) of the edge detector, ``max(blur_sigma_px * scale,
        min_sigma_px)``; the frame's resampling blur is part of it.
    render_sigma_px : float
        Blur given to the rendering (drawn at this scale directly), so that both images carry the same
        total blur: ``sigma_px``, or the resampling blur where that is larger.
    ncc_image : ndarray, float32
        Negated frame, resampled (bone bright) and high-passed (minus its Gaussian blur of
        ``highpass_px``), for NCC.
    highpass_px : float
        Sigma (px at this scale) of the NCC high-pass.
    fov : ndarray of bool
        Detector field of view (the exposed circle).
    fov_edges : ndarray of bool
        ``fov`` eroded by ``fov_margin_px`` plus 3 sigma: where edges can be trusted.
    edges : ndarray of bool
        Fixed edge pixels (hysteresis, chains of ``min_chain_px`` or more).
    wems_map : ndarray, float32
        Distance-tolerant WEMS weight map ``W_tol`` in [0, 1].
    distance_px : ndarray, float32
        Distance to the nearest fixed edge, px, truncated at ``truncation_px``.
    truncation_px : float
        NED truncation at this scale, px.
    pad_px : int
        Padding of a rendering's box at this scale, px.
    mask : ndarray, float32, or None
        Segmentation mask resampled to this scale, in [0, 1] (soft at its outline); None without mask.
    smear_px : (float, float)
        The bone's motion in the image during the exposure (columns, rows; px at this scale): every rendering
        is averaged over that segment, centred on its pose, before any metric sees it (motion blur of a
        pulsed exposure); ``(0, 0)``: none.
    gradient_image : ndarray, float32, shape (2, h, w)
        Central-difference gradient (rows, columns) of ``ncc_image``, for GC.
    """

    shape: tuple[int, int]
    scale: float
    config: MetricConfig
    sigma_px: float
    render_sigma_px: float
    ncc_image: np.ndarray
    highpass_px: float
    fov: np.ndarray
    fov_edges: np.ndarray
    edges: np.ndarray
    wems_map: np.ndarray
    distance_px: np.ndarray
    truncation_px: float
    pad_px: int
    mask: np.ndarray | None = None
    smear_px: tuple[float, float] = (0.0, 0.0)
    gradient_image: np.ndarray | None = None

    @classmethod
    def from_image(cls, image: np.ndarray, *, scale: float = 1.0, mask: np.ndarray | None = None,
                   config: MetricConfig = MetricConfig(),
                   smear_px: tuple[float, float] | None = None) -> FixedImage:
        """Prepare a frame: resample, blur, edges, chains, WEMS weights, distance map, field of view.

        Parameters
        ----------
        image : ndarray, shape (H, W)
            Fluoroscopy frame (uint16 or float), MONOCHROME2: air brightest, bone darker than soft tissue;
            ~0 outside the detector's circular field of view.
        scale : float
            Pyramid scale; the prepared image has shape ``(round(H * scale), round(W * scale))``, the
            size of ``Intrinsics.scaled(scale)``, with the same pixel-centre convention.
        mask : ndarray, shape (H, W), optional
            Femur segmentation (``/segment/mask``: bool, or uint8 with the femur > 0); needed by SM.
        config : MetricConfig
        smear_px : (float, float), optional
            The bone's image motion during the exposure (columns, rows; px at scale 1), e.g.
            :func:`fluo_register.optimise.exposure_smear_px`; not applied when shorter than
            ``config.smear_min_px``.

        Returns
        -------
        FixedImage

        Raises
        ------
        ValueError
            An image that is not 2-D or has no field of view, a mask of another shape, a scale that is
            not positive, or a smear that is not two finite numbers.

        Notes
        -----
        Edges: Gaussian blur ``sigma = max(blur_sigma_px * scale, min_sigma_px)`` (total, resampling
        blur included), central-difference gradient, 4-direction non-maximum suppression, hysteresis
        from ``fixed_high_noise`` down to ``fixed_low_noise`` times the noise level (median gradient in
        the field of view), 8-connected chains shorter than ``min_chain_px`` dropped (module docstring;
        Canny 1986; Tsai et al. 2010 for the chain weights). Outside the field of view the frame is
        replaced by its nearest value inside, so the circle's outline makes no edge and no high-pass
        ring. Takes ~50 ms for a 324 x 332 frame at scale 1 (2-core development machine).
        """
        img = np.asarray(image)
        if img.ndim != 2 or min(img.shape) < 4:
            raise ValueError(f"FixedImage needs a 2-D frame of at least 4 x 4 pixels, got shape {img.shape}")
        if not (isinstance(scale, (int, float)) and math.isfinite(scale) and scale > 0):
            raise ValueError(f"scale must be a positive number, got {scale!r}")
        H, W = img.shape
        shape = (max(round(H * scale), 1), max(round(W * scale), 1))
        cfg = config
        smear = (0.0, 0.0)
        if smear_px is not None:
            sm = np.asarray(smear_px, float)
            if sm.shape != (2,) or not np.all(np.isfinite(sm)):
                raise ValueError(f"smear_px must be two finite numbers (columns, rows; px), got {smear_px!r}")
            length = math.hypot(*sm)
            if length > 0 and length >= cfg.smear_min_px:
                smear = (float(sm[0] * scale), float(sm[1] * scale))
        img = np.nan_to_num(img.astype(np.float64), nan=0.0, posinf=0.0, neginf=0.0)
        small, sig_aa = _resample(img, shape)

        # field of view: the exposed circle (outside it the detector reads ~0)
        hi_level = float(np.percentile(small, 99.5))
        fov = small > cfg.fov_threshold * hi_level if hi_level > 0 else np.ones(shape, bool)
        fov = _largest_component(ndimage.binary_fill_holes(fov))
        if not fov.any():
            raise ValueError("FixedImage: the frame has no field of view (every pixel ~0)")

        sigma = max(cfg.blur_sigma_px * scale, cfg.min_sigma_px)
        extra = math.sqrt(max(sigma**2 - sig_aa**2, 0.0))
        # the rendering is drawn at this scale directly: it gets the fixed frame's total blur
        render_sigma = max(sigma, sig_aa)
        # outside the circle take the circle's edge values, so its outline is no edge of the blur
        filled = small
        if not fov.all():
            idx = ndimage.distance_transform_edt(~fov, return_distances=False, return_indices=True)
            filled = small[tuple(idx)]
        blurred = ndimage.gaussian_filter(filled, extra, mode="nearest", truncate=3.0) if extra > 0 else filled
        erode = math.ceil(cfg.fov_margin_px * scale + 3.0 * sigma)
        fov_edges = ndimage.binary_erosion(fov, iterations=erode) if erode > 0 else fov.copy()

        mag, keep, _, _, _ = _edges(blurred)
        cand = keep & fov_edges
        edges = np.zeros(shape, bool)
        wems = np.zeros(shape, np.float64)
        noise = float(np.median(mag[fov_edges])) if fov_edges.any() else 0.0
        if cand.any() and noise > 0:
            g_hi = cfg.fixed_high_noise * noise
            g_sat = cfg.wems_saturation_noise * noise
            weak = cand & (mag >= cfg.fixed_low_noise * noise)
            lab, n = ndimage.label(weak, structure=np.ones((3, 3), bool))
            if n:
                strong = np.zeros(n + 1, bool)
                strong[np.unique(lab[cand & (mag >= g_hi)])] = True
                length = np.bincount(lab.ravel(), minlength=n + 1).astype(np.float64)
                ok = strong & (length >= cfg.min_chain_px * scale)
                ok[0] = False
                edges = ok[lab]
                w_len = np.minimum(length / max(cfg.chain_full_px * scale, 1.0), 1.0)
                wems = np.where(edges, np.minimum(mag / g_sat, 1.0) * w_len[lab], 0.0)

        tol = max(cfg.wems_tolerance_px * scale, 0.5)
        rad = math.ceil(3.0 * tol)
        yy, xx = np.mgrid[-rad:rad + 1, -rad:rad + 1]
        fall = np.exp(-(yy**2 + xx**2) / (2.0 * tol**2))
        # max_q W(q) exp(-|x-q|^2/2tol^2) as a grey dilation in the log domain
        logw = np.log(np.maximum(wems, 1e-12))
        wems_tol = np.exp(ndimage.grey_dilation(logw, structure=np.log(fall), mode="constant", cval=-30.0))
        wems_tol = np.where(wems_tol < 1e-6, 0.0, np.minimum(wems_tol, 1.0))

        trunc = max(cfg.ned_truncation_px * scale, 2.0)
        if edges.any():
            dist = ndimage.distance_transform_edt(~edges)
        else:
            dist = np.full(shape, trunc)
        dist = np.minimum(dist, trunc)

        m = None
        if mask is not None:
            mk = np.asarray(mask)
            if mk.shape != (H, W):
                raise ValueError(f"mask shape {mk.shape} differs from the image's {(H, W)}")
            m, _ = _resample((mk > 0).astype(np.float64), shape)
            m = np.clip(m, 0.0, 1.0).astype(np.float32)
        hp = max(cfg.ncc_highpass_px * scale, 0.5)
        ncc_img = -(filled - ndimage.gaussian_filter(filled, hp, mode="nearest", truncate=3.0))
        pad = max(math.ceil(cfg.pad_px * scale), int(cfg.min_pad_px), math.ceil(3.0 * max(sigma, hp)) + 2)
        return cls(shape=shape, scale=float(scale), config=cfg, sigma_px=sigma, render_sigma_px=render_sigma,
                   ncc_image=ncc_img.astype(np.float32), highpass_px=hp, fov=fov, fov_edges=fov_edges, edges=edges,
                   wems_map=wems_tol.astype(np.float32), distance_px=dist.astype(np.float32),
                   truncation_px=float(trunc), pad_px=pad, mask=m, smear_px=smear,
                   gradient_image=_gradient(ncc_img).astype(np.float32))

    @property
    def has_mask(self) -> bool:
        return self.mask is not None


# --------------------------------------------------------------------------------------------------
# the rendering, prepared once per evaluation

@dataclass(frozen=True)
class _Prepared:
    """A rendering on its padded box: path, explainable pixels, rendered edge points."""

    rows: slice
    cols: slice
    path: np.ndarray          # (h', w') path mm, zero in the padding
    explainable: np.ndarray   # (h', w') bool, replicated into the padding
    edge_r: np.ndarray        # (n,) sub-pixel rows of the rendered edges, full-image coordinates
    edge_c: np.ndarray        # (n,)
    edge_w: np.ndarray        # (n,) soft weights in [0, 1]
    edge_in_fov: np.ndarray   # (n,) bool


def _smear(path: np.ndarray, smear_px: tuple[float, float], mu_per_mm: float = 0.0) -> np.ndarray:
    """``path`` (h, w) averaged over shifts along ``smear_px = (d_col, d_row)``, centred: the mean of ``n``
    copies shifted by ``s d`` for ``s`` evenly in [-1/2, 1/2], ``n = max(3, ceil(|d|) + 1)`` (bilinear
    shifts, zero outside), so a point becomes a line of the smear's length and its sum is kept away from
    the border. With ``mu_per_mm > 0`` the copies' transmitted intensities ``exp(-mu L)`` are averaged, as
    the detector integrates them over the exposure, and the result is that mean's path
    (:attr:`MetricConfig.smear_mu_per_mm`)."""
    du, dv = smear_px
    n = max(3, math.ceil(math.hypot(du, dv)) + 1)
    out = np.zeros_like(path)
    for s in np.linspace(-0.5, 0.5, n):
        shifted = ndimage.shift(path, (s * dv, s * du), order=1, mode="constant", cval=0.0)
        out += shifted if mu_per_mm <= 0 else np.exp(-mu_per_mm * shifted)
    return out / n if mu_per_mm <= 0 else -np.log(out / n) / mu_per_mm


def _check(rendering: Rendering | None, fixed: FixedImage, explainable: np.ndarray | None) -> None:
    if not isinstance(fixed, FixedImage):
        raise TypeError(f"fixed must be a FixedImage, got {type(fixed).__name__}")
    if rendering is None:
        return
    if tuple(rendering.shape) != tuple(fixed.shape):
        raise ValueError(f"rendering is of a {tuple(rendering.shape)} image but the fixed image is "
                         f"{tuple(fixed.shape)} (render with Intrinsics.scaled({fixed.scale}))")
    if explainable is not None and np.shape(explainable) != rendering.path_mm.shape:
        raise ValueError(f"explainable has shape {np.shape(explainable)}, the rendering's box "
                         f"{rendering.path_mm.shape}")


def _prepare(rendering: Rendering | None, fixed: FixedImage, explainable: np.ndarray | None,
             *, edges: bool) -> _Prepared | None:
    """Pad, blur and edge-detect the rendering; None when there is nothing to compare."""
    if rendering is None:
        return None
    path = np.asarray(rendering.path_mm, dtype=np.float64)
    if path.size == 0 or not np.all(np.isfinite(path)) or not np.any(path > 0):
        return None
    expl = np.ones(path.shape, bool) if explainable is None else np.asarray(explainable, dtype=bool)
    if not expl.any():
        return None
    H, W = fixed.shape
    h, w = path.shape
    r0, c0 = int(rendering.row0), int(rendering.col0)
    if r0 >= H or c0 >= W or r0 + h <= 0 or c0 + w <= 0:
        return None
    p = fixed.pad_px
    R0, R1 = max(r0 - p, 0), min(r0 + h + p, H)
    C0, C1 = max(c0 - p, 0), min(c0 + w + p, W)
    # the box itself may poke out of the image only if a caller built it so; crop to the image
    br0, bc0 = max(r0, 0), max(c0, 0)
    br1, bc1 = min(r0 + h, H), min(c0 + w, W)
    P = np.zeros((R1 - R0, C1 - C0))
    P[br0 - R0:br1 - R0, bc0 - C0:bc1 - C0] = path[br0 - r0:br1 - r0, bc0 - c0:bc1 - c0]
    E = np.pad(expl[br0 - r0:br1 - r0, bc0 - c0:bc1 - c0],
               ((br0 - R0, R1 - br1), (bc0 - C0, C1 - bc1)), mode="edge")
    if fixed.smear_px != (0.0, 0.0):
        P = _smear(P, fixed.smear_px, fixed.config.smear_mu_per_mm)
    rows, cols = slice(R0, R1), slice(C0, C1)
    empty = np.zeros(0)
    if not edges:
        return _Prepared(rows, cols, P, E, empty, empty, empty, np.zeros(0, bool))
    cfg = fixed.config
    G = ndimage.gaussian_filter(P, fixed.render_sigma_px, mode="nearest", truncate=3.0)
    mag, keep, off, sr, sc = _edges(G)
    g_ref = float(np.percentile(mag[E], 99.0))
    if not g_ref > 0:
        return _Prepared(rows, cols, P, E, empty, empty, empty, np.zeros(0, bool))
    sel = keep & E
    sel &= mag > cfg.render_low * g_ref
    rr, cc = np.nonzero(sel)
    wt = np.clip((mag[rr, cc] / g_ref - cfg.render_low) / (cfg.render_high - cfg.render_low), 0.0, 1.0)
    o = off[rr, cc]
    er = R0 + rr + o * sr[rr, cc]
    ec = C0 + cc + o * sc[rr, cc]
    in_fov = fixed.fov_edges[R0 + rr, C0 + cc]
    return _Prepared(rows, cols, P, E, er, ec, wt, in_fov)


def _wems(prep: _Prepared | None, fixed: FixedImage) -> float:
    if prep is None:
        return WORST["wems"]
    wsum = float(prep.edge_w.sum())
    if wsum < fixed.config.min_edge_weight * min(fixed.scale, 1.0):
        return WORST["wems"]
    m = prep.edge_in_fov
    v = _bilinear(fixed.wems_map, prep.edge_r[m], prep.edge_c[m], 0.0)
    return float(1.0 - float(np.sum(prep.edge_w[m] * v)) / wsum)


def _ned(prep: _Prepared | None, fixed: FixedImage) -> float:
    if prep is None:
        return WORST["ned"]
    wsum = float(prep.edge_w.sum())
    if wsum < fixed.config.min_edge_weight * min(fixed.scale, 1.0):
        return WORST["ned"]
    t = fixed.truncation_px
    d = np.full(prep.edge_w.shape, t)
    m = prep.edge_in_fov
    d[m] = _bilinear(fixed.distance_px, prep.edge_r[m], prep.edge_c[m], t)
    return float(np.sum(prep.edge_w * np.minimum(d, t)) / (t * wsum))


def _require_mask(fixed: FixedImage) -> None:
    if fixed.mask is None:
        raise ValueError("metric 'sm' needs the segmentation mask (/segment/mask), and this FixedImage has "
                         "none: build it with FixedImage.from_image(image, mask=...)")


def _sm(prep: _Prepared | None, fixed: FixedImage) -> float:
    _require_mask(fixed)
    if prep is None:
        return WORST["sm"]
    level = fixed.config.silhouette_mm * fixed.scale ** -fixed.config.silhouette_scale_exponent
    s = -np.expm1(-prep.path / level)
    m = fixed.mask[prep.rows, prep.cols]
    e = prep.explainable
    den = float(s[e].sum() + m[e].sum())
    if not den > 0:
        return WORST["sm"]
    return float(1.0 - 2.0 * float((s * m)[e].sum()) / den)


@numba.njit(cache=True, nogil=True, fastmath=True)
def _weighted_sums(a, b, ma, mb, k, lim, fitted):  # pragma: no cover - compiled
    """``(sum w, sum w a, sum w b, sum w a a, sum w a b, sum w b b)`` with the Huber weights
    ``w = min(1, lim / |(b - mb) - k (a - ma)|)`` of a fit, or ``w = 1`` before the first (``fitted``
    False). Branch-free, so that the compiler vectorises the sums (``fastmath``: the inputs are finite):
    ~30x faster than a loop with the weight's branch."""
    sw = swa = swb = swaa = swab = swbb = 0.0
    n = a.size
    if fitted:
        for i in range(n):
            x = a[i]
            y = b[i]
            r = abs((y - mb) - k * (x - ma))
            wi = min(1.0, lim / max(r, 1e-300))
            sw += wi
            swa += wi * x
            swb += wi * y
            swaa += wi * x * x
            swab += wi * x * y
            swbb += wi * y * y
    else:
        for i in range(n):
            x = a[i]
            y = b[i]
            sw += 1.0
            swa += x
            swb += y
            swaa += x * x
            swab += x * y
            swbb += y * y
    return sw, swa, swb, swaa, swab, swbb


@numba.njit(cache=True, nogil=True)
def _robust_moments(a, b, c, iterations):  # pragma: no cover - compiled
    """Weighted central moments ``(S_aa, S_ab, S_bb)`` of ``a``, ``b`` (n,) after ``iterations`` Huber
    reweightings of the residual ``r = b - (S_ab / S_aa) a`` at ``c`` times its weighted RMS (``c`` 0:
    unweighted, plain NCC's moments). One pass over the data per fit (:func:`_weighted_sums`): each pass
    weighs every pixel by the previous fit and sums its raw moments (the high-passed inputs have means near
    0, so the central moments lose nothing to cancellation)."""
    ma = mb = k = lim = 0.0
    fitted = False
    saa = sab = sbb = 0.0
    for it in range(iterations + 1):
        sw, swa, swb, swaa, swab, swbb = _weighted_sums(a, b, ma, mb, k, lim, fitted)
        ma = swa / sw
        mb = swb / sw
        saa = swaa - sw * ma * ma
        sab = swab - sw * ma * mb
        sbb = swbb - sw * mb * mb
        if it == iterations or c <= 0.0 or not saa > 0.0:
            break
        var = (sbb - sab * sab / saa) / sw  # the weighted mean square of the residual
        if not var > 0.0:
            break
        k = sab / saa
        lim = c * np.sqrt(var)
        fitted = True
    return saa, sab, sbb


def _ncc(prep: _Prepared | None, fixed: FixedImage) -> float:
    if prep is None:
        return WORST["ncc"]
    e = prep.explainable
    valid = e & fixed.fov_edges[prep.rows, prep.cols]
    total = float(prep.path[e].sum())
    if valid.sum() < 4 or not total > 0:
        return WORST["ncc"]
    hp = prep.path - ndimage.gaussian_filter(prep.path, fixed.highpass_px, mode="nearest", truncate=3.0)
    a = hp[valid]
    b = fixed.ncc_image[prep.rows, prep.cols][valid].astype(np.float64)
    return _correlation_cost(a, b, fixed, float(prep.path[valid].sum()) / total, "ncc")


def _correlation_cost(a: np.ndarray, b: np.ndarray, fixed: FixedImage, f_fov: float, metric: str) -> float:
    """``1 - min(r, r f_fov)`` of the robust correlation ``r`` of ``a`` and ``b`` (n,) (NCC and GC): bone
    outside the field of view (``f_fov``: the fraction of the rendered path inside it) explains nothing, so
    it scales a positive correlation down and never lifts a negative one; the metric's worst value when
    either side is constant."""
    cfg = fixed.config
    saa, sab, sbb = _robust_moments(a, b, float(cfg.ncc_robust_c), int(cfg.ncc_robust_iterations))
    den = math.sqrt(saa * sbb)
    if not den > 0:
        return WORST[metric]
    r = sab / den
    return float(1.0 - min(r, r * f_fov))


@numba.njit(cache=True, nogil=True)
def _gradient_pairs(hp, fg, valid):  # pragma: no cover - compiled
    """The central-difference gradient components of ``hp`` (h, w) and the fixed ones ``fg`` (2, h, w) at
    the ``valid`` pixels (never on the border), stacked: ``(a, b)``, each (2 n,)."""
    h, w = hp.shape
    n = 0
    for r in range(1, h - 1):
        for c in range(1, w - 1):
            if valid[r, c]:
                n += 1
    a = np.empty(2 * n)
    b = np.empty(2 * n)
    k = 0
    for r in range(1, h - 1):
        for c in range(1, w - 1):
            if valid[r, c]:
                a[k] = 0.5 * (hp[r + 1, c] - hp[r - 1, c])
                b[k] = fg[0, r, c]
                a[n + k] = 0.5 * (hp[r, c + 1] - hp[r, c - 1])
                b[n + k] = fg[1, r, c]
                k += 1
    return a, b


def _gc(prep: _Prepared | None, fixed: FixedImage) -> float:
    if prep is None:
        return WORST["gc"]
    e = prep.explainable
    valid = e & fixed.fov_edges[prep.rows, prep.cols]
    valid[0, :] = valid[-1, :] = False  # the box's own border has no central difference
    valid[:, 0] = valid[:, -1] = False
    total = float(prep.path[e].sum())
    if valid.sum() < 4 or not total > 0:
        return WORST["gc"]
    hp = prep.path - ndimage.gaussian_filter(prep.path, fixed.highpass_px, mode="nearest", truncate=3.0)
    fg = fixed.gradient_image[:, prep.rows, prep.cols]
    a, b = _gradient_pairs(hp, fg, valid)
    return _correlation_cost(a, b, fixed, float(prep.path[valid].sum()) / total, "gc")


_EDGE_METRICS = {"wems": _wems, "ned": _ned}
_AREA_METRICS = {"sm": _sm, "ncc": _ncc, "gc": _gc}


def cost(metric: str, rendering: Rendering | None, fixed: FixedImage, *,
         explainable: np.ndarray | None = None) -> float:
    """Cost of a rendering against a prepared frame; lower is better, always finite.

    Parameters
    ----------
    metric : {"wems", "ned", "sm", "ncc", "gc"} or a sum such as "sm+ned"
    rendering : Rendering or None
        :func:`fluo_register.render.render` at the fixed image's scale (``Intrinsics.scaled(fixed.scale)``);
        None (behind the source, outside the image) gets the metric's worst value (:data:`WORST`).
    fixed : FixedImage
    explainable : ndarray of bool, shape ``rendering.path_mm.shape``, optional
        :func:`fluo_register.render.explainable_mask` of the rendering's box; default all True.

    Returns
    -------
    float
        ``1 - WEMS``, ``NED``, ``1 - SM`` in [0, 1]; ``1 - NCC f_fov`` and ``1 - GC f_fov`` in [0, 2]
        (module docstring). An empty rendering, one without explainable pixels or edges, or one outside the
        field of view gets the worst value.

    Raises
    ------
    ValueError
        Unknown metric (the message lists :data:`METRICS`); ``sm`` without a mask; a rendering of another
        image size, or an explainable mask of another shape than the box.

    Notes
    -----
    Only the rendering's padded box is processed: a blur, the compiled gradient and non-maximum
    suppression, and bilinear samples of the fixed maps at the rendered edges. Measured on the 2-core
    development machine, phantom frame (box 100 x 56 px at scale 0.5, 194 x 107 at scale 1): wems and
    ned 0.9 / 1.8 ms, sm 0.3 / 0.6 ms, ncc 0.5 / 1.1 ms, :func:`cost_all` 1.5 / 3.4 ms, against
    15-18 ms for the render itself.
    """
    parts = parse_metric(metric)
    _check(rendering, fixed, explainable)
    if "sm" in parts:
        _require_mask(fixed)
    prep = _prepare(rendering, fixed, explainable, edges=any(p in _EDGE_METRICS for p in parts))
    return float(sum((_EDGE_METRICS.get(p) or _AREA_METRICS[p])(prep, fixed) for p in parts))


def parse_metric(metric: str) -> tuple[str, ...]:
    """The metrics of a metric name: one of :data:`METRICS`, or a sum such as ``"sm+ned"`` (the costs
    added: the silhouette's overlap and the edges' distances are complementary: SM has a shallow valley
    along depth and the long-axis rotation that edges see, edges a depth bias that SM does not have).

    Raises
    ------
    ValueError
        An unknown part (the message lists :data:`METRICS`) or a repeated one.
    """
    parts = tuple(metric.split("+")) if isinstance(metric, str) else ()
    bad = [p for p in parts if p not in METRICS]
    if not parts or bad or len(set(parts)) != len(parts):
        raise ValueError(f"unknown metric {metric!r}; choose one of {', '.join(METRICS)} or a sum of "
                         "different ones such as sm+ned")
    return parts


def cost_all(rendering: Rendering | None, fixed: FixedImage, *,
             explainable: np.ndarray | None = None) -> dict[str, float]:
    """Every metric whose inputs exist (``sm`` only with a mask), the rendering prepared once.

    Parameters
    ----------
    rendering : Rendering or None
    fixed : FixedImage
    explainable : ndarray of bool, shape ``rendering.path_mm.shape``, optional

    Returns
    -------
    dict of str to float
        Metric name (in :data:`METRICS` order) to its cost, as :func:`cost` gives it.
    """
    _check(rendering, fixed, explainable)
    prep = _prepare(rendering, fixed, explainable, edges=True)
    out = {}
    for name in METRICS:
        if name == "sm" and fixed.mask is None:
            continue
        fn = _EDGE_METRICS.get(name) or _AREA_METRICS[name]
        out[name] = fn(prep, fixed)
    return out
