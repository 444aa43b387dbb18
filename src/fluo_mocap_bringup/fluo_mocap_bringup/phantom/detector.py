"""Image-intensifier detector effects: the circular field and the automatic exposure (ABC) loop.

Measured on real frames
-----------------------
Six Autoscoper frames from image-intensifier systems (1760 x 1760 px, uint8, undistorted):
``knee/L_Hop_Cam1_001_UND.{0138,0180,0260}.tif`` and ``wrist/xr_rad_uln_cam01_UND.{0002,0099,0158}.tif``.
The edge was located on 320-1135 radial profiles per frame (those where the field is bright at the
rim and a surround is visible; the exact-zero pixels are the undistortion's blank margin, not
signal), its 50 % points fitted with a circle (residual SD 1.2-1.5 px). Grey levels are taken as
proportional to intensity (the linear video signal of an intensifier camera).

* Field circle: radius 874-879 px = **0.994-0.999** of the half image side (knee 0.998-0.999, wrist
  0.994); centre offset from the image centre ``x -0.009 .. -0.018 W``, ``y -0.006 .. -0.007 H``.
* Edge: 10-90 % width **8-11 px** = **0.009-0.013** of the radius (knee 7.9-8.2 px, wrist 10.6-11.3 px).
* Surround (a ring just outside the edge): grey **10-18** (noise SD 1.2-1.4) against 140-217 just
  inside the edge (ratio 0.08-0.11) and ~240 for unsaturated air at the centre (wrist 0002):
  **0.044** of the centre air level there; 0.05-0.08 for the frames whose centre air is saturated,
  estimated through the rim roll-off below. Where tissue lies at the rim the surround is darker
  (5-7 grey), so it scales with the transmitted signal (glare), as this multiplicative model has it.
* Vignetting in the air sectors of wrist 0002 (the only frame whose central air is not saturated):
  flat within +-3 % out to 0.8 R (no quadratic falloff is seen), then a roll-off concentrated at
  the rim: gain relative to the mid field **0.94-1.03 at 0.90 R**, **0.84-0.97 at 0.95 R**,
  0.67-0.93 at 0.97 R, 0.38-0.85 at 0.99 R. Fit ``1 - B exp((rho - 1) / w)``: ``B = 0.49``,
  ``w = 0.033`` (gives 0.98 / 0.89 / 0.80 / 0.64 at 0.90 / 0.95 / 0.97 / 0.99 R). The knee frames
  are saturated (255) in air up to 0.97-0.99 R, consistent with this (their centre air is > 1.5x
  the clipping level).

Model
-----
:class:`IntensifierField` gives a gain image ``g(u, v)`` that multiplies the detected intensity
(primary and scatter): ``g = m(r) v(rho) + (1 - m(r)) s`` with the soft field mask
``m = erfc((r - R) / (sqrt(2) sigma)) / 2`` (``sigma`` from the 10-90 % width), the vignetting
``v(rho) = (1 - q rho^2) (1 - B exp((min(rho, 1) - 1) / w))`` and the surround transmission ``s``.

:class:`AutoExposure` is the fluoroscope's automatic brightness control: a first-order loop that
steers the mean transmitted intensity in the central measuring field towards a target by changing
the tube output, plus a small frame-to-frame flicker of the tube output.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.special import erfc

__all__ = ["AutoExposure", "IntensifierField"]

#: 10-90 % width of a Gaussian-blurred step in units of its sigma (2 * 1.2816).
_W1090_PER_SIGMA = 2.5631


@dataclass(frozen=True)
class IntensifierField:
    """Circular field of an image intensifier with its soft edge, dark surround and vignetting.

    Attributes
    ----------
    radius_frac : float
        Field radius as a fraction of half the smaller image side, ``R = radius_frac min(H, W) / 2``
        (measured 0.994-0.999).
    offset_frac : tuple of float
        Field centre offset from the image centre ``((W - 1) / 2, (H - 1) / 2)`` as fractions of
        ``(W, H)`` (measured x -0.009..-0.018, y -0.006..-0.007).
    edge_width_frac : float
        10-90 % width of the field edge as a fraction of ``R`` (measured 0.009-0.013).
    surround : float
        Transmission outside the field relative to the field centre (measured 0.044-0.08); a small
        signal, so the surround still carries quantum noise.
    rolloff_depth : float
        ``B``: relative gain lost at the rim, ``v(1) = (1 - q)(1 - B)`` (fit 0.49).
    rolloff_width : float
        ``w``: e-folding width of the rim roll-off as a fraction of ``R`` (fit 0.033).
    vignetting : float
        ``q``: quadratic falloff ``1 - q rho^2`` across the field (measured 0: flat within 3 % to 0.8 R).
    """

    radius_frac: float = 0.996
    offset_frac: tuple[float, float] = (-0.013, -0.006)
    edge_width_frac: float = 0.011
    surround: float = 0.05
    rolloff_depth: float = 0.49
    rolloff_width: float = 0.033
    vignetting: float = 0.0

    def __post_init__(self) -> None:
        if not self.radius_frac > 0:
            raise ValueError(f"radius_frac must be > 0, got {self.radius_frac!r}")
        if not 0 <= self.surround < 1:
            raise ValueError(f"surround must be in [0, 1), got {self.surround!r}")
        if not (0 <= self.rolloff_depth < 1 and self.rolloff_width > 0 and 0 <= self.vignetting < 1):
            raise ValueError("need 0 <= rolloff_depth < 1, rolloff_width > 0, 0 <= vignetting < 1")
        if not self.edge_width_frac >= 0:
            raise ValueError(f"edge_width_frac must be >= 0, got {self.edge_width_frac!r}")
        object.__setattr__(self, "offset_frac", (float(self.offset_frac[0]), float(self.offset_frac[1])))

    def center_px(self, height: int, width: int) -> tuple[float, float]:
        """Field centre ``(col, row)`` in pixels of an image ``height x width``."""
        return ((width - 1) / 2 + self.offset_frac[0] * width, (height - 1) / 2 + self.offset_frac[1] * height)

    def radius_px(self, height: int, width: int) -> float:
        """Field radius ``R`` in pixels."""
        return self.radius_frac * min(height, width) / 2

    def _radius_map(self, height: int, width: int) -> np.ndarray:
        cx, cy = self.center_px(height, width)
        yy, xx = np.mgrid[0:height, 0:width].astype(np.float64)
        return np.hypot(xx - cx, yy - cy)

    def vignetting_profile(self, rho: np.ndarray) -> np.ndarray:
        """Gain ``v(rho)`` inside the field (1 at the centre) at relative radius ``rho = r / R``."""
        p = np.minimum(np.asarray(rho, float), 1.0)
        return (1.0 - self.vignetting * p * p) * (1.0 - self.rolloff_depth * np.exp((p - 1.0) / self.rolloff_width))

    def gain(self, height: int, width: int) -> np.ndarray:
        """Gain image multiplying the detected intensity.

        Returns
        -------
        ndarray (height, width) float32
            About 1 at the field centre, ``v(rho)`` inside, ``surround`` outside, a blurred step at
            the edge.
        """
        r = self._radius_map(height, width)
        R = self.radius_px(height, width)
        sigma = self.edge_width_frac * R / _W1090_PER_SIGMA
        if sigma > 1e-9:
            m = 0.5 * erfc((r - R) / (np.sqrt(2.0) * sigma))
        else:
            m = (r <= R).astype(float)
        g = m * self.vignetting_profile(r / R) + (1.0 - m) * self.surround
        return g.astype(np.float32)

    def inside(self, height: int, width: int) -> np.ndarray:
        """Boolean mask (height, width) of the pixels inside the field circle (``r <= R``)."""
        return self._radius_map(height, width) <= self.radius_px(height, width)


@dataclass
class AutoExposure:
    """Automatic brightness control: the tube output (photon factor) frame by frame, one per session.

    Attributes
    ----------
    target : float or None
        Wanted mean transmission ``mean(exp(-mu))`` in the measuring field; ``None``: the first frame
        sets it (that frame then gets gain 1 before flicker).
    time_constant_frames : float
        First-order lag ``tau`` of the loop (frames): each frame closes ``1 - exp(-1 / tau)`` of the
        (logarithmic) gap to the wanted gain.
    flicker : float
        Relative SD of the frame-to-frame tube output flicker (not fed back into the loop state).
    gain_min, gain_max : float
        Range of the tube output relative to the reference (gain 1).
    central_frac : float
        Radius of the central measuring disc as a fraction of half the smaller image side.
    gain : float
        Loop state (starts at 1).
    """

    target: float | None = None
    time_constant_frames: float = 3.0
    flicker: float = 0.015
    gain_min: float = 0.5
    gain_max: float = 2.0
    central_frac: float = 0.5
    gain: float = field(default=1.0)

    def __post_init__(self) -> None:
        if not 0 < self.gain_min <= 1.0 <= self.gain_max:
            raise ValueError("need 0 < gain_min <= 1 <= gain_max")
        if not self.time_constant_frames > 0:
            raise ValueError("time_constant_frames must be > 0")

    def measure(self, mu_integral: np.ndarray) -> float:
        """Mean transmission ``exp(-mu)`` over the central measuring disc of ``mu_integral`` (H, W)."""
        mu = np.asarray(mu_integral, np.float32)
        H, W = mu.shape
        yy, xx = np.mgrid[0:H, 0:W]
        rad = self.central_frac * min(H, W) / 2
        disc = (xx - (W - 1) / 2) ** 2 + (yy - (H - 1) / 2) ** 2 <= max(rad, 1.0) ** 2
        return float(np.mean(np.exp(-mu[disc].astype(np.float64))))

    def next_gain(self, mu_integral: np.ndarray, rng: np.random.Generator) -> float:
        """Tube output factor for the frame whose attenuation line integral is ``mu_integral``.

        Parameters
        ----------
        mu_integral : ndarray (H, W)
            Attenuation line integral of this frame (what the loop measures, as the real ABC sees the
            previous frames of a slowly moving scene).
        rng : numpy.random.Generator
            Draws the flicker (one normal deviate per call).

        Returns
        -------
        float
            Exposure gain in ``[gain_min, gain_max]`` (pass to ``detector_image(exposure_gain=...)``).
        """
        m = max(self.measure(mu_integral), 1e-12)
        if self.target is None:
            self.target = m * self.gain
        wanted = float(np.clip(self.target / m, self.gain_min, self.gain_max))
        a = 1.0 - np.exp(-1.0 / self.time_constant_frames)
        self.gain = float(np.clip(self.gain * (wanted / self.gain) ** a, self.gain_min, self.gain_max))
        out = self.gain * (1.0 + self.flicker * float(rng.standard_normal()))
        return float(np.clip(out, self.gain_min, self.gain_max))

    def reset(self) -> None:
        """Back to gain 1 (the target stays)."""
        self.gain = 1.0
