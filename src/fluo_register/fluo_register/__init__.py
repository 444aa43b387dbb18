"""2D-3D registration: DRR rendering, similarity metrics, bounded two-stage Powell."""

__version__ = "0.1.0"
