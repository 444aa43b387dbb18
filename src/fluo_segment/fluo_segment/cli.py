"""``fluo segment dataset|train|predict``: nnU-Net v2 femur segmentation.

Usage::

    fluo segment dataset SESSIONS... --out DIR --id N [--masks FOLDER ...] [--split image|subject]
    fluo segment train DATASET_DIR --fold F [--trainer NAME] [--epochs N] [--device cpu|cuda]
    fluo segment predict MODEL_DIR IMAGES... --out DIR

A typical CPU run on phantom sessions::

    fluo phantom runs/ph/s1 --kind walk --seed 1 ...      (one folder per subject)
    fluo segment dataset runs/ph/s1 runs/ph/s2 --out runs/nnunet/nnUNet_raw --id 501
    fluo segment train runs/nnunet/nnUNet_raw/Dataset501_Femur --fold 0
    fluo eval segment runs/ph/s3 \
        --model runs/nnunet/nnUNet_results/Dataset501_Femur/nnUNetTrainerFluoCPU__nnUNetPlans__2d

Each sub-command has its own ``--help``; the nnU-Net environment is described in ``fluo_segment.env``.
"""

from __future__ import annotations

import sys

__all__ = ["SUBCOMMANDS", "main"]

SUBCOMMANDS = {
    "dataset": ("fluo_segment.dataset", "export frames and masks as an nnU-Net raw dataset"),
    "train": ("fluo_segment.train", "plan, preprocess and train nnU-Net (subprocess, progress shown)"),
    "predict": ("fluo_segment.predict", "segment images with a trained model; masks and overlays"),
}


def _usage() -> str:
    return "\n".join(["usage: fluo segment {dataset,train,predict} ...", ""]
                     + [f"  {k:<8} {h}" for k, (_, h) in SUBCOMMANDS.items()])


def main(argv: list[str] | None = None) -> int:
    import importlib

    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__.strip() + "\n\n" + _usage())
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in SUBCOMMANDS:
        raise ValueError(f"unknown segment command {name!r}; choose one of {', '.join(SUBCOMMANDS)}")
    module = importlib.import_module(SUBCOMMANDS[name][0])
    return int(module.main(rest) or 0)


if __name__ == "__main__":
    sys.exit(main())
