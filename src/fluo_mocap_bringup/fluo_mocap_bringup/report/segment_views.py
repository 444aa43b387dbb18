"""Overlays of the best, median and worst segmented frames for the report (thesis Fig. 3.8 analogue).

``fluo eval segment`` ranks the frames (its ``per_frame`` Dice, :func:`.build.segment_extremes`); this module
draws those three frames: the fluoroscopy frame (the session's DICOM), the femur mask the graph's
segmentation node published for it (``/segment/mask`` of the run's recording) in green, and the phantom's
true outline in magenta. The true masks are read in :func:`_truth_for_comparison` only, and only drawn
beside the estimate. The graph's mask is the one shown because it is what the run produced; the Dice in
the titles is the evaluation's (the same method when the graph and the evaluation both ran the classical
baseline; the caption says which).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from fluo_mocap_bringup.report.build import segment_extremes

__all__ = ["graph_masks", "overlay_rgb", "write_segment_views"]

#: File name of the figure (``FIGURES`` in :mod:`.build` captions it).
FIGURE_NAME = "segment_extremes.png"
#: Height of a panel's title bar, px.
_TITLE_PX = 30


def graph_masks(bag: str | Path, indices: Sequence[int]) -> dict[int, np.ndarray]:
    """``/segment/mask`` of a recording by acquisition index
    (:func:`fluo_common.io.recorded.segment_masks_from_bag`).

    Parameters
    ----------
    bag : str or Path
        An MCAP file recorded by ``fluo run --record``.
    indices : sequence of int
        The acquisition indices wanted; others are skipped.

    Returns
    -------
    dict of int -> ndarray of bool, shape (rows, cols)
    """
    from fluo_common.io.recorded import segment_masks_from_bag

    return segment_masks_from_bag(bag, indices)


def _truth_for_comparison(session_dir: Path, indices: Sequence[int]) -> dict[int, np.ndarray]:
    """The true femur masks of ``indices`` (acquisition indices): the only truth this module reads."""
    from fluo_common.truth import load_truth

    truth = load_truth(session_dir)
    pos = {int(a): i for i, a in enumerate(np.asarray(truth.frame_indices, dtype=int))}
    return {int(a): np.asarray(truth.mask(pos[int(a)]), bool) for a in indices if int(a) in pos}


def _outline(mask: np.ndarray) -> np.ndarray:
    m = np.asarray(mask, bool)
    inner = m.copy()
    inner[1:, :] &= m[:-1, :]
    inner[:-1, :] &= m[1:, :]
    inner[:, 1:] &= m[:, :-1]
    inner[:, :-1] &= m[:, 1:]
    return m & ~inner


def overlay_rgb(image: np.ndarray, mask: np.ndarray | None, reference: np.ndarray | None) -> np.ndarray:
    """A display image: the frame in grey (1-99 % window), ``mask`` tinted green, ``reference``'s outline magenta.

    Parameters
    ----------
    image : ndarray, shape (rows, cols)
    mask, reference : ndarray of bool, shape (rows, cols), or None
        The estimate and the mask it is compared with (the true one).

    Returns
    -------
    ndarray of uint8, shape (rows, cols, 3)
    """
    a = np.asarray(image, float)
    lo, hi = np.percentile(a, [1, 99])
    g = np.clip((a - lo) / max(hi - lo, 1e-9), 0, 1) * 255
    rgb = np.repeat(g[..., None], 3, axis=2)
    if mask is not None and mask.shape == a.shape:
        rgb[mask] = 0.55 * rgb[mask] + 0.45 * np.array([0, 255, 0])
    if reference is not None and reference.shape == a.shape:
        rgb[_outline(reference)] = (255, 0, 255)
    return rgb.astype(np.uint8)


def write_segment_views(session_dir: str | Path, eval_json: Mapping, bag: str | Path, out_dir: str | Path, *,
                        scale: int = 2) -> Path | None:
    """Draw the best, median and worst frames side by side into ``out_dir/segment_extremes.png``.

    Parameters
    ----------
    session_dir : str or Path
        The evaluated phantom session.
    eval_json : dict
        ``fluo eval segment --json`` (``model`` None: ranked by the baseline's Dice).
    bag : str or Path
        The run's recording (its ``/segment/mask``).
    out_dir : str or Path
    scale : int
        Pixel upscale of the panels.

    Returns
    -------
    Path or None
        The figure; None when no frame has a score.
    """
    from PIL import Image, ImageDraw, ImageFont

    from fluo_common.io.dicom import read_fluoro
    from fluo_common.session import load_session

    key = "dice" if eval_json.get("model") else "baseline_dice"
    ext = segment_extremes(eval_json.get("per_frame") or [], key)
    if not ext:
        return None
    session = load_session(session_dir)
    series = read_fluoro(session.fluoro_path)
    pos = {int(a): i for i, a in enumerate(np.asarray(series.acquisition_indices, dtype=int))}
    idx = [int(r["frame_index"]) for r in ext.values()]
    masks = graph_masks(bag, idx)
    true_masks = _truth_for_comparison(Path(session_dir), idx) if session.has_truth else {}
    font = ImageFont.load_default(size=_TITLE_PX - 10)
    panels = []
    for label, row in ext.items():
        a = int(row["frame_index"])
        img = Image.fromarray(overlay_rgb(series.frame(pos[a]), masks.get(a), true_masks.get(a)))
        img = img.resize((img.width * scale, img.height * scale), Image.NEAREST)
        canvas = Image.new("RGB", (img.width, img.height + _TITLE_PX), "white")
        canvas.paste(img, (0, _TITLE_PX))
        note = "" if a in masks else " (no graph mask)"
        ImageDraw.Draw(canvas).text((6, 5), f"{label}: frame {a}, Dice {float(row[key]):.3f}{note}", fill="black",
                                    font=font)
        panels.append(canvas)
    fig = Image.new("RGB", (sum(p.width for p in panels) + 8 * (len(panels) - 1), max(p.height for p in panels)),
                    "white")
    x = 0
    for p in panels:
        fig.paste(p, (x, 0))
        x += p.width + 8
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    fig.save(out / FIGURE_NAME)
    return out / FIGURE_NAME
