"""Self-checks of a generated phantom session (issue 3), usable from tests and ``fluo phantom --verify``.

* :func:`check_marker_discs`: the true physical marker positions projected with the true camera land
  on the rendered bead discs in the stored DICOM frames (dark-disc centroid after a quadratic fit of
  the local background; only beads on a smooth background and well inside the image are measured).
* :func:`check_mask`: the true femur mask covers the rendered femur: pixels inside the mask are
  darker than a band just outside it, and the mask is non-empty where the femur is in view.
* :func:`check_pulses`: pulse count = frame count unless drops/extras were asked, and then the
  mismatch equals what was asked; the pulses detected in the C3D channel match the truth.
* :func:`check_mesh_mask`: (mesh femurs) the true mask agrees with an independent projection of the
  femur mesh file at ``T_cam_from_mesh``: every triangle filled as a polygon (Pillow) at 4x resolution,
  the union thresholded at half a pixel; Dice per frame.
* :func:`check_files`: every file opens with ezc3d / pydicom / nibabel directly.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fluo_common.camera import project_points
from fluo_common.constants import NS_PER_S
from fluo_common.session import load_session
from fluo_common.truth import Truth, load_truth

__all__ = ["CheckResult", "check_files", "check_marker_discs", "check_mask", "check_mesh_mask", "check_pulses",
           "verify_session"]

#: Beads that travel further than this many bead radii during their exposure are not centroided.
MAX_SMEAR_RADII = 0.6
#: Smallest Dice of the true mask against the independent mesh projection (acceptance of issue 12).
MIN_MESH_DICE = 0.98


@dataclass
class CheckResult:
    name: str
    ok: bool
    detail: str
    values: dict = field(default_factory=dict)


def _frames_pydicom(session_dir: Path) -> list[tuple[int, np.ndarray]]:
    import pydicom

    out = []
    for f in sorted((Path(session_dir) / "fluoro").glob("*.dcm")):
        ds = pydicom.dcmread(f)
        out.append((int(ds.InstanceNumber) - 1, ds.pixel_array))
    out.sort(key=lambda x: x[0])
    return out


def disc_centroid(img: np.ndarray, uv: np.ndarray, radius_px: float) -> tuple[np.ndarray | None, float]:
    """Centroid (u, v) of a dark disc near ``uv`` and the background roughness (std after a plane fit)."""
    h, w = img.shape
    R = max(3.0, 1.6 * radius_px)
    Ro = 2.6 * radius_px + 3.0
    u0, v0 = uv
    c0, c1 = int(np.floor(u0 - Ro)), int(np.ceil(u0 + Ro)) + 1
    r0, r1 = int(np.floor(v0 - Ro)), int(np.ceil(v0 + Ro)) + 1
    if c0 < 0 or r0 < 0 or c1 > w or r1 > h:
        return None, np.inf
    patch = img[r0:r1, c0:c1].astype(float)
    vv, uu = np.mgrid[r0:r1, c0:c1].astype(float)
    rr = np.hypot(uu - u0, vv - v0)
    ring = (rr > R + 1.0) & (rr <= Ro)
    du, dv = (uu - u0) / Ro, (vv - v0) / Ro
    basis = np.stack([np.ones_like(du), du, dv, du * du, du * dv, dv * dv], axis=-1)  # quadratic background
    A = basis[ring]
    coef, *_ = np.linalg.lstsq(A, patch[ring], rcond=None)
    bg = basis @ coef
    rough = float(np.std(patch[ring] - A @ coef))
    deficit = bg - patch
    inner = rr <= R
    depth = deficit[inner].max()
    wgt = np.where(inner, np.clip(deficit - 0.25 * depth, 0, None), 0.0)
    if wgt.sum() <= 0:
        return None, rough
    return np.array([(wgt * uu).sum() / wgt.sum(), (wgt * vv).sum() / wgt.sum()]), rough


def check_marker_discs(session_dir: Path, *, max_frames: int = 5, tol_px: float | None = None,
                       truth: Truth | None = None) -> CheckResult:
    """Projected true markers vs rendered bead discs (tolerance 0.5 stored pixels: the issue's 0.5 px at scale 1)."""
    truth = truth or load_truth(session_dir)
    tol = 0.5 if tol_px is None else tol_px  # stored pixels; the issue asks 0.5 px at scale 1
    frames = _frames_pydicom(session_dir)
    shown = set(truth.info.get("rendered_markers", []))
    idx = [j for j, lab in enumerate(truth.marker_labels) if lab in shown]
    K = truth.intrinsics
    errs = []
    pick = np.unique(np.linspace(0, len(frames) - 1, min(max_frames, len(frames))).round().astype(int))
    window_ns = float(truth.info.get("exposure_ms") or 0.0) * 1e6
    with np.load(truth.root / "frames.npz") as z:
        n_sub = z["blur_samples"] if "blur_samples" in z.files else None
    n_blurred = 0
    for i in pick:
        _, img = frames[i]
        P = truth.exposure_skin_mm[i][idx]
        uv, smear = _blurred_centres(truth, i, idx, window_ns, int(n_sub[i]) if n_sub is not None else 1)
        depth = truth.T_cam_from_mocap.apply(P)[:, 1]
        rad = K.fx_px * float(truth.info["bead_radius_mm"]) / depth
        for q in range(len(idx)):
            if not np.all(np.isfinite(uv[q])):
                continue
            others = np.delete(uv, q, axis=0)
            if others.size and np.min(np.linalg.norm(others - uv[q], axis=1)) < 6 * rad[q] + 4:
                continue
            if smear[q] > MAX_SMEAR_RADII * rad[q]:  # the smeared disc would leave the centroid window
                n_blurred += 1
                continue
            c, rough = disc_centroid(img, uv[q], rad[q])
            if c is None or rough > 40.0:
                continue
            errs.append(float(np.linalg.norm(c - uv[q])))
    if not errs:
        r_px = float(K.fx_px * float(truth.info["bead_radius_mm"]) / 1100.0)
        if r_px < 2.0:  # a 3.5 mm bead is under 2 px in radius: too small to centroid at this scale
            return CheckResult("marker_discs", True,
                               f"skipped: beads are about {r_px:.1f} px in radius at this scale "
                               "(check at scale >= 0.25)")
        if n_blurred:
            return CheckResult("marker_discs", True, f"skipped: all {n_blurred} isolated beads in the checked "
                               "frames are smeared by their exposure (use --exposure-ms 0 to check them)")
        return CheckResult("marker_discs", False, "no marker disc could be measured")
    e = np.asarray(errs)
    ok = bool(np.max(e) < tol)
    return CheckResult("marker_discs", ok, f"{e.size} discs: max {e.max():.3f} px, median {np.median(e):.3f} px "
                       f"(tolerance {tol:.2f} px; {n_blurred} beads smeared over > {MAX_SMEAR_RADII:g} radius "
                       "in their exposure not measured)", {"errors_px": e})


def _blurred_centres(truth: Truth, i: int, idx: list[int], window_ns: float, n_sub: int
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Where the centroid of each marker's rendered disc belongs in frame ``i``, and how far (px) the
    marker travels during the exposure.

    The frame integrates ``n_sub`` instants across the window (truth ``blur_samples``), so a blurred
    disc's centroid is the mean of their projections: the exact mid-window position plus the mean
    offset of the instants, taken from the 100 Hz true skin trajectories (linear between samples; the
    interpolation error is common to the instants and cancels in the offsets)."""
    P = truth.exposure_skin_mm[i][idx]
    uv = project_points(P, truth.intrinsics, truth.T_cam_from_mocap)
    if window_ns <= 0 or n_sub <= 1:
        return uv, np.zeros(len(idx))
    t = float(truth.exposure_times_ns[i])
    tm = truth.mocap_times_ns.astype(float)

    def at(te):
        Q = np.stack([[np.interp(te, tm, truth.markers_skin[:, j, a]) for a in range(3)] for j in idx])
        return project_points(Q, truth.intrinsics, truth.T_cam_from_mocap)

    mid = at(t)
    subs = [at(t + (k / (n_sub - 1) - 0.5) * window_ns) for k in range(n_sub)]
    return uv + np.mean(subs, axis=0) - mid, np.linalg.norm(subs[-1] - subs[0], axis=1)


def check_mask(session_dir: Path, *, truth: Truth | None = None, max_frames: int = 8) -> CheckResult:
    """Inside the true mask the image is darker than in a 3-pixel band outside it: by more than 10 grey
    levels in every checked frame and by more than 100 in the median frame."""
    from scipy import ndimage

    truth = truth or load_truth(session_dir)
    frames = _frames_pydicom(session_dir)
    diffs = []
    n_masked = 0
    for i in np.unique(np.linspace(0, len(frames) - 1, min(max_frames, len(frames))).round().astype(int)):
        m = truth.mask(i)
        if m.sum() < 50:
            continue
        n_masked += 1
        img = frames[i][1].astype(float)
        inner = ndimage.binary_erosion(m, iterations=2) & ~ndimage.binary_erosion(m, iterations=5)
        outer = ndimage.binary_dilation(m, iterations=5) & ~ndimage.binary_dilation(m, iterations=2)
        if inner.sum() < 10 or outer.sum() < 10:
            continue
        diffs.append(float(np.median(img[outer]) - np.median(img[inner])))
    if not diffs:
        return CheckResult("mask", False, "no frame shows enough femur to check")
    d = np.asarray(diffs)
    # with both legs in view the other femur, the patella or a cable can lie along part of the outline
    # (measured down to 22 grey levels in such frames): every frame darker inside, most by far
    ok = bool(np.all(d > 10.0) and np.median(d) > 100.0)
    return CheckResult("mask", ok, f"{d.size} frames: outside-minus-inside edge contrast min {d.min():.0f}, "
                       f"median {np.median(d):.0f} grey levels", {"contrast": d})


def mesh_silhouette(vertices_cam_mm: np.ndarray, faces: np.ndarray, intrinsics, *, oversample: int = 4
                    ) -> np.ndarray:
    """Pixels (H, W) bool whose centre region is at least half covered by the projected mesh: every
    triangle is filled as a polygon with Pillow on an ``oversample`` x finer canvas."""
    from PIL import Image, ImageDraw

    K = intrinsics
    V = np.asarray(vertices_cam_mm, float)
    o = int(oversample)
    u = (K.fx_px * V[:, 0] / V[:, 1] + K.cx_px + 0.5) * o
    v = (-K.fy_px * V[:, 2] / V[:, 1] + K.cy_px + 0.5) * o
    canvas = Image.new("L", (K.width_px * o, K.height_px * o), 0)
    draw = ImageDraw.Draw(canvas)
    for f in np.asarray(faces):
        draw.polygon([(u[f[0]], v[f[0]]), (u[f[1]], v[f[1]]), (u[f[2]], v[f[2]])], fill=1)
    a = np.asarray(canvas, np.float32).reshape(K.height_px, o, K.width_px, o).mean(axis=(1, 3))
    return a >= 0.5


def check_mesh_mask(session_dir: Path, *, truth: Truth | None = None, max_frames: int = 6) -> CheckResult:
    """The target-femur mask vs an independent silhouette of the mesh file at ``T_cam_from_mesh``."""
    import hashlib

    import trimesh

    from fluo_mocap_bringup.phantom.femur import default_femur_mesh

    truth = truth or load_truth(session_dir)
    src = truth.extras.get("bone_source", {})
    if src.get("kind") != "mesh" or truth.T_cam_from_mesh is None:
        return CheckResult("mesh_mask", True, "procedural femur: no mesh to compare")
    path = default_femur_mesh()
    if path is None or path.name != src["file"] or hashlib.sha256(path.read_bytes()).hexdigest() != src["sha256"]:
        return CheckResult("mesh_mask", False, f"mesh {src['file']} (sha256 {src['sha256'][:12]}...) not found")
    m = trimesh.load(str(path), force="mesh", process=True)
    V = np.asarray(m.vertices, float)
    n = truth.frame_indices.size
    picks = np.unique(np.linspace(0, n - 1, min(max_frames, n)).round().astype(int))
    dice = []
    for i in picks:
        T = truth.T_cam_from_mesh[i]
        sil = mesh_silhouette(V @ T[:3, :3].T + T[:3, 3], m.faces, truth.intrinsics)
        mask = truth.mask(int(i))
        tot = sil.sum() + mask.sum()
        if tot == 0:
            continue
        dice.append(2.0 * np.logical_and(sil, mask).sum() / tot)
    if not dice:
        return CheckResult("mesh_mask", False, "the femur is in no checked frame")
    d = np.asarray(dice)
    return CheckResult("mesh_mask", bool(d.min() >= MIN_MESH_DICE),
                       f"{d.size} frames: Dice of the mask vs the mesh projected at T_cam_from_mesh min {d.min():.4f}, "
                       f"median {np.median(d):.4f} (>= {MIN_MESH_DICE})", {"dice": d})


def check_pulses(session_dir: Path, *, truth: Truth | None = None) -> CheckResult:
    """Pulse-count logic and detected pulse times vs truth (independent simple detector)."""
    import ezc3d

    truth = truth or load_truth(session_dir)
    sess = load_session(session_dir)
    c = ezc3d.c3d(str(sess.c3d_path))
    labels = [str(s) for s in c["parameters"]["ANALOG"]["LABELS"]["value"]]
    sig = c["data"]["analogs"][0, labels.index(sess.pulse_channel)]
    rate = float(c["parameters"]["ANALOG"]["RATE"]["value"][0])
    first = int(c["header"]["points"]["first_frame"]) / float(c["parameters"]["POINT"]["RATE"]["value"][0])
    lo, hi = np.percentile(sig, 1), sig.max()
    thr = 0.5 * (lo + hi)
    above = sig > thr
    rise = np.flatnonzero(~above[:-1] & above[1:])
    t = first + (rise + (thr - sig[rise]) / (sig[rise + 1] - sig[rise])) / rate
    n_exp = int(truth.info["n_exposures"])
    expected = n_exp - int(truth.info["drop_pulses"]) + int(truth.info["extra_pulses"])
    ok_count = rise.size == expected == truth.pulse_times_ns.size
    same_count = rise.size == truth.pulse_times_ns.size
    err_ms = np.abs(t - truth.pulse_times_ns / NS_PER_S).max() * 1e3 if same_count else np.inf
    n_frames = truth.frame_indices.size
    ok_frames = n_frames == n_exp - int(truth.info["drop_frames"])
    ok = bool(ok_count and ok_frames and err_ms < 0.2)
    return CheckResult("pulses", ok, f"{rise.size} pulses detected (expected {expected} = {n_exp} exposures - "
                       f"{truth.info['drop_pulses']} dropped + {truth.info['extra_pulses']} extra), {n_frames} frames "
                       f"written, max edge error {err_ms:.3f} ms")


def check_files(session_dir: Path) -> CheckResult:
    """Every file opens with its independent library."""
    import ezc3d
    import nibabel as nib
    import pydicom

    sess = load_session(session_dir)
    c = ezc3d.c3d(str(sess.c3d_path))
    n_pts = c["data"]["points"].shape
    files = sorted(Path(sess.fluoro_path).glob("*.dcm"))
    for f in files:
        pydicom.dcmread(f).pixel_array  # noqa: B018  decode check
    detail = f"C3D points {n_pts}; {len(files)} DICOM frames"
    if sess.bone_path is not None:
        img = nib.load(str(sess.bone_path))
        detail += f"; NIfTI {img.shape} {nib.aff2axcodes(img.affine)}"
        if nib.aff2axcodes(img.affine) != ("R", "A", "S"):
            return CheckResult("files", False, detail + " (not RAS)")
    return CheckResult("files", True, detail)


def verify_session(session_dir: str | Path) -> list[CheckResult]:
    """All checks that apply to the session's kind."""
    session_dir = Path(session_dir)
    truth = load_truth(session_dir)
    out = [check_files(session_dir), check_pulses(session_dir, truth=truth)]
    if truth.info.get("rendered_markers"):
        out.append(check_marker_discs(session_dir, truth=truth))
    if truth.kind == "walk":
        out.append(check_mask(session_dir, truth=truth))
        if truth.extras.get("bone_source", {}).get("kind") == "mesh":
            out.append(check_mesh_mask(session_dir, truth=truth))
    return out
