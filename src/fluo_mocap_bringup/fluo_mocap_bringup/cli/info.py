"""``fluo info``: what a C3D trial, a DICOM fluoroscopy series, a bone volume or mesh or a session holds.

Examples::

    fluo info trial.c3d                                   markers, rates, occlusion, analog channels
    fluo info forceplates.c3d    (analog only, no points)  analog channels, rate, frames
    fluo info trial.c3d --pulse-channel XRAY_SYNC --json  also the exposure pulses found on that channel
    fluo info trial.c3d --pulse-channel FSW --pulse-polarity negative   an active-low channel: falling edges
    fluo info fluoro/            (or one multi-frame .dcm) frames, size, timing, SID, pixel spacing
    fluo info bone/femur.nii.gz  (or a DICOM CT folder)    shape, spacing, extent in the bone frame
    fluo info bone/femur.stl     (or .ply, .obj)           vertices, faces, volume, area, extent, centre
    fluo info SESSION_DIR        (or its session.yaml)     the session and a summary of each of its files

With ``--json`` one JSON object is printed. Its keys, by ``kind``:

* ``"c3d"``: ``point_rate_hz`` (0 for an analog-only file), ``frame_rate_hz`` (the C3D frame rate:
  the point rate, or ANALOG:RATE / samples per frame without points), ``analog_only``, ``frames``,
  ``frames_source`` (which declared count the file's bytes support: ``"header and POINT:FRAMES"``,
  ``"header"``, ``"POINT:FRAMES"`` or ``"data section"`` when both announce more frames than the file holds
  and it ends on a whole frame), ``first_frame``, ``labels``, ``marker_labels``, ``analog_rate_hz`` (null
  without analog data), ``analog_labels``, ``start_s``, ``duration_s``, ``occluded_fraction`` and
  ``warnings`` (e.g. a header frame count the bytes contradict); with ``--pulse-channel`` a ``pulses``
  object: ``source`` (``"channel"`` or ``"file"``), ``channel``, ``polarity`` (both null for a file),
  ``file`` (null for a channel), ``count``, ``times_s`` (MoCap clock, s), ``mean_interval_ms``.
* ``"dicom"`` (native, deflated, RLE, JPEG baseline/extended 12-bit/lossless, JPEG-LS, JPEG 2000):
  ``frames``, ``rows``, ``columns``, ``frame_time_ms``, ``sid_mm``, ``pixel_spacing_mm``
  ([row, col] mm), ``source_to_patient_mm`` (each null when the file does not say), ``timing_source``,
  ``bits_stored``, ``transfer_syntax``, ``modality``, ``missing_frames`` (acquisition indices absent).
* ``"volume"``: ``shape``, ``spacing_mm``, ``dtype``, ``extent_mm``, ``value_range``, ``nonzero_voxels``.
* ``"mesh"`` (a closed STL/PLY/OBJ bone surface, mm): ``vertices``, ``faces``, ``watertight``,
  ``volume_mm3``, ``volume_cm3``, ``area_mm2``, ``extent_mm``, ``bounds_mm`` ([min, max] corners),
  ``centre_mm`` (AABB centre: the bone-frame origin of the mesh), ``sha256`` (of the file).
* ``"session"``: the validated session.yaml fields (``pulse_channel``, ``pulse_polarity`` and
  ``pulses_file`` among them, null where not used), ``has_truth``, ``files`` (the summaries above under
  ``c3d``, ``fluoro``, ``bone`` (a volume or a mesh summary) and, when the session names them,
  ``bone_mesh`` (mesh) and ``bone_ct`` (volume)), the ``pulses`` of the session's source (or of
  ``--pulse-channel``) and ``warnings`` (e.g. pulses vs frames, exposure times outside the C3D's time
  range, SID in the yaml vs the DICOM, the C3D's own warnings). A session's C3D must hold markers: an
  analog-only one is refused.

Pulses: a session names exactly one source of exposure times, ``pulse_channel`` (a C3D analog channel; with
``pulse_polarity: negative`` for an active-low one, default ``positive``) or ``files.pulses``, a CSV file::

    time_s
    2.5012
    2.5679

a header row with a ``time_s`` column (other columns are ignored), then one exposure per row in seconds on
the MoCap clock (the C3D's: frame i is at (first frame + i) / rate, as ``start_s`` shows), strictly
increasing; ``#`` lines and blank lines are skipped. A bad row is refused with the file and the line.
``--pulse-polarity`` (``positive`` or ``negative``) applies to ``--pulse-channel`` or to the session's
channel; ``--pulse-channel`` on a session overrides its source. See bags/README.md.

Units: times in seconds (``_s``) or milliseconds (``_ms``), lengths in mm. Patient tags are never shown.
A bad file (a mesh that is open, non-manifold, degenerate or inconsistently wound included) exits with
status 2 and one line naming the file and the problem.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from fluo_common.constants import NS_PER_MS, NS_PER_S
from fluo_common.io.pulses import POLARITIES

__all__ = ["describe", "main"]

_VOLUME_SUFFIXES = (".nii", ".nii.gz")
_MESH_SUFFIXES = (".stl", ".ply", ".obj")
_C3D_SUFFIXES = (".c3d",)
_SESSION_SUFFIXES = (".yaml", ".yml")
_VOLUME_MODALITIES = {"CT", "MR", "PT", "NM", "SEG"}


def build_parser(prog: str = "fluo info") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0],
                                epilog=__doc__.split("\n\n", 1)[1],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("path", type=Path, help="a .c3d file, a DICOM file or folder, a .nii/.nii.gz volume, "
                                           "an .stl/.ply/.obj mesh, a session folder or session.yaml")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    p.add_argument("--pulse-channel", metavar="NAME", default=None,
                   help="C3D analog channel with the exposure pulses (default for a session: its "
                        "pulse_channel or files.pulses; for a C3D file: none, no pulse detection)")
    p.add_argument("--pulse-polarity", choices=POLARITIES, default=None,
                   help="polarity of the pulse channel: positive (active-high, rising edges) or negative "
                        "(active-low, falling edges); default for a session: its pulse_polarity, else "
                        "positive")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    info = describe(args.path, pulse_channel=args.pulse_channel, pulse_polarity=args.pulse_polarity)
    if args.json:
        print(json.dumps(info, indent=2))
    else:
        print(_text(info))
    return 0


def describe(path: str | Path, *, pulse_channel: str | None = None,
             pulse_polarity: str | None = None) -> dict[str, Any]:
    """The summary ``fluo info --json`` prints (a JSON-ready dict).

    Parameters
    ----------
    path : str or Path
    pulse_channel : str, optional
        ``--pulse-channel``.
    pulse_polarity : {"positive", "negative"}, optional
        ``--pulse-polarity``.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file or folder")
    kind = _kind(path)
    for flag, value in (("--pulse-channel", pulse_channel), ("--pulse-polarity", pulse_polarity)):
        if value is not None and kind not in ("c3d", "session"):
            raise ValueError(f"{path}: {flag} applies to a C3D file or a session, not to a {kind}")
    if kind == "c3d":
        if pulse_polarity is not None and pulse_channel is None:
            raise ValueError(f"{path}: --pulse-polarity needs --pulse-channel (the channel it applies to)")
        return c3d_summary(path, pulse_channel=pulse_channel, pulse_polarity=pulse_polarity or POLARITIES[0])
    if kind == "dicom":
        return dicom_summary(path)
    if kind == "volume":
        return volume_summary(path)
    if kind == "mesh":
        return mesh_summary(path)
    return session_summary(path, pulse_channel=pulse_channel, pulse_polarity=pulse_polarity)


