"""X-ray camera calibration: intrinsics, PnP extrinsics, tube-cluster updates, temporal-sync and projection checks."""

__version__ = "0.1.0"
