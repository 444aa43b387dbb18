"""Ground truth of a phantom session (``truth/``); only evaluation tools and tests may read it.

Files (formats documented in ``bags/README.md``):

* ``truth/truth.json``: scalars and small arrays: ``kind``, ``seed``, ``intrinsics`` (true: fx_px,
  fy_px, cx_px, cy_px, width_px, height_px), ``sid_true_mm``, ``sid_nominal_mm``,
  ``T_cam_from_mocap`` (4x4, mm), ``clock_offset_ms``, ``clock_drift_ppm``, ``pulse_latency_ms``,
  ``pulse_jitter_ms``, ``fluoro_t0_ns``, ``extras`` (kind-specific).
* ``truth/frames.npz``: per written fluoroscopy frame (position i = the i-th frame in acquisition
  order, as the readers return them): ``exposure_times_ns`` (F,) int64 true exposure instant on the
  MoCap clock, ``frame_indices`` (F,) acquisition indices, ``fluoro_times_ns`` (F,) the fluoroscope
  clock stamps written to DICOM, ``pulse_for_frame`` (F,) index into the C3D pulse list (-1: pulse
  dropped), ``T_cam_from_bone`` (F, 4, 4), ``pose6`` (F, 6) (Pose6.as_array: rad, mm;
  Euler order in ``info['pose6_euler_order']``, ZXY since issue 14, z-y-x before: compare with
  ``T_cam_from_bone``, which has no order); and for all
  acquired exposures ``all_exposure_times_ns`` (K,), ``all_pulse_for_exposure`` (K,); the pulse list
  ``pulse_times_ns`` (P,) (true 50 % rising edges) and ``spurious_pulses`` (indices into it).
* ``truth/markers.npz``: ``labels`` (N,) prefix-free, ``mocap_times_ns`` (M,), ``true_mm`` (M, N, 3)
  marker centres rigidly attached to their segment (no STA, no noise: what a perfect marker would
  report), ``skin_mm`` (M, N, 3) the physical marker positions including STA (no noise, no gaps),
  ``exposure_skin_mm`` (F, N, 3) physical positions at the exposure instants (rendered as beads).
* ``truth/masks.npz``: ``packed`` = ``np.packbits(masks, axis=-1)`` of (F, rows, cols) bool, ``shape``.
  A pixel is in the mask when at least half its area sees the target femur (its whole silhouette,
  shaft included, not only the part in the NIfTI).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fluo_common.camera import Intrinsics
from fluo_common.transforms import RigidTransform

__all__ = ["Truth", "load_truth", "save_truth"]


@dataclass
class Truth:
    """The truth of one session (see the module docstring for each field)."""

    root: Path
    kind: str
    exposure_times_ns: np.ndarray
    frame_indices: np.ndarray
    fluoro_times_ns: np.ndarray
    pulse_for_frame: np.ndarray
    spurious_pulses: np.ndarray
    pulse_times_ns: np.ndarray
    all_exposure_times_ns: np.ndarray
    T_cam_from_bone: np.ndarray
    pose6: np.ndarray
    intrinsics: Intrinsics
    T_cam_from_mocap: RigidTransform
    marker_labels: list[str]
    mocap_times_ns: np.ndarray
    markers_true: np.ndarray
    markers_skin: np.ndarray
    exposure_skin_mm: np.ndarray
    clock_offset_ms: float
    clock_drift_ppm: float
    sid_true_mm: float
    sid_nominal_mm: float
    info: dict[str, Any] = field(default_factory=dict)
    #: (N, 4, 4) from the femur mesh file's own coordinates to ``cam`` (mirror and scale included),
    #: when the phantom rendered a mesh femur; None otherwise
    T_cam_from_mesh: np.ndarray | None = None
    _masks: np.ndarray | None = field(default=None, repr=False)

    @property
    def extras(self) -> dict[str, Any]:
        return self.info.get("extras", {})

    @property
    def markers_true_mm(self) -> dict[str, np.ndarray]:
        """label -> (M, 3) true marker centres without STA at the MoCap frames."""
        return {lab: self.markers_true[:, j] for j, lab in enumerate(self.marker_labels)}

    @property
    def markers_skin_mm(self) -> dict[str, np.ndarray]:
        return {lab: self.markers_skin[:, j] for j, lab in enumerate(self.marker_labels)}

    def _load_masks(self) -> np.ndarray:
        if self._masks is None:
            p = self.root / "masks.npz"
            if not p.is_file():
                raise FileNotFoundError(f"{p}: no masks in this truth (kind {self.kind})")
            with np.load(p) as z:
                shape = tuple(int(s) for s in z["shape"])
                self._masks = np.unpackbits(z["packed"], axis=-1, count=shape[-1]).astype(bool).reshape(shape)
        return self._masks

    def mask(self, i: int) -> np.ndarray:
        """True femur mask (rows, cols) bool of the i-th written frame."""
        return self._load_masks()[i]

    def frame_position(self, acquisition_index: int) -> int:
        """Position i of the frame with this acquisition index (KeyError if it was dropped)."""
        hits = np.flatnonzero(self.frame_indices == acquisition_index)
        if hits.size == 0:
            raise KeyError(f"acquisition index {acquisition_index} was not written (dropped frame)")
        return int(hits[0])

    def T_cam_from_bone_at(self, i: int) -> RigidTransform:
        return RigidTransform.from_matrix(self.T_cam_from_bone[i], to_frame="cam", from_frame="bone")


def save_truth(root: Path, *, info: dict[str, Any], frames: dict[str, np.ndarray], markers: dict[str, np.ndarray],
               masks: np.ndarray | None) -> None:
    """Write ``truth/`` (see module docstring)."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    (root / "truth.json").write_text(json.dumps(info, indent=1, default=_json_default))
    np.savez_compressed(root / "frames.npz", **frames)
    np.savez_compressed(root / "markers.npz", **markers)
    if masks is not None:
        np.savez_compressed(root / "masks.npz", packed=np.packbits(masks, axis=-1),
                            shape=np.array(masks.shape, np.int64))


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.integer | np.floating):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"cannot serialise {type(o).__name__}")