def _kind(path: Path) -> str:
    name = path.name.lower()
    if path.is_dir():
        if (path / "session.yaml").is_file():
            return "session"
        first = next((p for p in sorted(path.iterdir()) if p.is_file() and _is_dicom(p)), None)
        if first is None:
            raise ValueError(f"{path}: neither a session folder (no session.yaml) nor a folder of DICOM files")
        return "volume" if _dicom_modality(first) in _VOLUME_MODALITIES else "dicom"
    if name.endswith(_C3D_SUFFIXES):
        return "c3d"
    if name.endswith(_VOLUME_SUFFIXES):
        return "volume"
    if name.endswith(_MESH_SUFFIXES):
        return "mesh"
    if name.endswith(_SESSION_SUFFIXES):
        return "session"
    if name.endswith((".dcm", ".dicom", ".ima")) or _is_dicom(path):
        return "dicom"
    with path.open("rb") as f:
        head = f.read(2)
    if len(head) == 2 and head[1] == 0x50:
        return "c3d"
    raise ValueError(f"{path}: unknown file type (expected .c3d, DICOM, .nii/.nii.gz, .stl/.ply/.obj, a "
                     f"session folder or session.yaml)")


def _is_dicom(p: Path) -> bool:
    try:
        with p.open("rb") as f:
            f.seek(128)
            return f.read(4) == b"DICM"
    except OSError:
        return False


