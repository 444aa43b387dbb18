"""Train a 2-D nnU-Net v2 on an exported dataset: nnU-Net's own planning, preprocessing and trainer.

What runs, each in a subprocess with its output streamed to the terminal (nnU-Net prints one block
per epoch: losses, pseudo Dice, epoch time)::

    nnUNetv2_extract_fingerprint -d NNN -np 1 --verify_dataset_integrity
    nnUNetv2_plan_experiment -d NNN [-overwrite_target_spacing ... -overwrite_plans_name ...]
    nnUNetv2_preprocess -d NNN -plans_name PLANS -c 2d -np 1
    [PLANS_fN.json: PLANS with N features in the first stage (--features-base), the same data]
    cp DatasetNNN_X/splits_final.json $nnUNet_preprocessed/DatasetNNN_X/    (our folds, thesis 2.3.2)
    nnUNetv2_train NNN 2d FOLD -tr TRAINER -p PLANS -device cpu|cuda

The environment is :func:`fluo_segment.env.nnunet_env` (folders, CPU settings, ``nnUNet_extTrainer``
so nnU-Net finds ``nnUNetTrainerFluoCPU`` by name). Subprocesses keep nnU-Net's worker pools (spawn)
away from the caller, which therefore needs no ``__main__`` guard.

Trainers
--------
``nnUNetTrainerFluoCPU`` (default on CPU)
    10 epochs x 25 iterations; ``--epochs`` / ``--iterations`` change it. A few minutes on 2 cores.
``nnUNetTrainer`` (default on CUDA)
    nnU-Net's default (1000 epochs x 250 iterations), as the thesis used; with ``--epochs`` the
    equivalent ``nnUNetTrainerFluoEpochs`` is used.

The model folder is nnU-Net's standard ``$nnUNet_results/DatasetNNN_X/<Trainer>__<Plans>__2d`` with
``fold_F/checkpoint_final.pth``; :mod:`fluo_segment.predict` and the segmentation node load it.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fluo_segment.env import NnunetFolders, nnunet_env

__all__ = ["TrainConfig", "lighter_plans", "main", "model_folder", "plan_and_preprocess", "train"]

CPU_TRAINER = "nnUNetTrainerFluoCPU"
GPU_TRAINER = "nnUNetTrainer"
_FLUO_TRAINERS = ("nnUNetTrainerFluoCPU", "nnUNetTrainerFluoEpochs")


@dataclass(frozen=True)
class TrainConfig:
    """Everything one training run needs (CLI flags fill it).

    Attributes
    ----------
    dataset_dir : Path
        ``.../DatasetNNN_Name`` written by ``fluo segment dataset``.
    fold : int or "all"
    trainer : str or None
        nnU-Net trainer class name; None = ``nnUNetTrainerFluoCPU`` on CPU, ``nnUNetTrainer`` on CUDA.
    epochs, iterations : int or None
        Schedule of the Fluo trainers (None = the trainer's default).
    batch_size : int or None
        Patches per iteration for the Fluo trainers (None = the plan's batch size).
    device : {"cpu", "cuda"}
    plans : str
        Plans identifier (``nnUNetPlans``, or the name written with ``target_spacing_mm``).
    target_spacing_mm : (row, col) or None
        nnU-Net's ``-overwrite_target_spacing``: the network works at this pixel size and nnU-Net
        resamples inputs and outputs (a coarser spacing makes inference faster).
    features_base : int or None
        Features of the network's first stage; every stage's count is scaled by the same factor
        (:func:`lighter_plans`; nnU-Net plans 32, doubling per stage up to 512). 16 halves the width: about
        a quarter of the multiply-adds, for a CPU that must keep pace with the stream (issue 15). None =
        nnU-Net's plan.
    replan : bool
        Run planning/preprocessing again even when plans exist.
    resume : bool
        nnU-Net's ``--c``: go on from the fold's latest checkpoint (an interrupted run, or a finished
        one given more ``epochs``: the learning-rate schedule is then that of the new length).
    threads : int
    preprocessed, results : Path or None
        Override the nnU-Net folders (default: beside the raw folder, see ``NnunetFolders.beside``).
    """

    dataset_dir: Path
    fold: int | str = 0
    trainer: str | None = None
    epochs: int | None = None
    iterations: int | None = None
    batch_size: int | None = None
    device: str = "cpu"
    plans: str = "nnUNetPlans"
    target_spacing_mm: tuple[float, float] | None = None
    features_base: int | None = None
    replan: bool = False
    resume: bool = False
    threads: int = 2
    preprocessed: Path | None = None
    results: Path | None = None

    def __post_init__(self) -> None:
        d = Path(self.dataset_dir)
        if not re.fullmatch(r"Dataset\d{3}_[A-Za-z0-9]+", d.name):
            raise ValueError(f"{d}: the dataset folder must be named DatasetNNN_Name (nnU-Net's format)")
        if not (d / "dataset.json").is_file():
            raise ValueError(f"{d}: no dataset.json (write the dataset with `fluo segment dataset`)")
        if self.device not in ("cpu", "cuda"):
            raise ValueError(f"device must be 'cpu' or 'cuda', got {self.device!r}")
        if self.fold != "all" and (not isinstance(self.fold, int) or self.fold < 0):
            raise ValueError(f"fold must be a non-negative integer or 'all', got {self.fold!r}")
        for name in ("epochs", "iterations", "batch_size", "features_base"):
            v = getattr(self, name)
            if v is not None and (not isinstance(v, int) or v < 1):
                raise ValueError(f"{name} must be a positive integer, got {v!r}")

    @property
    def dataset_id(self) -> int:
        return int(Path(self.dataset_dir).name[7:10])

    @property
    def folders(self) -> NnunetFolders:
        return NnunetFolders.beside(self.dataset_dir, preprocessed=self.preprocessed, results=self.results)

    @property
    def trainer_name(self) -> str:
        t = self.trainer or (CPU_TRAINER if self.device == "cpu" else GPU_TRAINER)
        if t == GPU_TRAINER and (self.epochs is not None or self.iterations is not None
                                 or self.batch_size is not None):
            return "nnUNetTrainerFluoEpochs"
        return t

    @property
    def base_plans_name(self) -> str:
        """The plans nnU-Net's planner writes (and preprocesses for)."""
        if self.target_spacing_mm is None:
            return self.plans
        r, c = self.target_spacing_mm
        return f"{self.plans}_sp{r:g}x{c:g}".replace(".", "p")

    @property
    def plans_name(self) -> str:
        """The plans trained with: :attr:`base_plans_name`, ``_f<features_base>`` for a lighter network."""
        return self.base_plans_name + ("" if self.features_base is None else f"_f{self.features_base}")


def _tool(name: str) -> str:
    """Path of an nnU-Net console script of this interpreter's environment."""
    p = Path(sys.executable).with_name(name)
    if p.is_file():
        return str(p)
    found = shutil.which(name)
    if not found:
        raise RuntimeError(f"nnU-Net command {name} not found next to {sys.executable} or on PATH")
    return found


def _run(cmd: list[str], env: dict[str, str], *, log=None) -> None:
    """Run ``cmd`` streaming its output (nnU-Net's progress) line by line."""
    print("$ " + " ".join(cmd), flush=True)
    with subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                          bufsize=1) as proc:
        assert proc.stdout is not None
        tail: list[str] = []
        for line in proc.stdout:
            (log or sys.stdout).write(line)
            (log or sys.stdout).flush()
            tail = [*tail[-30:], line.rstrip()]
        rc = proc.wait()
    if rc != 0:
        last = next((t for t in reversed(tail) if t.strip()), "")
        raise RuntimeError(f"{Path(cmd[0]).name} failed with exit code {rc}: {last}")


def model_folder(cfg: TrainConfig) -> Path:
    """nnU-Net's standard model folder for this configuration."""
    return cfg.folders.results / Path(cfg.dataset_dir).name / f"{cfg.trainer_name}__{cfg.plans_name}__2d"


def plan_and_preprocess(cfg: TrainConfig, *, log=None) -> Path:
    """nnU-Net planning and 2-D preprocessing (skipped when the plans exist, unless ``replan``);
    then our ``splits_final.json`` goes next to the plans. Returns the preprocessed dataset folder."""
    folders = cfg.folders
    pre = folders.preprocessed / Path(cfg.dataset_dir).name
    plans_file = pre / f"{cfg.base_plans_name}.json"
    if cfg.replan or not (plans_file.is_file() and (pre / f"{cfg.base_plans_name}_2d").is_dir()):
        env = nnunet_env(folders, device=cfg.device, training=False, threads=cfg.threads)
        d = str(cfg.dataset_id)
        t0 = time.monotonic()
        fp_cmd = [_tool("nnUNetv2_extract_fingerprint"), "-d", d, "-np", "1", "--verify_dataset_integrity"]
        _run([*fp_cmd, "--clean"] if cfg.replan else fp_cmd, env, log=log)
        plan_cmd = [_tool("nnUNetv2_plan_experiment"), "-d", d]
        if cfg.target_spacing_mm is not None:
            # 2-D images carry a dummy first spacing; keep the fingerprint's value for it (a different one
            # breaks nnU-Net's 3-D planning), change only the in-plane pixel size.
            fp = json.loads((pre / "dataset_fingerprint.json").read_text())
            first = float(np.median([s[0] for s in fp["spacings"]]))
            r, c = cfg.target_spacing_mm
            plan_cmd += ["-overwrite_target_spacing", repr(first), str(float(r)), str(float(c)),
                         "-overwrite_plans_name", cfg.base_plans_name]
        _run(plan_cmd, env, log=log)
        _run([_tool("nnUNetv2_preprocess"), "-d", d, "-plans_name", cfg.base_plans_name, "-c", "2d", "-np", "1"],
             env, log=log)
        print(f"planning and preprocessing took {time.monotonic() - t0:.0f} s", flush=True)
    if cfg.features_base is not None:  # the same preprocessed data, a narrower network
        plans = lighter_plans(json.loads(plans_file.read_text()), cfg.features_base, cfg.plans_name)
        (pre / f"{cfg.plans_name}.json").write_text(json.dumps(plans, indent=2))
    splits = Path(cfg.dataset_dir) / "splits_final.json"
    if splits.is_file():
        shutil.copyfile(splits, pre / "splits_final.json")
    return pre


def lighter_plans(plans: dict, features_base: int, plans_name: str) -> dict:
    """nnU-Net plans whose 2-D network has ``features_base`` features in its first stage.

    Every stage's count is scaled by ``features_base`` / the plan's first count (rounded, at least 1), so
    the shape of the network (stages, kernels, strides, convolutions per stage) stays nnU-Net's; the
    preprocessed data are shared with the original plans (same ``data_identifier``). A convolution's
    multiply-adds go with the product of its in and out features: half the width, about a quarter of
    the work.

    Parameters
    ----------
    plans : dict
        nnU-Net plans (``nnUNetPlans.json``), with ``configurations["2d"]["architecture"]["arch_kwargs"]
        ["features_per_stage"]``.
    features_base : int
        Features of the first stage (>= 1).
    plans_name : str
        ``plans_name`` of the result (the file's stem).

    Returns
    -------
    dict
        A copy; ``plans`` is not changed.

    Raises
    ------
    ValueError
        The plans have no 2-D network with ``features_per_stage``, or ``features_base`` < 1.
    """
    if int(features_base) < 1:
        raise ValueError(f"features_base must be >= 1, got {features_base}")
    out = json.loads(json.dumps(plans))
    try:
        kw = out["configurations"]["2d"]["architecture"]["arch_kwargs"]
        feats = [int(f) for f in kw["features_per_stage"]]
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"plans {plans.get('plans_name', '?')!r}: no 2d architecture features_per_stage "
                         f"({exc})") from None
    scale = int(features_base) / feats[0]
    kw["features_per_stage"] = [max(1, round(f * scale)) for f in feats]
    out["plans_name"] = plans_name
    return out


