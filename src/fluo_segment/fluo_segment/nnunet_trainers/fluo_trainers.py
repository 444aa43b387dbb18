"""Short nnU-Net v2 trainers for CPU machines and tests.

nnU-Net finds these by class name when ``nnUNet_extTrainer`` points at this folder
(:func:`fluo_segment.env.nnunet_env` sets it), for training::

    nnUNetv2_train 501 2d 0 -tr nnUNetTrainerFluoCPU -device cpu

and when :class:`nnunetv2.inference.predict_from_raw_data.nnUNetPredictor` loads a model trained with
them. Only the schedule differs from ``nnUNetTrainer``: network, plans, augmentation, loss and the
model folder layout are nnU-Net's own.

Schedule overrides (environment, read when the trainer is built; the values are written to the
trainer's ``debug.json`` and log): ``FLUO_NNUNET_EPOCHS``, ``FLUO_NNUNET_ITERATIONS`` (training
iterations per epoch), ``FLUO_NNUNET_VAL_ITERATIONS`` and ``FLUO_NNUNET_BATCH_SIZE`` (patches per
iteration instead of the plan's batch size: nnU-Net sizes it for a GPU's memory, up to 5 % of the
dataset, which makes a CPU iteration several times slower).

This module is imported by nnU-Net as a top-level module: keep it free of ``fluo_segment`` imports.
"""

from __future__ import annotations

import os

import numpy as np
import torch
from nnunetv2.training.data_augmentation.compute_initial_patch_size import get_patch_size
from nnunetv2.training.nnUNetTrainer.nnUNetTrainer import nnUNetTrainer

__all__ = ["nnUNetTrainerFluoCPU", "nnUNetTrainerFluoEpochs"]


def _env_int(name: str, default: int) -> int:
    raw = os.environ.get(name)
    if raw is None or raw == "":
        return default
    try:
        value = int(raw)
    except ValueError:
        raise ValueError(f"environment variable {name} must be a positive integer, got {raw!r}") from None
    if value < 1:
        raise ValueError(f"environment variable {name} must be a positive integer, got {raw!r}")
    return value


def _override_batch_size(trainer: nnUNetTrainer) -> None:
    """Apply ``FLUO_NNUNET_BATCH_SIZE`` (single-device training only) and log it."""
    if os.environ.get("FLUO_NNUNET_BATCH_SIZE") and not trainer.is_ddp:
        planned = trainer.batch_size
        trainer.batch_size = _env_int("FLUO_NNUNET_BATCH_SIZE", planned)
        trainer.print_to_log_file(f"Fluo trainer: batch size {trainer.batch_size} (plan: {planned})")


class nnUNetTrainerFluoCPU(nnUNetTrainer):  # noqa: N801 (nnU-Net's naming)
    """nnUNetTrainer with a CPU-sized schedule: 10 epochs x 25 iterations, 5 validation iterations.

    On 2 CPU cores one iteration of a 2-D nnU-Net with batch 2 at 128-256 px takes roughly 0.5-2 s,
    so the default schedule is a few minutes. Override with ``FLUO_NNUNET_*`` (module docstring).

    Augmentation: nnU-Net's own pipeline, except that 2-D rotations are limited to +-15 degrees and
    there is no mirroring. For square 2-D patches nnU-Net rotates by up to 180 degrees and mirrors
    both axes; a fluoroscopy frame has a known orientation (the femur above the knee, the walking
    direction and the leg side fixed by the set-up), so those variants only cost training time, which
    a short CPU schedule cannot spare. The thigh's own inclination during gait (about +24 to -18
    degrees) is in the data already.
    """

    ROTATION_DEG = 15.0

    def configure_rotation_dummyDA_mirroring_and_inital_patch_size(self):
        patch_size = self.configuration_manager.patch_size
        if len(patch_size) != 2:
            return super().configure_rotation_dummyDA_mirroring_and_inital_patch_size()
        rot = np.deg2rad(self.ROTATION_DEG)
        rotation_for_DA = (-rot, rot)
        initial_patch_size = get_patch_size(patch_size[-2:], rotation_for_DA, rotation_for_DA, rotation_for_DA,
                                            (0.85, 1.25))
        mirror_axes = None
        self.print_to_log_file(f"Fluo CPU trainer: rotation +-{self.ROTATION_DEG} deg, no mirroring")
        self.inference_allowed_mirroring_axes = mirror_axes
        return rotation_for_DA, False, initial_patch_size, mirror_axes

    def __init__(self, plans: dict, configuration: str, fold: int, dataset_json: dict,
                 device: torch.device = torch.device("cuda")):  # noqa: B008 (nnU-Net's signature)
        super().__init__(plans, configuration, fold, dataset_json, device)
        self.num_epochs = _env_int("FLUO_NNUNET_EPOCHS", 10)
        self.num_iterations_per_epoch = _env_int("FLUO_NNUNET_ITERATIONS", 25)
        self.num_val_iterations_per_epoch = _env_int("FLUO_NNUNET_VAL_ITERATIONS", 5)
        # keep a checkpoint_latest.pth every few epochs so that an interrupted run can continue (--c)
        self.save_every = max(1, min(50, self.num_epochs // 4 or 1))

    def _set_batch_size_and_oversample(self):
        super()._set_batch_size_and_oversample()
        _override_batch_size(self)


class nnUNetTrainerFluoEpochs(nnUNetTrainer):  # noqa: N801
    """nnUNetTrainer (250 iterations per epoch) with ``FLUO_NNUNET_EPOCHS`` epochs (default 1000, nnU-Net's).

    For GPU machines when the number of epochs is to be chosen; iterations per epoch can also be set.
    """

    def __init__(self, plans: dict, configuration: str, fold: int, dataset_json: dict,
                 device: torch.device = torch.device("cuda")):  # noqa: B008
        super().__init__(plans, configuration, fold, dataset_json, device)
        self.num_epochs = _env_int("FLUO_NNUNET_EPOCHS", 1000)
        self.num_iterations_per_epoch = _env_int("FLUO_NNUNET_ITERATIONS", 250)
        self.num_val_iterations_per_epoch = _env_int("FLUO_NNUNET_VAL_ITERATIONS", 50)

    def _set_batch_size_and_oversample(self):
        super()._set_batch_size_and_oversample()
        _override_batch_size(self)
