"""Femur segmentation with nnU-Net v2: dataset export, training, inference node, classical baseline."""

__version__ = "0.1.0"
