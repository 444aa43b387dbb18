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

:func:`cases_from_series` takes the frames and masks as data; ``fluo segment dataset``
(:mod:`fluo_segment.cli`) reads the session, its DICOM, its truth or the lab's mask files.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = [
    "Case",
    "DatasetError",
    "cases_from_series",
    "check_pair",
    "dataset_folder_name",
    "export_dataset",
    "image_level_splits",
    "make_case_id",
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


# ---------------------------------------------------------------- checks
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
def cases_from_series(
    session,
    series,
    *,
    truth=None,
    masks: Mapping[int, np.ndarray] | None = None,
    mask_sources: Mapping[int, str] | None = None,
    every: int = 1,
    max_frames: int | None = None,
    skip_empty: bool = False,
    skipped: list[str] | None = None,
) -> list[Case]:
    """Cases of one session: its fluoroscopy frames with phantom-truth or lab masks.

    The caller reads the files (``fluo segment dataset``: :func:`fluo_segment.cli.cases_from_session`).

    Parameters
    ----------
    session : fluo_common.session.Session
        Subject, trial, pixel spacing; its paths name the files in messages.
    series : fluo_common.io.dicom.FluoroSeries
        The session's frames (``acquisition_indices``, ``frame(p)``).
    truth : fluo_common.truth.Truth, optional
        Phantom truth (``frame_indices``, ``mask(i)``): used when ``masks`` is None.
    masks : dict acquisition index -> ndarray (rows, cols), optional
        Lab masks (non-zero = femur); only these frames are exported, as a lab annotates a few.
    mask_sources : dict acquisition index -> str, optional
        Where each lab mask came from (its file), for messages.
    every : int
        Keep every ``every``-th frame (by position in acquisition order).
    max_frames : int, optional
        At most this many frames (spread evenly over the kept ones).
    skip_empty : bool
        Skip frames whose mask is empty (femur out of view) instead of refusing them; the skipped
        frames are appended to ``skipped``.

    Raises
    ------
    DatasetError
        Neither masks nor truth, masks of frames the series lacks, a mismatched or empty mask (the
        message names the file and the frame).
    """
    acq = np.asarray(series.acquisition_indices, dtype=int)
    if every < 1:
        raise DatasetError(f"--every must be >= 1, got {every}")
    positions = list(range(0, series.n_frames, every))
    if max_frames is not None and len(positions) > max_frames:
        pick = np.linspace(0, len(positions) - 1, max_frames).round().astype(int)
        positions = [positions[i] for i in sorted(set(pick.tolist()))]

    if masks is not None:
        sources = dict(mask_sources or {})
        unknown = sorted(set(masks) - set(acq.tolist()))
        if unknown:
            where = sources.get(unknown[0], "lab masks")
            raise DatasetError(
                f"{where}: masks for frames {unknown} that {session.fluoro_path} does not have"
            )
        pos_of = {int(a): p for p, a in enumerate(acq)}
        positions = [pos_of[i] for i in sorted(masks)]
        get_mask = lambda p: np.asarray(masks[int(acq[p])]) != 0  # noqa: E731
        where_mask = lambda p: sources.get(int(acq[p]), f"lab mask of frame {int(acq[p])}")  # noqa: E731
    else:
        if truth is None:
            raise DatasetError(
                f"{session.root}: no truth/ folder (not a phantom session); give the lab masks with --masks"
            )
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
