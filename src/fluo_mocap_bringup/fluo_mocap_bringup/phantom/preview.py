"""``preview.png``: one fluoroscopy frame with the true femur outline and the projected markers.

Drawn on the stored frame (window: 1st-99.5th percentile): the true femur mask boundary in green,
every marker's true physical position (truth ``exposure_skin_mm``) projected with the true camera as
a red circle with its label. Use it to eyeball that truth and image agree.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fluo_common.camera import project_points

__all__ = ["render_preview", "write_preview"]


def render_preview(img: np.ndarray, *, mask: np.ndarray | None, uv: np.ndarray, labels: list[str]) -> np.ndarray:
    """BGR uint8 overlay image (linear window over the frame's full range, so bone stays grey)."""
    import cv2

    lo, hi = float(img.min()) - 150.0, float(img.max())
    g = np.clip((img.astype(np.float32) - lo) / max(hi - lo, 1.0) * 255.0, 0, 255).astype(np.uint8)
    out = cv2.cvtColor(g, cv2.COLOR_GRAY2BGR)
    scale = max(1, round(img.shape[1] / 400))
    if mask is not None and mask.any():
        contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(out, contours, -1, (60, 220, 60), max(1, scale // 2))
    h, w = img.shape
    for (u, v), lab in zip(uv, labels, strict=True):
        if not (np.isfinite(u) and np.isfinite(v)) or not (-20 <= u < w + 20 and -20 <= v < h + 20):
            continue
        c = (round(u), round(v))
        cv2.circle(out, c, 4 * scale, (40, 40, 255), max(1, scale // 2))
        cv2.putText(out, lab, (c[0] + 5 * scale, c[1] - 3 * scale), cv2.FONT_HERSHEY_SIMPLEX, 0.3 * scale,
                    (40, 40, 255), max(1, scale // 2), cv2.LINE_AA)
    return out


def write_preview(session_dir: Path, i: int, img: np.ndarray, path: Path | None = None) -> Path:
    """Write the overlay of written frame ``i`` (``img``) to ``<session>/preview.png``."""
    import cv2

    from fluo_common.truth import load_truth

    truth = load_truth(session_dir)
    try:
        mask = truth.mask(i)
    except FileNotFoundError:
        mask = None
    uv = project_points(truth.exposure_skin_mm[i], truth.intrinsics, truth.T_cam_from_mocap)
    shown = set(truth.info.get("rendered_markers", truth.marker_labels))
    keep = [j for j, lab in enumerate(truth.marker_labels) if lab in shown]
    out = render_preview(img, mask=mask, uv=uv[keep], labels=[truth.marker_labels[j] for j in keep])
    path = Path(path) if path else Path(session_dir) / "preview.png"
    cv2.imwrite(str(path), out)
    return path