def _dicom_modality(p: Path) -> str:
    import pydicom

    try:
        return str(pydicom.dcmread(p, stop_before_pixels=True, specific_tags=["Modality"]).get("Modality", ""))
    except Exception:  # an unreadable file is reported properly by the reader that follows
        return ""


def c3d_summary(path: Path, *, pulse_channel: str | None = None, pulse_polarity: str = POLARITIES[0],
                marker_trial: bool = False) -> dict[str, Any]:
    """The ``"c3d"`` summary of ``fluo info`` (keys in the module docstring).

    Parameters
    ----------
    path : Path
        The C3D file.
    pulse_channel : str, optional
        Analog channel to detect exposure pulses on (adds ``pulses``).
    pulse_polarity : {"positive", "negative"}
        Of ``pulse_channel``: ``"negative"`` for an active-low channel.
    marker_trial : bool
        Refuse an analog-only file (no points, POINT:RATE 0): a session's C3D must hold markers.

    Returns
    -------
    dict
        JSON-ready.

    Raises
    ------
    ValueError
        The reader's one-line reasons (truncated, not a C3D file, analog-only with ``marker_trial``).
    """
    from fluo_common.io.c3d import read_c3d
    from fluo_common.io.pulses import pulse_times_from_c3d

    trial = read_c3d(path, allow_analog_only=not marker_trial)
    out = _trial_summary(trial)
    if pulse_channel is not None:
        times = pulse_times_from_c3d(trial, pulse_channel, polarity=pulse_polarity)
        out["pulses"] = _pulses(times, channel=pulse_channel, polarity=pulse_polarity)
    return out


def _trial_summary(trial) -> dict[str, Any]:
    markers = [n for n, k in enumerate(trial.kinds) if k == "marker"]
    occluded = float(1.0 - trial.visible[:, markers].mean()) if markers and trial.n_frames else 0.0
    out: dict[str, Any] = {
        "kind": "c3d",
        "path": str(trial.path),
        "point_rate_hz": trial.point_rate_hz,
        "frame_rate_hz": trial.frame_rate_hz,
        "analog_only": trial.analog_only,
        "frames": trial.n_frames,
        "frames_source": trial.frames_source,
        "first_frame": trial.first_frame,
        "start_s": round(trial.first_frame / trial.frame_rate_hz, 9),
        "duration_s": round(trial.duration_s, 6),
        "labels": trial.labels,
        "marker_labels": trial.marker_labels,
        "occluded_fraction": round(occluded, 6),
        "analog_rate_hz": trial.analog_rate_hz,
        "analog_labels": trial.analog_labels,
        "warnings": list(trial.warnings),
    }
    return out


def _pulses(times_ns: np.ndarray, *, channel: str | None = None, polarity: str | None = None,
            file: Path | None = None) -> dict[str, Any]:
    """The ``pulses`` object: from an analog ``channel`` (with its ``polarity``) or a pulse ``file``."""
    d = np.diff(times_ns) / NS_PER_MS
    return {
        "source": "file" if file is not None else "channel",
        "channel": channel,
        "polarity": polarity if file is None else None,
        "file": str(file) if file is not None else None,
        "count": int(times_ns.size),
        "times_s": [round(float(t) / NS_PER_S, 9) for t in times_ns],
        "mean_interval_ms": round(float(d.mean()), 4) if d.size else None,
    }


