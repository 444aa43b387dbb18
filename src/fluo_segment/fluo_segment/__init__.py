"""Femur segmentation with nnU-Net v2: dataset export, training, inference node, classical baseline."""

from fluo_common.native import preload_swig_modules

# nnU-Net imports SimpleITK: ezc3d must be imported before it (fluo_common/native.py).
preload_swig_modules()

__version__ = "0.1.0"
