"""Assemble a phantom session: scene -> MoCap, pulses, fluoroscopy, bone model, truth, session.yaml.

A *scene* (walk here, :mod:`.box`, :mod:`.pendulum`) supplies the markers, the segment poses as
functions of MoCap time, the primitives and closed meshes to render and the aim point; this module owns
the clocks, the C3D / DICOM / NIfTI writing and the truth, identically for every kind.

Realism (issue 12; ``--difficulty``, :data:`.config.PRESETS`): the walk's femur is the TLEM2 mesh where
the shared data has it (:mod:`.femur`, rendered by :mod:`.meshray`), else the procedural one, said in
``truth.json``; each frame integrates its exposure window (:func:`_blur_samples`); the detector has an
intensifier field, automatic exposure (:mod:`.detector`) and a principal point off the image centre; the
walk has cables (:mod:`.clutter`) and both legs. Every truth quantity comes from the phantom's own code.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from fluo_common.camera import Intrinsics
from fluo_common.constants import NS_PER_S
from fluo_common.transforms import Pose6, RigidTransform
from fluo_common.truth import save_truth
from fluo_mocap_bringup.phantom import lab
from fluo_mocap_bringup.phantom.anatomy import Primitive, build_leg
from fluo_mocap_bringup.phantom.bone import (
    HU,
    build_bone_model,
    epicondyle_landmarks,
    write_bone_mesh,
    write_nifti,
)
from fluo_mocap_bringup.phantom.box import box_scene, write_annotations
from fluo_mocap_bringup.phantom.clutter import lab_cables, thigh_leads
from fluo_mocap_bringup.phantom.config import PhantomConfig, count_of
from fluo_mocap_bringup.phantom.detector import AutoExposure, IntensifierField
from fluo_mocap_bringup.phantom.femur import FEMUR_MESH_NAME, default_femur_mesh, load_femur
from fluo_mocap_bringup.phantom.gait import make_gait
from fluo_mocap_bringup.phantom.markers import (
    BEAD_RADIUS_MM,
    TUBE_LABELS,
    TUBE_MARKERS_CAM_MM,
    MarkerSpec,
    cgm25_markers,
    ideal_femur_markers,
    occlusion_mask,
    trajectories,
)
from fluo_mocap_bringup.phantom.meshray import mesh_path_lengths
from fluo_mocap_bringup.phantom.pendulum import pendulum_scene
from fluo_mocap_bringup.phantom.scene import Scene
from fluo_mocap_bringup.phantom.writers import write_c3d, write_dicom_frame, write_session_yaml
from fluo_mocap_bringup.phantom.xray import detector_image, line_integral, render_paths

__all__ = ["GenerationReport", "generate", "subject_pseudonym", "walk_aim", "walk_scene"]

PULSE_CHANNEL = "XRAY_SYNC"
TUBE_PREFIX = "XRayTube:"
SESSION_EPOCH_NS = 1_710_410_400_000_000_000  # 2024-03-14 10:00:00 UTC: the study's (fake) date


@dataclass
class GenerationReport:
    out: Path
    n_frames: int
    n_pulses: int
    seconds_elapsed: float
    preview: Path | None = None
    files: dict[str, Path] = field(default_factory=dict)


def subject_pseudonym(seed: int) -> str:
    return f"P{(seed * 7919 + 101) % 900 + 100:03d}"


# ---------------------------------------------------------------------------------------------- walk
_FEMUR_CACHE: dict[tuple, Any] = {}
#: The TLEM2 femur (414 mm long, epicondylar width 83 mm) times this and the subject size (0.92-1.08):
#: 390-460 mm and 79-92 mm, within the adult ranges of PHANTOM-FACTS.md.
MESH_SCALE = 1.03


def femur_source(cfg: PhantomConfig) -> tuple[Path | None, str]:
    """The femur mesh a walk renders and why: ``(path, reason)``; path None means procedural."""
    if cfg.femur == "procedural":
        return None, "procedural femur requested (difficulty easy or --femur procedural)"
    if cfg.femur_mesh:
        p = Path(cfg.femur_mesh)
        if not p.is_file():
            raise ValueError(f"--femur-mesh {p}: no such file")
        return p, "--femur-mesh"
    p = default_femur_mesh()
    if p is None:
        return None, (f"shared data absent: {FEMUR_MESH_NAME} not found (set FLUO_SHARED_DATA); "
                      "procedural femur instead")
    return p, "shared data"


def _femur(path: Path, side: int, size: float):
    key = (str(path), side, round(size, 9))
    if key not in _FEMUR_CACHE:
        _FEMUR_CACHE[key] = load_femur(path, side=side, scale=size)
    return _FEMUR_CACHE[key]


def _walk_subject(cfg: PhantomConfig, rng: np.random.Generator):
    size = float(np.clip(rng.normal(1.0, 0.04), 0.92, 1.08))
    mesh_path, _ = femur_source(cfg) if cfg.kind == "walk" else (None, "")
    legs = {}
    for side, sgn in (("L", -1), ("R", 1)):
        fm = _femur(mesh_path, sgn, MESH_SCALE * size) if mesh_path is not None else None
        legs[side] = build_leg(side=sgn, scale=size, group_prefix="" if cfg.prefix == side else "contra_",
                               femur_mesh=fm, thigh_tilt_deg=cfg.thigh_tilt_deg)
    # hip to ankle plus the ankle's height above the belt (900 mm x size for the procedural leg)
    leg_length = legs["L"].femur_length_mm + legs["L"].tibia_length_mm + 70.0 * size
    gait = make_gait(rng, leg_length_mm=leg_length)
    return size, legs, gait


def _knee_aim(gait, leg) -> np.ndarray:
    """Mean knee centre of the target leg over two strides, raised 40 mm (the distal femur fills the view)."""
    ts = np.linspace(0, 2.0 / gait.stride_hz, 64)
    knee = gait.leg(ts, leg).femur[:, :3, 3].mean(axis=0)
    return knee + np.array([0.0, 0.0, 40.0])


def walk_aim(cfg: PhantomConfig) -> np.ndarray:
    """The aim point a walk session with this config and seed will use (for its companion sessions)."""
    _, legs, gait = _walk_subject(cfg, np.random.default_rng(cfg.seed))
    return _knee_aim(gait, legs[cfg.prefix])


def walk_scene(cfg: PhantomConfig, rng: np.random.Generator, out: Path) -> tuple[Scene, dict[str, Any]]:
    """Treadmill walking with the CGM2.5 marker set and the femur model written to ``out/bone``."""
    size, legs, gait = _walk_subject(cfg, rng)
    tgt = cfg.prefix
    _, mesh_reason = femur_source(cfg)
    model = build_bone_model(legs[tgt], voxel_mm=cfg.voxel_mm, model_error_mm=cfg.model_error_mm,
                             tilt_deg=cfg.volume_tilt_deg, rng=np.random.default_rng([cfg.seed, 31]))
    files = {"bone": write_nifti(model, out / "bone" / "femur.nii.gz")}
    mesh_centre = None
    for old in ("femur_ct.nii.gz", "femur.stl"):
        (out / "bone" / old).unlink(missing_ok=True)
    if model.ct is not None:
        files["bone_ct"] = write_nifti(model, out / "bone" / "femur_ct.nii.gz", ct=True)
        files["bone_mesh"], mesh_centre = write_bone_mesh(model, out / "bone" / "femur.stl")
    p_med, p_lat = epicondyle_landmarks(model.data, model.voxel_mm, side=cfg.side)
    T_femur_from_bone = model.T_femur_from_bone
    ideal = None
    if cfg.ideal_markers:
        ib = ideal_femur_markers(p_med, p_lat, femur_length_mm=legs[tgt].femur_length_mm)
        ideal = {k: T_femur_from_bone[:3, :3] @ v + T_femur_from_bone[:3, 3] for k, v in ib.items()}
    specs = cgm25_markers(legs, rng=rng, sta_mm=0.0 if cfg.ideal_markers else cfg.sta_mm,
                          asis_width_mm=gait.asis_width_mm, ideal_target=ideal, target=tgt,
                          sta_rigid=cfg.sta_rigid, knee_axis_sd_mm=cfg.knee_axis_sd_mm,
                          placement_sd_mm=cfg.placement_sd_mm,
                          skin_lateral_mm=cfg.skin_lateral_mm, skin_medial_mm=cfg.skin_medial_mm)

    def poses(t):
        d = {"pelvis": gait.pelvis(t)}
        for side in ("L", "R"):
            sp = gait.leg(t, legs[side])
            for seg in ("femur", "tibia", "patella", "foot"):
                d[f"{side}.{seg}"] = sp.of(seg)
        return d

    def drivers(t):
        out_ = {"knee": {}, "hip": {}, "phase": {}}
        for side in ("L", "R"):
            sp = gait.leg(t, legs[side])
            out_["knee"][side] = sp.knee_flexion_deg
            out_["hip"][side] = sp.hip_flexion_deg
            out_["phase"][side] = sp.phase
        return out_

    render_sides = ("L", "R") if cfg.both_legs else (tgt,)
    clutter: list[tuple[str, Primitive]] = []
    if cfg.clutter:
        c_rng = np.random.default_rng([cfg.seed, 37])
        a = legs[tgt]
        z_mid = 0.5 * a.femur_length_mm
        skin_lat = a.thigh_skin_mm(z_mid, np.array([a.side, 0.0, 0.0]))
        skin_ant = a.thigh_skin_mm(z_mid, np.array([0.0, 1.0, 0.0]))
        for p in thigh_leads(c_rng, side=a.side, femur_length_mm=a.femur_length_mm, skin_lateral_mm=skin_lat,
                             skin_anterior_mm=skin_ant):
            clutter.append((f"{tgt}.femur", p))
        for p in lab_cables(c_rng, aim_mocap_mm=_knee_aim(gait, legs[tgt]), leg_side=legs[tgt].side):
            clutter.append(("lab", p))

    def render_items(t):
        d = poses(np.array([t]))
        items = []
        for side in render_sides:
            for p in legs[side].primitives:
                items.append((p, d[f"{side}.{p.segment}"][0]))
        for seg, p in clutter:
            items.append((p, np.eye(4) if seg == "lab" else d[seg][0]))
        return items

    def render_meshes(t):
        d = poses(np.array([t]))
        return [(solid, d[f"{side}.{solid.segment}"][0]) for side in render_sides
                for solid in legs[side].femur_solids()]

    def T_mocap_from_bone(t):
        return poses(np.asarray(t))[f"{tgt}.femur"] @ T_femur_from_bone

    def T_mocap_from_femur(t):
        return poses(np.asarray(t))[f"{tgt}.femur"]

    aim = _knee_aim(gait, legs[tgt])
    bead = {s.label for s in specs if s.label[0] in render_sides and s.segment != "pelvis"}

    def fz(t):
        f = {}
        for side in ("L", "R"):
            ph = np.mod(gait.leg(t, legs[side]).phase, 1.0)
            stance = ph < 0.6
            x = ph / 0.6
            bw = 750.0 * size
            f[side] = np.where(stance, bw * (1.05 * np.sin(np.pi * x) + 0.15 * np.sin(3 * np.pi * x)), 0.0)
        return f

    fm = legs[tgt].femur_mesh
    bone_source = ({"kind": "mesh", "file": fm.path.name, "sha256": fm.sha256, "why": mesh_reason,
                    "scale": MESH_SCALE * size, "mirrored": cfg.leg == "left",
                    "T_femur_from_mesh": fm.T_femur_from_mesh} if fm is not None
                   else {"kind": "procedural", "why": mesh_reason})
    bone_files = {k: f"bone/{Path(v).name}" for k, v in files.items()}
    extras = {
        "target_leg": cfg.leg,
        "bone_path": "bone/femur.nii.gz",
        "bone_source": bone_source,
        "bone_model": {"files": bone_files, "source": model.source, "model_error_mm": cfg.model_error_mm,
                       "model_error_rms_mm": model.model_error_rms_mm, "tilt_deg": model.tilt_deg,
                       "hu": dict(HU) if model.ct is not None else None,
                       "mesh_bone_frame_in_bone_mm": mesh_centre,
                       "mesh_bone_frame": "origin at the mesh's bounding-box centre, axes of the volume"},
        "T_femur_from_bone": T_femur_from_bone,
        "landmarks_bone_mm": {"p_medial": p_med, "p_lateral": p_lat},
        "landmark_definition": "mean of the 1 % most medial / lateral voxels with value >= 0.5 and |y| <= 10 mm",
        "ideal_markers": bool(cfg.ideal_markers),
        "sta_mm": 0.0 if cfg.ideal_markers else cfg.sta_mm,
        "sta_rigid": bool(cfg.sta_rigid and not cfg.ideal_markers),
        "marker_placement_error_mm": {s.label: s.placement_error_mm for s in specs
                                      if s.placement_error_mm is not None and np.any(s.placement_error_mm)},
        "skin_over_epicondyles_mm": {"lateral": cfg.skin_lateral_mm, "medial": cfg.skin_medial_mm},
        "femur_length_mm": legs[tgt].femur_length_mm,
        "subject_size": size,
        "stride_hz": gait.stride_hz,
        "voxel_mm": model.voxel_mm,
        "both_legs_rendered": bool(cfg.both_legs),
        "cables": len({p.group for _, p in clutter}),
    }
    scene = Scene(specs=specs, prefixes=[""] * len(specs), poses=poses, drivers=drivers, render_items=render_items,
                  bead_labels=bead, aim_mocap_mm=aim, trial="walk01", T_mocap_from_bone=T_mocap_from_bone,
                  extras=extras, ideal=cfg.ideal_markers, fz=fz, render_meshes=render_meshes,
                  T_mocap_from_femur=T_mocap_from_femur if fm is not None else None)
    return scene, files


# ------------------------------------------------------------------------------------------ generate
def _blur_samples(scene: Scene, t: float, window_s: float, px_per_mm: float) -> int:
    """Sub-instants to integrate over the exposure window: odd, one per 2 pixels of motion of the
    fastest point near the knee (femur origin, tibia 150 mm below it), 1 to 5."""
    if window_s <= 0:
        return 1
    d = scene.poses(np.array([t - window_s / 2, t + window_s / 2]))
    pts = []
    for key in [k for k in d if k.endswith(".femur") or k.endswith(".tibia")]:
        T = d[key]
        p = np.array([0.0, 0.0, -150.0 if key.endswith(".tibia") else 0.0, 1.0])
        pts.append(np.linalg.norm((T[1] @ p - T[0] @ p)[:3]))
    if not pts:
        return 3
    n = int(np.ceil(max(pts) * px_per_mm / 2.0)) + 1
    n = min(max(n, 1), 5)
    return n if n % 2 == 1 else n + 1


def default_aim(cfg: PhantomConfig) -> np.ndarray:
    """Where the lab puts the knee on the treadmill (used by box / pendulum sessions made alone)."""
    return np.array([cfg.side * 95.0, 0.0, 500.0])


def generate(cfg: PhantomConfig, out: str | Path, *, T_cam_from_mocap: RigidTransform | None = None,
             aim_mocap_mm: np.ndarray | None = None, calibration: dict[str, Any] | None = None,
             preview: bool = False) -> GenerationReport:
    """Generate one session folder.

    Parameters
    ----------
    cfg : PhantomConfig
    out : path
        The session folder (created; existing generated files are overwritten).
    T_cam_from_mocap : RigidTransform, optional
        Camera pose to use (companion sessions); default: placed for ``cfg.view`` around the aim point.
    aim_mocap_mm : ndarray (3,), optional
        Aim point for box / pendulum sessions (default: the lab's standard knee position).
    calibration : dict, optional
        The ``calibration`` block of session.yaml (file, box_session) for walk sessions.
    """
    t_start = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(cfg.seed)
    subject = subject_pseudonym(cfg.seed)
    files: dict[str, Path] = {}
    if cfg.kind == "walk":
        scene, f = walk_scene(cfg, rng, out)
        files.update(f)
    elif cfg.kind == "box":
        scene = box_scene(cfg, rng, aim_mocap_mm if aim_mocap_mm is not None else default_aim(cfg),
                          T_cam_from_mocap)
    else:
        scene = pendulum_scene(cfg, rng, aim_mocap_mm if aim_mocap_mm is not None else default_aim(cfg),
                               T_cam_from_mocap)
    # camera (source moves with its tube cluster)
    sid_nom = cfg.sid_mm or lab.DEFAULT_SID_MM[cfg.view]
    sid_true = sid_nom * (1.0 + cfg.sid_error_pct / 100.0)
    src_dist = cfg.source_distance_mm or lab.DEFAULT_SOURCE_DISTANCE_MM[cfg.view]
    cam_rng = np.random.default_rng([cfg.seed, 17])
    if T_cam_from_mocap is None:
        T_cam_from_mocap = lab.camera_pose(cfg.view, leg_side=cfg.side, aim_mocap_mm=scene.aim_mocap_mm,
                                           source_distance_mm=src_dist, rng=cam_rng)
    T_mocap_from_cam = T_cam_from_mocap.inverse().as_matrix()
    intr = Intrinsics.from_sid(sid_mm=sid_true, pixel_spacing_mm=cfg.pixel_spacing_mm,
                               width_px=cfg.width_px, height_px=cfg.height_px)
    if cfg.principal_offset_mm > 0:  # the detector is not centred on the central ray (same for every trial)
        ang = np.random.default_rng([cfg.seed, 41]).uniform(0, 2 * np.pi)
        intr = replace(intr, cx_px=intr.cx_px + cfg.principal_offset_mm * np.cos(ang) / cfg.pixel_spacing_mm[1],
                       cy_px=intr.cy_px + cfg.principal_offset_mm * np.sin(ang) / cfg.pixel_spacing_mm[0])
    specs = [*scene.specs, *[MarkerSpec(lab_, "cam", p) for lab_, p in zip(TUBE_LABELS, TUBE_MARKERS_CAM_MM,
                                                                            strict=True)]]
    prefixes = [subject + ":" if p == "" else p for p in scene.prefixes] + [TUBE_PREFIX] * 4
    labels = [s.label for s in specs]

    # --- MoCap clock ---
    rate = cfg.mocap_rate_hz
    n_exp = scene.n_exposures if scene.n_exposures is not None else int(np.floor(cfg.seconds * cfg.fluoro_rate_hz))
    lead_s, tail_s = 0.4, 0.4
    mocap_seconds = (n_exp / cfg.fluoro_rate_hz if scene.n_exposures is None else cfg.seconds) + lead_s + tail_s
    n_mocap = round(mocap_seconds * rate)
    first_frame = int(rng.integers(40, 600))
    t_mocap = (first_frame + np.arange(n_mocap)) / rate
    first_exp = t_mocap[0] + lead_s + float(rng.uniform(0.0, 0.05))
    if scene.n_exposures == 1:
        first_exp = t_mocap[0] + 0.5 * mocap_seconds + float(rng.uniform(-0.05, 0.05))
    train = lab.pulse_train(
        n_frames=n_exp, first_exposure_s=first_exp, rate_hz=cfg.fluoro_rate_hz, drift_ppm=cfg.clock_drift_ppm,
        offset_ms=cfg.clock_offset_ms, latency_ms=cfg.pulse_latency_ms, jitter_ms=cfg.pulse_jitter_ms,
        drop_pulses=count_of(cfg.drop_pulses, n_exp), extra_pulses=count_of(cfg.extra_pulses, n_exp),
        window_s=(t_mocap[0] + 0.05, t_mocap[-1] - 0.05), rng=rng,
        fluoro_t0_ns=SESSION_EPOCH_NS + int(cfg.seed % 50) * 60_000_000_000,
    )
    n_drop_frames = count_of(cfg.drop_frames, n_exp)
    if n_drop_frames > n_exp - 1:
        raise ValueError(f"--drop-frames {cfg.drop_frames} leaves no frame of the {n_exp} exposures")
    drop = np.sort(rng.choice(np.arange(n_exp), size=n_drop_frames, replace=False)) if n_drop_frames \
        else np.zeros(0, int)
    kept = np.setdiff1d(np.arange(n_exp), drop)

    # --- markers ---
    def all_poses(t):
        d = scene.poses(t)
        d["cam"] = T_mocap_from_cam
        return d

    def marker_positions(t):
        drv = scene.drivers(t) if scene.drivers else None
        return trajectories(specs, all_poses(t), knee_deg=drv and drv["knee"], hip_deg=drv and drv["hip"],
                            phase=drv and drv["phase"], t_s=t)

    true_mm, skin_mm = marker_positions(t_mocap)
    exp_s = train.exposure_ns[kept] / NS_PER_S
    _, exp_skin = marker_positions(exp_s)
    if scene.ideal:
        measured = skin_mm.copy()
        visible = np.ones(measured.shape[:2], bool)
    else:
        measured = skin_mm + rng.normal(0.0, cfg.marker_noise_mm, skin_mm.shape)
        visible = occlusion_mask(labels, n_mocap, rng, rate_frames=rate)
    # --- analog ---
    n_an = n_mocap * round(cfg.analog_rate_hz / rate)
    t_an = first_frame / rate + np.arange(n_an) / cfg.analog_rate_hz
    pulse_v = lab.pulse_signal(train.pulse_ns, t_an, rng=rng, width_ms=cfg.exposure_ms or 4.0)
    if scene.fz is not None:
        f = scene.fz(t_an)
        fz1, fz2 = f["L"], f["R"]
    else:
        fz1 = fz2 = np.zeros(n_an)
    fz1 = fz1 + rng.normal(0, 3.0, n_an)
    fz2 = fz2 + rng.normal(0, 3.0, n_an)
    env = 0.5 + 0.5 * np.sin(2 * np.pi * 0.95 * t_an) ** 2
    emg = 0.05 * env * rng.standard_normal(n_an)
    aux = 0.01 * rng.standard_normal(n_an)
    analog = np.stack([pulse_v, fz1, fz2, emg, aux])
    c3d_path = write_c3d(out / "trial.c3d", labels=labels, prefix=prefixes, points_mm=measured, visible=visible,
                         rate_hz=rate, first_frame=first_frame, analog=analog,
                         analog_labels=[PULSE_CHANNEL, "Force.Fz1", "Force.Fz2", "EMG.VL", "AUX1"],
                         analog_units=["V", "N", "N", "V", "V"], analog_rate_hz=cfg.analog_rate_hz, subject=subject)
    files["c3d"] = c3d_path

    # --- fluoroscopy ---
    bead_idx = [j for j, s in enumerate(specs) if s.label in scene.bead_labels]
    bead_prims = [Primitive("ellipsoid", f"marker{j}", "marker", "marker", np.zeros(3), [BEAD_RADIUS_MM] * 3)
                  for j in range(len(specs))]
    fluoro_dir = out / "fluoro"
    fluoro_dir.mkdir(exist_ok=True)
    for old in fluoro_dir.glob("*.dcm"):
        old.unlink()
    masks = np.zeros((len(kept), intr.height_px, intr.width_px), bool) if scene.T_mocap_from_bone else None
    T_cam_from_bone = np.zeros((len(kept), 4, 4))
    pose6 = np.zeros((len(kept), 6))
    src_to_patient = float(np.linalg.norm(T_cam_from_mocap.apply(scene.aim_mocap_mm)))
    frame_ms = 1000.0 / cfg.fluoro_rate_hz
    iterator = range(len(kept))
    if cfg.progress and len(kept) > 3:
        from tqdm import tqdm

        iterator = tqdm(iterator, desc=f"rendering {cfg.kind}", unit="frame", leave=False)
    preview_data = None
    best_cover = -1.0
    pix_mm = float(np.mean(cfg.pixel_spacing_mm))
    Tcm = T_cam_from_mocap.as_matrix()
    # surround 0.005: as dark in our log display as the real (linear) frames look (detector.py)
    field = IntensifierField(surround=0.005) if cfg.intensifier else None
    auto = AutoExposure() if cfg.auto_exposure else None
    ae_rng = np.random.default_rng([cfg.seed, 43])
    T_cam_from_mesh = np.zeros((len(kept), 4, 4))
    blur_samples = np.zeros(len(kept), int)
    unpaired = 0
    mag = sid_true / src_to_patient
    for i in iterator:
        k = int(kept[i])
        t = float(train.exposure_ns[k]) / NS_PER_S
        n_sub = _blur_samples(scene, t, cfg.exposure_ms * 1e-3, mag / min(cfg.pixel_spacing_mm))
        blur_samples[i] = n_sub
        subs = t + (np.arange(n_sub) / max(n_sub - 1, 1) - 0.5) * cfg.exposure_ms * 1e-3 if n_sub > 1 \
            else np.array([t])
        _, sub_skin = marker_positions(subs) if n_sub > 1 else (None, exp_skin[i:i + 1])
        # the target femur and the marker beads move over the window; the rest is taken at its centre
        # (soft tissue, the other bones and the other leg blur little at this resolution)
        moving = {"femur", "femur_inner"}
        shape = (intr.height_px, intr.width_px)
        transmitted = None
        cover = None
        mu_static = None
        for s_i, ts in enumerate(subs):
            centre = s_i == n_sub // 2
            items = [(p, Tcm @ T) for p, T in scene.render_items(float(ts)) if centre or p.group in moving]
            items = [(p, T) for p, T in items if centre or p.group in moving]
            for j in bead_idx:
                T = np.eye(4)
                T[:3, 3] = sub_skin[s_i, j]
                items.append((bead_prims[j], Tcm @ T))
            paths = render_paths(intr, items, supersample=cfg.supersample)
            tissue = {p.group: p.tissue for p, _ in items}
            for solid, T in (scene.render_meshes(float(ts)) if scene.render_meshes else []):
                if not (centre or solid.group in moving):
                    continue
                M = Tcm @ T
                L, cov, bad = mesh_path_lengths(intr, solid.vertices_mm @ M[:3, :3].T + M[:3, 3], solid.faces,
                                                supersample=cfg.supersample)
                unpaired += bad
                paths[solid.group] = L
                tissue[solid.group] = solid.tissue
                if solid.group == "femur":
                    paths["femur@cover"] = cov
            dyn = {g for g in paths if g in moving or g.startswith("marker")}
            mu_dyn = line_integral({g: L for g, L in paths.items() if g in dyn}, tissue, shape).astype(np.float64)
            transmitted = np.exp(-mu_dyn) if transmitted is None else transmitted + np.exp(-mu_dyn)
            if centre:
                cover = paths.get("femur@cover")
                mu_static = line_integral({g: L for g, L in paths.items() if g not in dyn}, tissue, shape)
        # the detector integrates the transmitted intensity over the window
        mu = (mu_static.astype(np.float64) - np.log(transmitted / n_sub)).astype(np.float32)
        gain = auto.next_gain(mu, ae_rng) if auto is not None else 1.0
        img = detector_image(mu, rng=rng, pixel_mm=pix_mm, noise=cfg.noise, field=field, exposure_gain=gain)
        write_dicom_frame(fluoro_dir / f"IM_{i + 1:05d}.dcm", img, instance_number=k + 1,
                          acquisition_ns=int(train.fluoro_clock_ns[k]), series_key=f"{subject}/{scene.trial}",
                          subject=subject, sid_mm=sid_nom, pixel_spacing_mm=cfg.pixel_spacing_mm,
                          source_to_patient_mm=round(src_to_patient / 10.0) * 10.0, frame_time_ms=frame_ms,
                          view=cfg.view, study_ns=SESSION_EPOCH_NS, series_description=f"phantom {scene.trial}",
                          exposure_ms=cfg.exposure_ms)
        if scene.T_mocap_from_bone is not None:
            Tb = Tcm @ scene.T_mocap_from_bone(np.array([t]))[0]
            T_cam_from_bone[i] = Tb
            pose6[i] = Pose6.from_T_cam_from_bone(
                RigidTransform.from_matrix(Tb, to_frame="cam", from_frame="bone")).as_array()
            if scene.T_mocap_from_femur is not None:
                T_cam_from_mesh[i] = Tcm @ scene.T_mocap_from_femur(np.array([t]))[0] \
                    @ scene.extras["bone_source"]["T_femur_from_mesh"]
            masks[i] = cover >= 0.5 if cover is not None else False
            score = float(masks[i].mean())
        else:
            score = 1.0 if preview_data is None else -1.0
        if preview and score > best_cover:
            best_cover = score
            preview_data = (i, img.copy())
    if unpaired:
        raise RuntimeError(f"mesh rendering: {unpaired} sample rays crossed the femur mesh an odd number of times")
    # --- session.yaml ---
    files_block = {"c3d": "trial.c3d", "fluoro": "fluoro"}
    for key in ("bone", "bone_mesh", "bone_ct"):
        if key in files:
            files_block[key] = f"bone/{Path(files[key]).name}"
    if scene.extras.get("annotations_path"):
        files_block["annotations"] = scene.extras["annotations_path"]
    sess = {
        "format": "fluo-session/1", "kind": cfg.kind, "subject": subject, "trial": scene.trial, "leg": cfg.leg,
        "view": cfg.view, "sid_mm": float(sid_nom),
        "pixel_spacing_mm": [float(cfg.pixel_spacing_mm[0]), float(cfg.pixel_spacing_mm[1])],
        "pulse_channel": PULSE_CHANNEL, "files": files_block,
        "calibration": {**(calibration or {}), "tube_markers": list(TUBE_LABELS)},
        "phantom": {"seed": cfg.seed, "scale": cfg.scale, "generator": "fluo phantom"},
    }
    if scene.extras.get("box_marker_labels"):
        sess["box_markers"] = list(scene.extras["box_marker_labels"])
    write_session_yaml(out / "session.yaml", sess)
    # --- truth ---
    info = {
        "kind": cfg.kind, "seed": cfg.seed, "subject": subject, "trial": scene.trial,
        "intrinsics": {"fx_px": intr.fx_px, "fy_px": intr.fy_px, "cx_px": intr.cx_px, "cy_px": intr.cy_px,
                       "width_px": intr.width_px, "height_px": intr.height_px},
        "sid_true_mm": sid_true, "sid_nominal_mm": sid_nom, "sid_error_pct": cfg.sid_error_pct,
        "source_to_aim_mm": src_to_patient, "aim_mocap_mm": scene.aim_mocap_mm,
        "T_cam_from_mocap": T_cam_from_mocap.as_matrix(),
        "pose6_euler_order": Pose6.from_array(np.zeros(6)).order,
        "clock_offset_ms": cfg.clock_offset_ms, "clock_drift_ppm": cfg.clock_drift_ppm,
        "clock_model": "t_fluoro_ns = fluoro_t0_ns + (1 + drift_ppm 1e-6) t_mocap_ns + offset_ms 1e6",
        "fluoro_t0_ns": SESSION_EPOCH_NS + int(cfg.seed % 50) * 60_000_000_000,
        "pulse_latency_ms": cfg.pulse_latency_ms, "pulse_jitter_ms": cfg.pulse_jitter_ms,
        # counts actually applied (the options may be fractions of the exposures), then what was asked
        "drop_pulses": count_of(cfg.drop_pulses, n_exp), "extra_pulses": count_of(cfg.extra_pulses, n_exp),
        "drop_frames": n_drop_frames,
        "asked": {"drop_pulses": cfg.drop_pulses, "extra_pulses": cfg.extra_pulses, "drop_frames": cfg.drop_frames},
        "dropped_frames": drop, "n_exposures": n_exp, "pulse_channel": PULSE_CHANNEL,
        "mocap_first_frame": first_frame, "mocap_rate_hz": rate, "analog_rate_hz": cfg.analog_rate_hz,
        "bead_radius_mm": BEAD_RADIUS_MM, "rendered_markers": sorted(scene.bead_labels),
        "tube_markers_cam_mm": TUBE_MARKERS_CAM_MM,
        "intensity_convention": "MONOCHROME2, value = 3700 + 560 ln(I/N0): air brightest, bone darker than "
                                "soft tissue, marker beads darkest",
        "config": cfg.as_dict(),
        "difficulty": cfg.difficulty,
        "exposure_ms": cfg.exposure_ms,
        "exposure_model": "each frame integrates the transmitted intensity over a window of exposure_ms centred "
                          "on its exposure instant (exposure_times_ns, the pose of the truth); the pulse edge stays "
                          "at that instant + latency and the pulse lasts exposure_ms",
        "principal_point_px": [intr.cx_px, intr.cy_px],
        "intensifier": bool(cfg.intensifier), "auto_exposure": bool(cfg.auto_exposure),
        "extras": scene.extras,
    }
    frames = {
        "exposure_times_ns": train.exposure_ns[kept], "frame_indices": kept,
        "fluoro_times_ns": train.fluoro_clock_ns[kept], "pulse_for_frame": train.pulse_of_exposure[kept],
        "spurious_pulses": train.spurious, "pulse_times_ns": train.pulse_ns,
        "all_exposure_times_ns": train.exposure_ns, "all_pulse_for_exposure": train.pulse_of_exposure,
        "T_cam_from_bone": T_cam_from_bone if scene.T_mocap_from_bone else np.zeros((0, 4, 4)),
        "pose6": pose6 if scene.T_mocap_from_bone else np.zeros((0, 6)),
        "blur_samples": blur_samples,
    }
    if scene.T_mocap_from_femur is not None:
        frames["T_cam_from_mesh"] = T_cam_from_mesh
    mk = {"labels": np.array(labels), "mocap_times_ns": np.rint(t_mocap * NS_PER_S).astype(np.int64),
          "true_mm": true_mm, "skin_mm": skin_mm, "exposure_skin_mm": exp_skin, "visible": visible}
    save_truth(out / "truth", info=info, frames=frames, markers=mk, masks=masks)
    if cfg.kind == "box":
        write_annotations(out, scene, intr, exp_skin[0], labels, rng, scale=cfg.scale)
    report = GenerationReport(out=out, n_frames=len(kept), n_pulses=len(train.pulse_ns),
                              seconds_elapsed=time.perf_counter() - t_start, files=files)
    if preview and preview_data is not None:
        from fluo_mocap_bringup.phantom.preview import write_preview

        report.preview = write_preview(out, preview_data[0], preview_data[1])
    return report