def dicom_summary(path: Path) -> dict[str, Any]:
    from fluo_common.io.dicom import read_fluoro

    s = read_fluoro(path)
    return {
        "kind": "dicom",
        "path": str(path),
        "frames": s.n_frames,
        "rows": s.rows,
        "columns": s.columns,
        "frame_time_ms": s.frame_time_ms,
        "timing_source": s.timing_source,
        "sid_mm": s.sid_mm,
        "pixel_spacing_mm": list(s.pixel_spacing_mm) if s.pixel_spacing_mm is not None else None,
        "source_to_patient_mm": s.source_to_patient_mm,
        "bits_stored": s.bits_stored,
        "transfer_syntax": s.transfer_syntax,
        "modality": s.modality,
        "first_acquisition_index": int(s.acquisition_indices[0]) if s.n_frames else None,
        "missing_frames": [int(i) for i in s.missing_indices],
    }


def volume_summary(path: Path) -> dict[str, Any]:
    from fluo_common.io.volume import read_volume

    v = read_volume(path)
    return {
        "kind": "volume",
        "path": str(path),
        "shape": list(v.shape),
        "spacing_mm": [float(x) for x in v.spacing_mm],
        "dtype": str(v.data.dtype),
        "extent_mm": [round(float(x), 4) for x in v.extent_mm],
        "value_range": [_num(v.data.min()), _num(v.data.max())] if v.data.size else None,
        "nonzero_voxels": int(np.count_nonzero(v.data)),
    }


def mesh_summary(path: Path) -> dict[str, Any]:
    from fluo_common.io.mesh import read_mesh

    m = read_mesh(path)  # refuses open, non-manifold, degenerate or inconsistently wound surfaces
    return {
        "kind": "mesh",
        "path": str(path),
        "vertices": m.n_vertices,
        "faces": m.n_faces,
        "watertight": True,
        "volume_mm3": round(m.volume_mm3, 3),
        "volume_cm3": round(m.volume_mm3 / 1000.0, 6),
        "area_mm2": round(m.area_mm2, 3),
        "extent_mm": [round(float(x), 4) for x in m.extent_mm],
        "bounds_mm": [[round(float(x), 4) for x in row] for row in m.bounds_mm],
        "centre_mm": [round(float(x), 4) for x in m.centre_mm],
        "sha256": m.sha256,
    }


def _bone_summary(path: Path) -> dict[str, Any]:
    return mesh_summary(path) if path.name.lower().endswith(_MESH_SUFFIXES) else volume_summary(path)


