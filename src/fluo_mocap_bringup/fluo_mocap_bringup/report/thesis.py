"""The thesis's own numbers that the report compares with, each written once.

The initial-pose tables and the registration figures already have their constants in their stages
(:data:`fluo_init.evaluate.THESIS_TABLE_3_1`, :data:`fluo_init.evaluate.THESIS_TABLE_3_2`,
:data:`fluo_register.evaluate.THESIS`); those stages put them in their ``--json`` output (``thesis``), where the
report reads them: they are never retyped here (``tests/bringup/test_report.py`` checks). The numbers below
had no constant before the report needed them. Where the thesis gives no number for a row of the report,
there is no entry here and the report shows "—".
"""

from __future__ import annotations

__all__ = ["THESIS_PROJECTION", "THESIS_SEGMENT", "THESIS_SYNC"]

#: Thesis 3.1.1 (Figures 3.1, 3.2): pendulum trial, fluoroscopy frame times against the MoCap pulses
#: (mean, SD, max of the difference, ms) and the cross-correlation of the normalised heights within
#: +-50 ms (peak at zero lag, r ~ 0.93).
THESIS_SYNC = {"timing_mean_ms": 2.2, "timing_sd_ms": 1.6, "timing_max_ms": 3.3,
               "xcorr_peak_lag_ms": 0.0, "xcorr_peak_r": 0.93, "xcorr_window_ms": 50.0}

#: Thesis 3.1.2 (Figures 3.3, 3.4): pendulum marker projected with the updated camera vs detected, over
#: 64 frames (px, and detector mm at 0.32 mm pixels); a walking frame (Figure 3.4) about 20 px (~6 mm).
THESIS_PROJECTION = {"error_px_mean": 16.48, "error_px_min": 11.10, "error_px_max": 26.20,
                     "error_mm_mean": 5.3, "error_mm_min": 3.6, "error_mm_max": 8.4, "frames": 64,
                     "walking_error_px": 20.0, "walking_error_mm": 6.0, "pixel_spacing_mm": 0.32}

#: Thesis 3.3 (Figure 3.8): nnU-Net five-fold cross-validation on the training subject, mean Dice 0.988,
#: every one of its six images above 0.98. The unseen test subject was judged by eye only (no number).
THESIS_SEGMENT = {"dice_crossval_mean": 0.988, "dice_crossval_min": 0.98}