def load_truth(session_dir: str | Path) -> Truth:
    """Read ``<session_dir>/truth``; OSError naming the file if something is missing."""
    session_dir = Path(session_dir)
    root = session_dir / "truth" if (session_dir / "truth").is_dir() else session_dir
    p = root / "truth.json"
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no phantom truth here (only phantom sessions have truth/)")
    info = json.loads(p.read_text())
    with np.load(root / "frames.npz") as z:
        fr = {k: z[k] for k in z.files}
    with np.load(root / "markers.npz") as z:
        mk = {k: z[k] for k in z.files}
    K = info["intrinsics"]
    intr = Intrinsics(K["fx_px"], K["fy_px"], K["cx_px"], K["cy_px"], int(K["width_px"]), int(K["height_px"]))
    T = RigidTransform.from_matrix(np.asarray(info["T_cam_from_mocap"]), to_frame="cam", from_frame="mocap")
    return Truth(
        root=root, kind=info["kind"],
        exposure_times_ns=fr["exposure_times_ns"].astype(np.int64), frame_indices=fr["frame_indices"].astype(int),
        fluoro_times_ns=fr["fluoro_times_ns"].astype(np.int64), pulse_for_frame=fr["pulse_for_frame"].astype(int),
        spurious_pulses=fr["spurious_pulses"].astype(int), pulse_times_ns=fr["pulse_times_ns"].astype(np.int64),
        all_exposure_times_ns=fr["all_exposure_times_ns"].astype(np.int64),
        T_cam_from_bone=fr["T_cam_from_bone"], pose6=fr["pose6"], intrinsics=intr, T_cam_from_mocap=T,
        marker_labels=[str(s) for s in mk["labels"]], mocap_times_ns=mk["mocap_times_ns"].astype(np.int64),
        markers_true=mk["true_mm"], markers_skin=mk["skin_mm"], exposure_skin_mm=mk["exposure_skin_mm"],
        clock_offset_ms=float(info["clock_offset_ms"]), clock_drift_ppm=float(info["clock_drift_ppm"]),
        sid_true_mm=float(info["sid_true_mm"]), sid_nominal_mm=float(info["sid_nominal_mm"]), info=info,
        T_cam_from_mesh=fr.get("T_cam_from_mesh"),
    )