def session_summary(path: Path, *, pulse_channel: str | None = None,
                    pulse_polarity: str | None = None) -> dict[str, Any]:
    """The ``"session"`` summary; ``pulse_channel``/``pulse_polarity`` override the session's pulse source."""
    from fluo_common.io.c3d import read_c3d
    from fluo_common.io.pulses import session_pulse_times
    from fluo_common.session import load_session

    s = load_session(path)
    trial = read_c3d(s.c3d_path)  # a marker trial: an analog-only C3D is refused
    c3d = _trial_summary(trial)
    times = session_pulse_times(s, trial, channel=pulse_channel, polarity=pulse_polarity)
    if pulse_channel is None and s.pulses_path is not None:
        channel, polarity = None, None
        pulses = _pulses(times, file=s.pulses_path)
        source = f"{s.pulses_path.name}"
    else:
        channel, polarity = pulse_channel or s.pulse_channel, pulse_polarity or s.pulse_polarity
        pulses = c3d["pulses"] = _pulses(times, channel=channel, polarity=polarity)
        source = repr(channel)
    fluoro = dicom_summary(s.fluoro_path)
    files: dict[str, Any] = {"c3d": c3d, "fluoro": fluoro}
    if s.bone_path is not None:
        files["bone"] = _bone_summary(s.bone_path)
    if s.bone_mesh_path is not None:
        files["bone_mesh"] = mesh_summary(s.bone_mesh_path)
    if s.bone_ct_path is not None:
        files["bone_ct"] = volume_summary(s.bone_ct_path)
    warnings = list(c3d["warnings"])
    n_pulses = pulses["count"]
    n_expected = fluoro["frames"] + len(fluoro["missing_frames"])
    if n_pulses != n_expected:
        warnings.append(f"{n_pulses} pulses in {source} but {n_expected} acquired frames "
                        f"({fluoro['frames']} present)")
    frame_ns = trial.frame_times_ns()
    if times.size and frame_ns.size:
        outside = int(np.count_nonzero((times < frame_ns[0]) | (times > frame_ns[-1])))
        if outside:
            warnings.append(f"{outside} of {n_pulses} exposure times in {source} are outside the C3D's time "
                            f"range ({frame_ns[0] / NS_PER_S:.4f} to {frame_ns[-1] / NS_PER_S:.4f} s): no "
                            f"markers to pair them with")
    if fluoro["sid_mm"] is not None and abs(fluoro["sid_mm"] - s.sid_mm) > 0.5:
        warnings.append(f"sid_mm is {s.sid_mm:g} in session.yaml, {fluoro['sid_mm']:g} in the DICOM")
    if fluoro["pixel_spacing_mm"] is not None and not np.allclose(fluoro["pixel_spacing_mm"],
                                                                  s.pixel_spacing_mm, rtol=1e-3):
        warnings.append(f"pixel_spacing_mm is {list(s.pixel_spacing_mm)} in session.yaml, "
                        f"{fluoro['pixel_spacing_mm']} in the DICOM")
    missing_labels = [m for m in s.tube_markers if m not in c3d["labels"]]
    if missing_labels:
        warnings.append(f"tube markers not in the C3D: {', '.join(missing_labels)}")
    return {
        "kind": "session",
        "path": str(path),
        "session_kind": s.kind,
        "subject": s.subject,
        "trial": s.trial,
        "leg": s.leg,
        "view": s.view,
        "sid_mm": s.sid_mm,
        "pixel_spacing_mm": list(s.pixel_spacing_mm),
        "pulse_channel": channel,
        "pulse_polarity": polarity,
        "pulses_file": str(s.pulses_path) if channel is None else None,
        "calibration_file": str(s.calibration_file) if s.calibration_file else None,
        "box_session": str(s.box_session) if s.box_session else None,
        "tube_markers": list(s.tube_markers),
        "has_truth": s.has_truth,
        "pulses": pulses,
        "files": files,
        "warnings": warnings,
    }


def _num(x) -> float | int:
    x = x.item() if hasattr(x, "item") else x
    return x if isinstance(x, int) else float(x)


# --- text ----------------------------------------------------------------------------------------------


def _short_list(items: list, n: int = 12) -> str:
    if not items:
        return "none"
    s = ", ".join(str(i) for i in items[:n])
    return s + (f", ... ({len(items)} in all)" if len(items) > n else "")