def train(cfg: TrainConfig, *, log=None) -> Path:
    """Plan/preprocess if needed, then train one fold with nnU-Net; returns the model folder."""
    pre = plan_and_preprocess(cfg, log=log)
    if cfg.fold != "all":
        sf = pre / "splits_final.json"
        splits = json.loads(sf.read_text()) if sf.is_file() else []
        if splits and cfg.fold >= len(splits):
            raise ValueError(f"{sf} has {len(splits)} folds; fold {cfg.fold} does not exist")
    env = nnunet_env(cfg.folders, device=cfg.device, training=True, threads=cfg.threads)
    if cfg.trainer_name in _FLUO_TRAINERS:
        for key, v in (("FLUO_NNUNET_EPOCHS", cfg.epochs), ("FLUO_NNUNET_ITERATIONS", cfg.iterations),
                       ("FLUO_NNUNET_BATCH_SIZE", cfg.batch_size)):
            if v is not None:
                env[key] = str(v)
            else:
                env.pop(key, None)
    elif cfg.epochs is not None or cfg.iterations is not None or cfg.batch_size is not None:
        raise ValueError(f"--epochs/--iterations/--batch-size apply to {', '.join(_FLUO_TRAINERS)}, "
                         f"not {cfg.trainer_name}")
    cmd = [_tool("nnUNetv2_train"), str(cfg.dataset_id), "2d", str(cfg.fold), "-tr", cfg.trainer_name,
           "-p", cfg.plans_name, "-device", cfg.device]
    if cfg.resume:
        cmd.append("--c")
    t0 = time.monotonic()
    _run(cmd, env, log=log)
    out = model_folder(cfg)
    print(f"training took {time.monotonic() - t0:.0f} s; model folder: {out}", flush=True)
    return out


