"""The nnU-Net v2 environment in one place: folders, CPU defaults, where our trainers live.

nnU-Net reads its configuration from environment variables (``nnunetv2/paths.py``):

``nnUNet_raw``
    Raw datasets, ``DatasetNNN_Name/{imagesTr,labelsTr,dataset.json}`` (what ``fluo segment dataset`` writes).
``nnUNet_preprocessed``
    Plans and preprocessed arrays (``nnUNetv2_plan_and_preprocess``); ``splits_final.json`` is read from here.
``nnUNet_results``
    Trained models: ``DatasetNNN_Name/<Trainer>__<Plans>__2d/fold_F/checkpoint_final.pth`` (the model folder
    that ``fluo segment predict`` and the segmentation node load).
``nnUNet_extTrainer``
    Extra folders searched for trainer classes by name. We point it at :data:`TRAINER_DIR`, which holds
    :mod:`fluo_trainers` (``nnUNetTrainerFluoCPU``, ``nnUNetTrainerFluoEpochs``), so nnU-Net's own
    ``nnUNetv2_train -tr nnUNetTrainerFluoCPU`` finds them, and so does ``nnUNetPredictor`` when it loads a
    model trained with them. Nothing is copied into the nnunetv2 package.

CPU settings (ENVIRONMENT.md, measured on the 2-core machines):

* ``OMP_NUM_THREADS=2`` / ``MKL_NUM_THREADS=2`` and ``torch.set_num_threads(2)``: more threads than cores
  only thrash.
* ``nnUNet_def_n_proc=1``: otherwise validation and export start 8 worker processes of about 1 GB each.
* ``nnUNet_compile=f``: ``torch.compile`` does not help 2-D models on CPU.
* ``nnUNet_n_proc_DA=0`` **for training only** (augmentation in the training process); exporting it
  during planning crashes planning, so :func:`nnunet_env` adds it only when ``training=True``.
* nnU-Net's worker pools use the ``spawn`` start method and re-import ``__main__``: any script that drives
  nnU-Net in-process needs an ``if __name__ == "__main__":`` guard. We run planning and training in a
  subprocess (:mod:`fluo_segment.train`), so the caller needs no such care.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

__all__ = [
    "DEFAULT_THREADS",
    "TRAINER_DIR",
    "NnunetFolders",
    "configure_inprocess",
    "nnunet_env",
]

#: Folder searched by nnU-Net for our trainer classes (``nnUNet_extTrainer``).
TRAINER_DIR = Path(__file__).resolve().parent / "nnunet_trainers"
#: Torch / OpenMP threads on the project's 2-core machines.
DEFAULT_THREADS = 2


@dataclass(frozen=True)
class NnunetFolders:
    """The three nnU-Net folders.

    Use :meth:`beside` to derive them from a raw dataset folder: ``ROOT/nnUNet_raw/DatasetNNN_X`` gives
    ``ROOT/nnUNet_preprocessed`` and ``ROOT/nnUNet_results``; a dataset folder elsewhere (``DIR/DatasetNNN_X``)
    gives ``DIR/nnUNet_preprocessed`` and ``DIR/nnUNet_results``.
    """

    raw: Path
    preprocessed: Path
    results: Path

    @classmethod
    def beside(cls, dataset_dir: str | Path, *, preprocessed: str | Path | None = None,
               results: str | Path | None = None) -> NnunetFolders:
        d = Path(dataset_dir).resolve()
        raw = d.parent
        base = raw.parent if raw.name == "nnUNet_raw" else raw
        return cls(
            raw=raw,
            preprocessed=Path(preprocessed).resolve() if preprocessed else base / "nnUNet_preprocessed",
            results=Path(results).resolve() if results else base / "nnUNet_results",
        )


def nnunet_env(
    folders: NnunetFolders | None = None,
    *,
    device: str = "cpu",
    training: bool = False,
    threads: int = DEFAULT_THREADS,
    base: dict[str, str] | None = None,
) -> dict[str, str]:
    """Environment for an nnU-Net subprocess (a copy of ``base``, default ``os.environ``).

    Parameters
    ----------
    folders : NnunetFolders, optional
        Sets ``nnUNet_raw``, ``nnUNet_preprocessed``, ``nnUNet_results``.
    device : {"cpu", "cuda"}
        CPU limits threads and disables ``torch.compile``; on CUDA nnU-Net's own defaults stay.
    training : bool
        Adds ``nnUNet_n_proc_DA=0`` on CPU (never during planning, see the module notes).
    threads : int
        ``OMP_NUM_THREADS`` / ``MKL_NUM_THREADS`` on CPU.
    """
    if device not in ("cpu", "cuda"):
        raise ValueError(f"device must be 'cpu' or 'cuda', got {device!r}")
    env = dict(os.environ if base is None else base)
    if folders is not None:
        env["nnUNet_raw"] = str(folders.raw)
        env["nnUNet_preprocessed"] = str(folders.preprocessed)
        env["nnUNet_results"] = str(folders.results)
    ext = [p for p in env.get("nnUNet_extTrainer", "").split(os.pathsep) if p]
    if str(TRAINER_DIR) not in ext:
        ext.append(str(TRAINER_DIR))
    env["nnUNet_extTrainer"] = os.pathsep.join(ext)
    env["nnUNet_def_n_proc"] = env.get("nnUNet_def_n_proc", "1") if device == "cuda" else "1"
    env["PYTHONUNBUFFERED"] = "1"
    if device == "cpu":
        env["OMP_NUM_THREADS"] = str(threads)
        env["MKL_NUM_THREADS"] = str(threads)
        env["nnUNet_compile"] = "f"
        if training:
            env["nnUNet_n_proc_DA"] = "0"
        else:
            env.pop("nnUNet_n_proc_DA", None)
    return env


def configure_inprocess(*, device: str = "cpu", threads: int = DEFAULT_THREADS) -> None:
    """Settings for using nnU-Net inside this process (the predictor): trainer lookup path, workers, threads.

    Call before loading a model. Leaves ``nnUNet_raw`` & co. alone (inference does not need them).
    """
    env = nnunet_env(device=device, threads=threads)
    for key in ("nnUNet_extTrainer", "nnUNet_def_n_proc", "nnUNet_compile"):
        if key in env:
            os.environ[key] = env[key]
    if device == "cpu":
        import torch

        torch.set_num_threads(int(threads))