def _text(info: dict[str, Any], indent: str = "") -> str:
    k = info["kind"]
    lines = []
    if k == "c3d":
        lines += _c3d_lines(info)
    elif k == "dicom":
        sp = info["pixel_spacing_mm"]
        lines += [
            f"{info['path']}: DICOM {info['modality'] or 'image'} series ({info['transfer_syntax']})",
            f"  frames: {info['frames']} of {info['rows']} x {info['columns']} px, {info['bits_stored']} bits",
            f"  frame time: {_opt(info['frame_time_ms'], 'ms')}; frame times from "
            f"{info['timing_source'] or 'nothing (all at 0)'}",
            f"  SID: {_opt(info['sid_mm'], 'mm')}; pixel spacing: "
            f"{f'{sp[0]:g} x {sp[1]:g} mm' if sp else 'absent'}; source to patient: "
            f"{_opt(info['source_to_patient_mm'], 'mm')}",
        ]
        if info["missing_frames"]:
            lines.append(f"  missing acquisition frames: {_short_list(info['missing_frames'])}")
    elif k == "volume":
        sh, sp = info["shape"], info["spacing_mm"]
        lines += [
            f"{info['path']}: volume (RAS, bone frame at its centre)",
            f"  shape: {sh[0]} x {sh[1]} x {sh[2]} voxels of {sp[0]:g} x {sp[1]:g} x {sp[2]:g} mm, {info['dtype']}",
            f"  extent: {' x '.join(f'{e:g}' for e in info['extent_mm'])} mm; values {info['value_range']}, "
            f"{info['nonzero_voxels']} non-zero voxels",
        ]
    elif k == "mesh":
        c = info["centre_mm"]
        lines += [
            f"{info['path']}: surface mesh (mm; bone frame at its bounding-box centre)",
            f"  {info['vertices']} vertices, {info['faces']} faces, watertight: "
            f"{'yes' if info['watertight'] else 'no'}",
            f"  volume: {info['volume_mm3']:.1f} mm³ ({info['volume_cm3']:.2f} cm³); area {info['area_mm2']:.1f} mm²",
            f"  extent: {' x '.join(f'{e:g}' for e in info['extent_mm'])} mm; bounding-box centre (bone-frame "
            f"origin): ({c[0]:g}, {c[1]:g}, {c[2]:g}) mm",
            f"  sha256: {info['sha256']}",
        ]
    else:
        lines += [
            f"{info['path']}: {info['session_kind']} session, subject {info['subject']}, trial {info['trial']}, "
            f"{info['leg']} leg, {info['view']} view",
            f"  SID {info['sid_mm']:g} mm, pixel spacing {info['pixel_spacing_mm']} mm, pulses "
            f"{_pulse_source(info['pulses'])}; calibration: {info['calibration_file'] or 'none'}; "
            f"truth: {'yes' if info['has_truth'] else 'no'}",
        ]
        if info["pulses_file"] is not None:
            lines.append(_pulse_line(info["pulses"]))
        for key in ("c3d", "fluoro", "bone", "bone_mesh", "bone_ct"):
            if key in info["files"]:
                lines.append(_text(info["files"][key], "  "))
        lines += [f"  warning: {w}" for w in info["warnings"]]
    return "\n".join(indent + line for line in lines)


def _c3d_lines(info: dict[str, Any]) -> list[str]:
    lines = []
    if info["analog_only"]:
        lines += [
            f"{info['path']}: C3D file, analog only (no points, POINT:RATE 0)",
            f"  frames: {info['frames']} at {info['frame_rate_hz']:g} Hz from frame {info['first_frame']}"
            f" (t = {info['start_s']:.3f} s), {info['duration_s']:.3f} s; frame count from "
            f"{info['frames_source']}",
        ]
    else:
        lines += [
            f"{info['path']}: C3D trial",
            f"  points: {len(info['labels'])} ({len(info['marker_labels'])} markers) at {info['point_rate_hz']:g} Hz,"
            f" {info['frames']} frames from frame {info['first_frame']} (t = {info['start_s']:.3f} s),"
            f" {info['duration_s']:.3f} s; frame count from {info['frames_source']}",
            f"  markers: {_short_list(info['marker_labels'])}",
            f"  occluded: {100 * info['occluded_fraction']:.1f} % of marker samples",
        ]
    if info["analog_rate_hz"] is None:
        lines.append("  analog: none")
    else:
        lines.append(f"  analog: {len(info['analog_labels'])} channels at {info['analog_rate_hz']:g} Hz: "
                     f"{_short_list(info['analog_labels'])}")
    if "pulses" in info:
        lines.append(_pulse_line(info["pulses"]))
    return lines + [f"  warning: {w}" for w in info["warnings"]]


def _pulse_source(p: dict[str, Any]) -> str:
    if p["source"] == "file":
        return f"from file {p['file']}"
    return f"on {p['channel']!r}" + (" (negative polarity)" if p["polarity"] == "negative" else "")


def _pulse_line(p: dict[str, Any]) -> str:
    first = f", first at {p['times_s'][0]:.4f} s" if p["count"] else ""
    mean = f", mean interval {p['mean_interval_ms']:.2f} ms" if p["mean_interval_ms"] is not None else ""
    where = "exposure times in the file" if p["source"] == "file" else f"pulses {_pulse_source(p)}"
    return f"  {where}: {p['count']}{first}{mean}"


def _opt(v, unit: str) -> str:
    return "absent" if v is None else f"{v:g} {unit}"


if __name__ == "__main__":
    sys.exit(main())