def build_parser(prog: str = "fluo segment train") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=prog,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Plan, preprocess and train a 2-D nnU-Net v2 on a dataset from `fluo segment dataset`.",
        epilog=(
            "nnU-Net folders: the raw folder is the dataset's parent; nnUNet_preprocessed and nnUNet_results\n"
            "sit beside it (ROOT/nnUNet_raw/DatasetNNN_X -> ROOT/nnUNet_preprocessed, ROOT/nnUNet_results)\n"
            "unless --preprocessed/--results say otherwise.\n\n"
            "CPU: OMP_NUM_THREADS=--threads, nnUNet_def_n_proc=1, nnUNet_compile=f, nnUNet_n_proc_DA=0 (training).\n"
            "Default trainer: nnUNetTrainerFluoCPU (10 epochs x 25 iterations) on CPU, nnUNetTrainer on CUDA.\n\n"
            "examples:\n"
            "  fluo segment train runs/nnunet/nnUNet_raw/Dataset501_Femur --fold 0\n"
            "  fluo segment train runs/nnunet/nnUNet_raw/Dataset501_Femur --fold 0 --epochs 40 --iterations 50\n"
            "  fluo segment train runs/nnunet/nnUNet_raw/Dataset527_Femur --fold 1 --device cuda   # thesis set-up\n"
            "then: fluo segment predict <model folder> frame.nii.gz --out runs/pred"
        ),
    )
    p.add_argument("dataset_dir", help="DatasetNNN_Name folder (nnU-Net raw format)")
    p.add_argument("--fold", default="0", help="fold of splits_final.json (0-4) or 'all' (default 0)")
    p.add_argument("--trainer", default=None, help="nnU-Net trainer class name (default: see below)")
    p.add_argument("--epochs", type=int, default=None, help="epochs (Fluo trainers)")
    p.add_argument("--iterations", type=int, default=None, help="training iterations per epoch (Fluo trainers)")
    p.add_argument("--batch-size", type=int, default=None,
                   help="patches per iteration instead of the plan's (Fluo trainers; 2 suits CPUs)")
    default_device = "cpu"
    try:
        import torch

        default_device = "cuda" if torch.cuda.is_available() else "cpu"
    except Exception:  # torch broken: planning would fail anyway, with nnU-Net's message
        pass
    p.add_argument("--device", choices=("cpu", "cuda"), default=default_device,
                   help=f"training device (default here: {default_device})")
    p.add_argument("--target-spacing-mm", type=float, nargs=2, metavar=("ROW", "COL"), default=None,
                   help="nnU-Net -overwrite_target_spacing: pixel size (mm) the network works at")
    p.add_argument("--features-base", type=int, default=None, metavar="N",
                   help="features of the network's first stage, every stage scaled alike (nnU-Net plans 32; "
                        "16: about 4x fewer multiply-adds, for CPU inference at the stream's pace)")
    p.add_argument("--replan", action="store_true", help="plan and preprocess again")
    p.add_argument("--continue", dest="resume", action="store_true",
                   help="go on from the latest checkpoint (nnU-Net --c): after an interruption, or with a "
                        "larger --epochs to train a finished model longer")
    p.add_argument("--threads", type=int, default=2, help="CPU threads (default 2)")
    p.add_argument("--preprocessed", default=None, help="nnUNet_preprocessed folder")
    p.add_argument("--results", default=None, help="nnUNet_results folder")
    return p


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    fold: int | str = args.fold
    if fold != "all":
        try:
            fold = int(fold)
        except ValueError:
            raise ValueError(f"--fold must be an integer or 'all', got {args.fold!r}") from None
    return TrainConfig(
        dataset_dir=Path(args.dataset_dir), fold=fold, trainer=args.trainer, epochs=args.epochs,
        iterations=args.iterations, batch_size=args.batch_size, device=args.device,
        target_spacing_mm=tuple(args.target_spacing_mm) if args.target_spacing_mm else None,
        features_base=args.features_base, replan=args.replan, resume=args.resume, threads=args.threads,
        preprocessed=Path(args.preprocessed) if args.preprocessed else None,
        results=Path(args.results) if args.results else None,
    )


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    cfg = config_from_args(args)
    out = train(cfg)
    print(out)
    return 0


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    sys.exit(main())
