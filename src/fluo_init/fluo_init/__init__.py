"""MoCap-based initial femur pose: reference cubes, rigid alignment, 6-DoF extraction."""

__version__ = "0.1.0"
