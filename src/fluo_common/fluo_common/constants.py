"""Numbers the project uses in more than one place, each defined once.

A number that two modules write out independently is a disagreement waiting to happen (STYLE.md, "say a
thing once"); these are the ones the stages, the phantom and the readers share.
"""

from __future__ import annotations

__all__ = ["BEAD_DIAMETER_MM", "MAD_TO_SIGMA", "MM_PER_M", "NS_PER_MS", "NS_PER_S", "NS_PER_US"]

#: Nanoseconds per second: the cores keep time as integer nanoseconds (MoCap clock, DESIGN.md, Time).
NS_PER_S = 1_000_000_000
#: Nanoseconds per millisecond.
NS_PER_MS = 1_000_000
#: Nanoseconds per microsecond.
NS_PER_US = 1_000
#: Millimetres per metre: the cores work in mm, ROS messages carry metres (REP 103).
MM_PER_M = 1000.0

#: Scale from the median absolute deviation to the standard deviation of normally distributed noise,
#: ``sigma = MAD_TO_SIGMA * median(|x - median(x)|)`` (1 / Phi^-1(3/4) = 1.4826): the robust noise
#: estimate of the pulse detector, the disc detector and the sync's clock fit.
MAD_TO_SIGMA = 1.4826

#: Diameter of the radio-opaque beads inside the markers (calibration box, pendulum and skin markers), in
#: mm. The thesis gives no size; 7 mm is the project's default: the disc detectors derive their expected
#: disc radius from it and the phantom renders its beads with it (radius ``BEAD_DIAMETER_MM / 2``).
BEAD_DIAMETER_MM = 7.0
