"""Export fluoroscopy frames and femur masks as an nnU-Net v2 raw dataset (thesis 2.3.1).

Layout written (nnU-Net's dataset format, ``documentation/dataset_format.md``)::

    OUT/DatasetNNN_Femur/
        dataset.json                 channel 0 "fluoroscopy" (z-score normalisation), labels background/femur
        imagesTr/<case>_0000.nii.gz  one 2-D image per frame, pixel values exactly as stored in the DICOM
        labelsTr/<case>.nii.gz       uint8 mask, 1 = femur
        splits_final.json            five folds, image level (thesis) or subject level
        cases.json                   per case: subject, trial, session folder, acquisition frame index

Frames are converted to NIfTI with SimpleITK, as in the thesis, with no cropping, resampling or
intensity change; the pixel spacing (row, column) of the session is kept, so nnU-Net plans in mm.
Case names are ``femur_<subject>_<trial>_<frame:04d>`` (letters and digits only in each part).

Labels come from phantom truth (``truth.mask(i)``, evaluation data only) or from a lab's own masks
(NIfTI or PNG files whose name ends in the acquisition frame number, e.g. ``0017.png`` or
``frame_17.nii.gz``; non-zero = femur; only frames with a mask are exported, as a lab annotates a few).
Mismatched image/mask sizes and empty masks are refused with an error naming the file.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = [
    "Case",
    "DatasetError",
    "cases_from_session",
    "dataset_folder_name",
    "export_dataset",
    "image_level_splits",
    "main",
    "read_mask_file",
    "subject_level_splits",
]

CHANNEL_NAME = "fluoroscopy"
LABELS = {"background": 0, "femur": 1}
FILE_ENDING = ".nii.gz"


class DatasetError(ValueError):
    """A frame, mask or argument that cannot go into an nnU-Net dataset (the message names the file)."""


@dataclass(frozen=True)
class Case:
    """One training case: a frame and its femur mask.

    Attributes
    ----------
    case_id : str
        nnU-Net case identifier (no ``_0000`` suffix).
    subject, trial : str
    image : ndarray, shape (rows, cols)
        Pixel values as stored (uint8/uint16/...), never rescaled.
    mask : ndarray of bool, shape (rows, cols)
    spacing_mm : (float, float)
        (row, column) pixel spacing.
    frame_index : int
        Acquisition frame index.
    source : str
        Where the frame came from (for messages and ``cases.json``).
    """

    case_id: str
    subject: str
    trial: str
    image: np.ndarray
    mask: np.ndarray
    spacing_mm: tuple[float, float]
    frame_index: int
    source: str = ""


def _token(s: str) -> str:
    t = re.sub(r"[^A-Za-z0-9]", "", str(s))
    return t or "x"


def make_case_id(subject: str, trial: str, frame_index: int) -> str:
    return f"femur_{_token(subject)}_{_token(trial)}_{int(frame_index):04d}"


def dataset_folder_name(dataset_id: int, name: str = "Femur") -> str:
    """``DatasetNNN_Name`` as nnU-Net requires (three digits, 1-999)."""
    if isinstance(dataset_id, bool) or int(dataset_id) != dataset_id or not 1 <= int(dataset_id) <= 999:
        raise DatasetError(f"--id must be an integer in 1..999 (nnU-Net's DatasetNNN), got {dataset_id!r}")
    if not re.fullmatch(r"[A-Za-z0-9]+", name):
        raise DatasetError(f"dataset name must be letters and digits only, got {name!r}")
    return f"Dataset{int(dataset_id):03d}_{name}"


# ---------------------------------------------------------------- splits
def image_level_splits(case_ids: Sequence[str], *, n_folds: int = 5, seed: int = 12345) -> list[dict]:
    """Five-fold cross-validation over images (thesis 2.3.2), with nnU-Net's own split generator.

    Fewer images than folds gives leave-one-out. Fewer than 2 images is an error.
    """
    ids = sorted(case_ids)
    if len(ids) < 2:
        raise DatasetError(f"cross-validation needs at least 2 cases, got {len(ids)}")
    from nnunetv2.utilities.crossval_split import generate_crossval_split

    return [
        {"train": [str(x) for x in s["train"]], "val": [str(x) for x in s["val"]]}
        for s in generate_crossval_split(ids, seed=seed, n_splits=min(n_folds, len(ids)))
    ]


def subject_level_splits(subject_of: dict[str, str], *, n_folds: int = 5) -> list[dict]:
    """Folds that never put frames of one subject in both training and validation.

    Subjects (sorted) are dealt round-robin to ``min(n_folds, n_subjects)`` folds; fold k validates on
    its subjects and trains on all others. Needs at least 2 subjects.
    """
    subjects = sorted(set(subject_of.values()))
    if len(subjects) < 2:
        raise DatasetError(
            f"a subject-level split needs at least 2 subjects, got {len(subjects)} ({', '.join(subjects)})"
        )
    k = min(n_folds, len(subjects))
    fold_of = {s: i % k for i, s in enumerate(subjects)}
    ids = sorted(subject_of)
    return [
        {"train": [c for c in ids if fold_of[subject_of[c]] != f],
         "val": [c for c in ids if fold_of[subject_of[c]] == f]}
        for f in range(k)
    ]


# ---------------------------------------------------------------- masks
def read_mask_file(path: str | Path) -> np.ndarray:
    """A lab mask (NIfTI via SimpleITK, or PNG/TIFF) -> bool (rows, cols); non-zero = femur."""
    path = Path(path)
    name = path.name.lower()
    if name.endswith((".nii", ".nii.gz", ".nrrd", ".mha")):
        import SimpleITK as sitk  # noqa: N813 (the library's usual alias)

        arr = sitk.GetArrayFromImage(sitk.ReadImage(str(path)))
    elif name.endswith(".png"):
        import cv2

        arr = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if arr is None:
            raise DatasetError(f"{path}: cannot read this PNG file")
    elif name.endswith((".tif", ".tiff")):
        import tifffile

        arr = tifffile.imread(path)
    else:
        raise DatasetError(f"{path}: mask files must be .nii, .nii.gz, .png or .tif")
    arr = np.asarray(arr)
    if arr.ndim == 3 and arr.shape[0] == 1:
        arr = arr[0]
    if arr.ndim == 3 and arr.shape[-1] in (3, 4):  # colour PNG: any non-zero colour channel
        arr = arr[..., :3].max(axis=-1)
    if arr.ndim != 2:
        raise DatasetError(f"{path}: a mask must be a 2-D image, got shape {arr.shape}")
    return arr != 0


_INDEX_RE = re.compile(r"(\d+)(?:\.nii\.gz|\.nii|\.png|\.tiff?)$", re.IGNORECASE)


def masks_in_folder(folder: str | Path) -> dict[int, Path]:
    """``{acquisition index: mask file}`` for the files of ``folder`` whose name ends in a number."""
    folder = Path(folder)
    if not folder.is_dir():
        raise DatasetError(f"{folder}: --masks must be a folder of NIfTI/PNG masks")
    out: dict[int, Path] = {}
    for p in sorted(folder.iterdir()):
        m = _INDEX_RE.search(p.name)
        if not m:
            continue
        idx = int(m.group(1))
        if idx in out:
            raise DatasetError(f"{folder}: two masks for frame {idx}: {out[idx].name} and {p.name}")
        out[idx] = p
    if not out:
        raise DatasetError(f"{folder}: no mask files named like 0017.png or frame_17.nii.gz")
    return out


def check_pair(image: np.ndarray, mask: np.ndarray, *, where: str) -> None:
    """Refuse mismatched sizes and empty masks."""
    if image.ndim != 2:
        raise DatasetError(f"{where}: image must be 2-D, got shape {image.shape}")
    if mask.shape != image.shape:
        raise DatasetError(
            f"{where}: mask size {mask.shape[1]}x{mask.shape[0]} (cols x rows) does not match the image "
            f"size {image.shape[1]}x{image.shape[0]}"
        )
    if not np.any(mask):
        raise DatasetError(f"{where}: the femur mask is empty (no foreground pixel)")


# ---------------------------------------------------------------- sessions
def cases_from_session(
    session_dir: str | Path,
    *,
    masks: str | Path | None = None,
    every: int = 1,
    max_frames: int | None = None,
    skip_empty: bool = False,
    skipped: list[str] | None = None,
) -> list[Case]:
    """Cases of one session: its DICOM frames with phantom-truth or lab masks.

    Parameters
    ----------
    session_dir : path
        A session folder (``session.yaml``).
    masks : path, optional
        Folder of lab masks (see the module docstring). Without it the phantom truth is used.
    every : int
        Keep every ``every``-th frame (by position in acquisition order).
    max_frames : int, optional
        At most this many frames (spread evenly over the kept ones).
    skip_empty : bool
        Skip frames whose mask is empty (femur out of view) instead of refusing them; the skipped
        frames are appended to ``skipped``.
    """
    from fluo_common.io.dicom import read_fluoro
    from fluo_common.session import load_session

    session = load_session(session_dir)
    series = read_fluoro(session.fluoro_path)
    acq = np.asarray(series.acquisition_indices, dtype=int)
    if every < 1:
        raise DatasetError(f"--every must be >= 1, got {every}")
    positions = list(range(0, series.n_frames, every))
    if max_frames is not None and len(positions) > max_frames:
        pick = np.linspace(0, len(positions) - 1, max_frames).round().astype(int)
        positions = [positions[i] for i in sorted(set(pick.tolist()))]

    if masks is not None:
        mask_files = masks_in_folder(masks)
        unknown = sorted(set(mask_files) - set(acq.tolist()))
        if unknown:
            raise DatasetError(
                f"{masks}: masks for frames {unknown} that {session.fluoro_path} does not have"
            )
        pos_of = {int(a): p for p, a in enumerate(acq)}
        positions = [pos_of[i] for i in sorted(mask_files)]
        get_mask = lambda p: read_mask_file(mask_files[int(acq[p])])  # noqa: E731
        where_mask = lambda p: str(mask_files[int(acq[p])])  # noqa: E731
    else:
        if not session.has_truth:
            raise DatasetError(
                f"{session.root}: no truth/ folder (not a phantom session); give the lab masks with --masks"
            )
        from fluo_common.truth import load_truth

        truth = load_truth(session.root)
        truth_pos = {int(a): p for p, a in enumerate(np.asarray(truth.frame_indices, dtype=int))}

        def get_mask(p: int) -> np.ndarray:
            a = int(acq[p])
            if a not in truth_pos:
                raise DatasetError(f"{session.truth_dir}: no truth mask for acquisition frame {a}")
            return np.asarray(truth.mask(truth_pos[a]), dtype=bool)

        where_mask = lambda p: f"{session.truth_dir} frame {int(acq[p])}"  # noqa: E731

    cases: list[Case] = []
    for p in positions:
        image = np.asarray(series.frame(p))
        mask = get_mask(p)
        where = f"{session.fluoro_path} frame {int(acq[p])} / mask {where_mask(p)}"
        if skip_empty and mask.shape == image.shape and not np.any(mask):
            if skipped is not None:
                skipped.append(where)
            continue
        check_pair(image, mask, where=where)
        cases.append(Case(
            case_id=make_case_id(session.subject, session.trial, int(acq[p])),
            subject=session.subject, trial=session.trial, image=image, mask=mask,
            spacing_mm=tuple(float(v) for v in session.pixel_spacing_mm), frame_index=int(acq[p]),
            source=str(session.root),
        ))
    return cases


# ---------------------------------------------------------------- writing
def _write_nifti(array: np.ndarray, spacing_mm: tuple[float, float], path: Path) -> None:
    import SimpleITK as sitk  # noqa: N813 (the library's usual alias)

    img = sitk.GetImageFromArray(np.ascontiguousarray(array))  # (rows, cols) -> size (cols, rows)
    img.SetSpacing((float(spacing_mm[1]), float(spacing_mm[0])))  # SimpleITK order: x (column), y (row)
    sitk.WriteImage(img, str(path), useCompression=True)


def export_dataset(
    cases: Iterable[Case],
    out_dir: str | Path,
    *,
    dataset_id: int,
    name: str = "Femur",
    split: str = "image",
    n_folds: int = 5,
    overwrite: bool = False,
) -> Path:
    """Write ``cases`` as ``OUT/DatasetNNN_<name>`` (see the module docstring); returns that folder.

    Parameters
    ----------
    split : {"image", "subject"}
        ``image``: five image-level folds as in the thesis; ``subject``: folds by subject.
    overwrite : bool
        Replace an existing dataset folder of the same name (otherwise an error).
    """
    import shutil

    if split not in ("image", "subject"):
        raise DatasetError(f"split must be 'image' or 'subject', got {split!r}")
    cases = list(cases)
    if not cases:
        raise DatasetError("no cases to export")
    seen: dict[str, Case] = {}
    for c in cases:
        check_pair(np.asarray(c.image), np.asarray(c.mask), where=f"{c.source or c.case_id} ({c.case_id})")
        if c.case_id in seen:
            raise DatasetError(f"case {c.case_id} appears twice ({seen[c.case_id].source} and {c.source})")
        seen[c.case_id] = c
    dest = Path(out_dir) / dataset_folder_name(dataset_id, name)
    if dest.exists():
        if not overwrite:
            raise DatasetError(f"{dest} already exists (use --overwrite to replace it)")
        shutil.rmtree(dest)
    (dest / "imagesTr").mkdir(parents=True)
    (dest / "labelsTr").mkdir()
    for c in cases:
        _write_nifti(np.asarray(c.image), c.spacing_mm, dest / "imagesTr" / f"{c.case_id}_0000{FILE_ENDING}")
        _write_nifti(np.asarray(c.mask, dtype=np.uint8), c.spacing_mm, dest / "labelsTr" / f"{c.case_id}{FILE_ENDING}")
    dataset_json = {
        "channel_names": {"0": CHANNEL_NAME},
        "labels": dict(LABELS),
        "numTraining": len(cases),
        "file_ending": FILE_ENDING,
        "overwrite_image_reader_writer": "SimpleITKIO",
        "name": name,
        "description": "Femur masks on single-plane fluoroscopy frames, exported by `fluo segment dataset`",
        "subjects": sorted({c.subject for c in cases}),
    }
    (dest / "dataset.json").write_text(json.dumps(dataset_json, indent=2))
    ids = [c.case_id for c in cases]
    splits = (image_level_splits(ids, n_folds=n_folds) if split == "image"
              else subject_level_splits({c.case_id: c.subject for c in cases}, n_folds=n_folds))
    (dest / "splits_final.json").write_text(json.dumps(splits, indent=2))
    meta = {c.case_id: {"subject": c.subject, "trial": c.trial, "frame_index": c.frame_index,
                        "source": c.source, "rows": int(c.image.shape[0]), "cols": int(c.image.shape[1]),
                        "spacing_mm": list(c.spacing_mm)} for c in cases}
    (dest / "cases.json").write_text(json.dumps({"split": split, "cases": meta}, indent=2))
    return dest


# ---------------------------------------------------------------- CLI
def build_parser(prog: str = "fluo segment dataset") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=prog,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Export session frames and femur masks as an nnU-Net v2 raw dataset.",
        epilog=(
            "Labels come from phantom truth (truth/ of a `fluo phantom` session) unless --masks is given.\n"
            "Lab masks: a folder of NIfTI or PNG files named by acquisition frame number (0017.png,\n"
            "frame_17.nii.gz); non-zero = femur; give --masks once per session, in the same order.\n\n"
            "examples:\n"
            "  fluo segment dataset runs/ph/walk_s1 runs/ph/walk_s2 --out runs/nnunet/nnUNet_raw --id 501\n"
            "  fluo segment dataset lab/P001 lab/P002 --masks lab/P001/masks --masks lab/P002/masks \\\n"
            "      --out runs/nnunet/nnUNet_raw --id 527 --split subject\n"
            "then: fluo segment train runs/nnunet/nnUNet_raw/Dataset501_Femur --fold 0"
        ),
    )
    p.add_argument("sessions", nargs="+", help="session folders (session.yaml)")
    p.add_argument("--out", required=True, help="nnU-Net raw folder to write DatasetNNN_<name>/ into")
    p.add_argument("--id", type=int, required=True, dest="dataset_id", help="nnU-Net dataset id, 1..999")
    p.add_argument("--name", default="Femur", help="dataset name (default Femur)")
    p.add_argument("--masks", action="append", default=None,
                   help="folder of lab masks for a session (once per session, in order)")
    p.add_argument("--split", choices=("image", "subject"), default="image",
                   help="five folds over images (thesis, default) or over subjects")
    p.add_argument("--folds", type=int, default=5, help="number of folds (default 5)")
    p.add_argument("--every", type=int, default=1, help="keep every N-th frame (default 1: all)")
    p.add_argument("--max-frames", type=int, default=None, help="at most N frames per session")
    p.add_argument("--skip-empty", action="store_true",
                   help="skip frames whose mask is empty (femur out of view) instead of refusing them")
    p.add_argument("--overwrite", action="store_true", help="replace an existing dataset folder")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.masks is not None and len(args.masks) != len(args.sessions):
        raise DatasetError(
            f"--masks was given {len(args.masks)} times for {len(args.sessions)} sessions; give it once per session"
        )
    cases: list[Case] = []
    skipped: list[str] = []
    for i, s in enumerate(args.sessions):
        cases += cases_from_session(
            s, masks=None if args.masks is None else args.masks[i], every=args.every,
            max_frames=args.max_frames, skip_empty=args.skip_empty, skipped=skipped,
        )
    dest = export_dataset(cases, args.out, dataset_id=args.dataset_id, name=args.name, split=args.split,
                          n_folds=args.folds, overwrite=args.overwrite)
    subjects = sorted({c.subject for c in cases})
    print(f"wrote {dest}: {len(cases)} cases from {len(subjects)} subject(s) ({', '.join(subjects)}), "
          f"{args.split}-level folds")
    for s in skipped:
        print(f"skipped (empty mask): {s}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
