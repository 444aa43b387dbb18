"""The calibration box session: a rigid PMMA box with 12 markers, imaged once (thesis 2.1.3).

The box (240 x depth x 240 mm, 5 mm PMMA walls) stands at the aim point with its depth along the
beam, turned by a seeded 5-15 deg about the vertical. Six markers sit on the face towards the source
and six on the far face (centres 7 mm off the surfaces; each with a radio-opaque bead at its centre),
so the point set is non-coplanar by ``depth + 14`` mm: 64 mm for the shallow thesis box (default
``--box-depth-mm 50``), 164 mm for ``--box-depth-mm 150``.

The session holds what a lab would: ``trial.c3d`` (2-``--seconds`` of static box markers plus the
tube cluster), one DICOM frame, one exposure pulse, and ``annotations.csv``: the 2D marker centres a
human clicked (``label,u_px,v_px``, pixels of the stored image, noise sigma 1 px at full resolution
(0.32 mm), at least 0.3 px), referenced as ``files.annotations`` in session.yaml. The exact
projections are in truth (``extras.box_uv_exact_px``).
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from fluo_common.camera import Intrinsics, project_points
from fluo_common.transforms import RigidTransform
from fluo_mocap_bringup.phantom import lab
from fluo_mocap_bringup.phantom.anatomy import Primitive
from fluo_mocap_bringup.phantom.markers import MARKER_RADIUS_MM, MarkerSpec
from fluo_mocap_bringup.phantom.scene import Scene

__all__ = ["BOX_FACE_XZ_MM", "box_scene", "write_annotations"]

BOX_PREFIX = "CalBox:"
#: (face, x, z) of the 12 markers in the box frame: face -1 = towards the source, +1 = far face.
BOX_FACE_XZ_MM = [
    (-1, -92.0, -88.0), (-1, 4.0, -97.0), (-1, 86.0, -78.0), (-1, -96.0, 12.0), (-1, 58.0, 34.0), (-1, -22.0, 93.0),
    (1, -71.0, -62.0), (1, 94.0, -18.0), (1, 12.0, 22.0), (1, -99.0, 74.0), (1, 69.0, 96.0), (1, 36.0, -101.0),
]


def box_scene(cfg, rng: np.random.Generator, aim: np.ndarray, T_cam_from_mocap: RigidTransform | None):
    if T_cam_from_mocap is None:
        src = cfg.source_distance_mm or lab.DEFAULT_SOURCE_DISTANCE_MM[cfg.view]
        T_cam_from_mocap = lab.camera_pose(cfg.view, leg_side=cfg.side, aim_mocap_mm=aim, source_distance_mm=src,
                                           rng=np.random.default_rng([cfg.seed, 17]))
    R_mocap_from_cam = T_cam_from_mocap.inverse().R
    yaw = np.radians(rng.uniform(5, 15) * rng.choice([-1, 1]))
    tilt = Rotation.from_rotvec(np.radians(rng.normal(0, 2.0, 3))).as_matrix()
    R_box = tilt @ Rotation.from_rotvec([0, 0, yaw]).as_matrix() @ R_mocap_from_cam  # box axes ~ camera axes
    T_mocap_from_box = np.eye(4)
    T_mocap_from_box[:3, :3] = R_box
    T_mocap_from_box[:3, 3] = aim + rng.normal(0, 10.0, 3)
    half = np.array([120.0, cfg.box_depth_mm / 2, 120.0])
    prims = [Primitive("cuboid", "box", "pmma", "pmma", np.zeros(3), half),
             Primitive("cuboid", "box", "pmma_inner", "pmma_inner", np.zeros(3), half - 5.0)]
    specs = []
    labels = []
    pos_box = []
    for n, (face, x, z) in enumerate(BOX_FACE_XZ_MM, start=1):
        p = np.array([x, face * (half[1] + MARKER_RADIUS_MM), z])
        lab_ = f"B{n:02d}"
        specs.append(MarkerSpec(lab_, "box", p))
        labels.append(lab_)
        pos_box.append(p)

    def poses(t):
        return {"box": np.broadcast_to(T_mocap_from_box, (np.size(t), 4, 4))}

    def render_items(t):
        return [(p, T_mocap_from_box) for p in prims]

    extras = {"box_marker_labels": labels, "box_depth_mm": cfg.box_depth_mm, "T_mocap_from_box": T_mocap_from_box,
              "box_markers_box_mm": np.array(pos_box), "annotations_path": "annotations.csv",
              "box_half_size_mm": half}
    return Scene(specs=specs, prefixes=[BOX_PREFIX] * len(specs), poses=poses, drivers=None,
                 render_items=render_items, bead_labels=set(labels), aim_mocap_mm=np.asarray(aim, float),
                 trial="box01", extras=extras, n_exposures=1, ideal=False)


def write_annotations(out: Path, scene, intr: Intrinsics, exposure_positions_mm: np.ndarray, labels: list[str],
                      rng: np.random.Generator, *, scale: float) -> Path:
    """``annotations.csv``: clicked marker centres with human noise; exact ones go to truth extras."""
    import json

    truth_json = Path(out) / "truth" / "truth.json"
    info = json.loads(truth_json.read_text()) if truth_json.is_file() else None
    T = np.asarray(info["T_cam_from_mocap"]) if info else None
    idx = [labels.index(b) for b in scene.extras["box_marker_labels"]]
    pts = exposure_positions_mm[idx]
    T_cam = RigidTransform.from_matrix(T, to_frame="cam", from_frame="mocap")
    uv = project_points(pts, intr, T_cam)
    sigma = max(0.3, 1.0 * scale)
    noisy = uv + rng.normal(0.0, sigma, uv.shape)
    path = Path(out) / "annotations.csv"
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["label", "u_px", "v_px"])
        for lab_, (u, v) in zip(scene.extras["box_marker_labels"], noisy, strict=True):
            if 0 <= u < intr.width_px and 0 <= v < intr.height_px:
                w.writerow([lab_, f"{u:.2f}", f"{v:.2f}"])
    if info is not None:
        info["extras"]["box_uv_exact_px"] = uv.tolist()
        info["extras"]["annotation_sigma_px"] = sigma
        truth_json.write_text(json.dumps(info, indent=1))
    return path
