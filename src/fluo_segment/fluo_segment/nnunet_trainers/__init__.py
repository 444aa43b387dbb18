"""nnU-Net trainer classes of this project, found by name through ``nnUNet_extTrainer``
(see :mod:`fluo_segment.env`). nnU-Net imports the modules of this folder as top-level modules, so they
import nothing from ``fluo_segment``."""
