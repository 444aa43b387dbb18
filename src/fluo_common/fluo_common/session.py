"""The ``session.yaml`` schema: what a lab hands over with a recorded trial.

Example (every key documented in ``bags/README.md``)::

    format: fluo-session/1
    kind: walk                  # walk | box | pendulum
    subject: P001               # pseudonym, never a name
    trial: walk01
    leg: left                   # target leg: left | right
    view: lateral               # lateral | ap
    sid_mm: 1400.0              # nominal source-to-image distance, as the system reports it
    pixel_spacing_mm: 0.32      # detector pixel spacing (a number or [row, column])
    pulse_channel: XRAY_SYNC    # C3D analog channel carrying one pulse per exposure ...
    pulse_polarity: positive    # optional: positive (active-high, the default) | negative (active-low)
    files:
      c3d: trial.c3d            # paths relative to the session folder
      fluoro: fluoro            # a folder of per-frame DICOM files or one multi-frame file
      bone: bone/femur.nii.gz   # segmented bone model (walk sessions): a NIfTI file (.nii, .nii.gz),
                                # a DICOM folder or a closed STL/PLY/OBJ surface mesh (mm, RAS axes)
      bone_mesh: bone/femur.stl # optional: a surface mesh of the same bone, in the same scanner
                                # coordinates as the volume (STL/PLY/OBJ)
      bone_ct: bone/ct.nii.gz   # optional: a CT-like intensity volume of the bone (NIfTI or DICOM folder)
      # pulses: pulses.csv      # ... or, instead of pulse_channel, a CSV of exposure times (s, MoCap clock)
    calibration:
      file: ../box/calibration.yaml   # written by `fluo calibrate`, optional
      box_session: ../box             # optional
      tube_markers: [TUBE1, TUBE2, TUBE3, TUBE4]

Exactly one pulse source: ``pulse_channel`` (with ``pulse_polarity``) or ``files.pulses`` (the CSV format
is in :mod:`fluo_common.io.pulses`; :func:`fluo_common.io.pulses.session_pulse_times` reads either).

Validation errors name the file and the field (:class:`SessionError`). A bone model given as a mesh
is voxelised on reading (:func:`fluo_common.io.volume.read_volume`); its bone frame is the mesh's
coordinates minus the centre of its axis-aligned bounding box (:mod:`fluo_common.io.volume`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from fluo_common.io.pulses import POLARITIES

__all__ = ["FORMAT", "KINDS", "LEGS", "MESH_SUFFIXES", "VIEWS", "VOLUME_SUFFIXES", "Session", "SessionError",
           "load_session"]

FORMAT = "fluo-session/1"
KINDS = ("walk", "box", "pendulum")
LEGS = ("left", "right")
VIEWS = ("lateral", "ap")
#: File endings of a bone volume file (a DICOM series is a folder) and of a surface mesh.
VOLUME_SUFFIXES = (".nii", ".nii.gz")
MESH_SUFFIXES = (".stl", ".ply", ".obj")


class SessionError(ValueError):
    """A session file is missing, malformed or refers to missing files."""

    def __init__(self, path: Path | str, field_name: str | None, message: str):
        self.path = Path(path)
        self.field = field_name
        where = f"{self.path}" + (f": field '{field_name}'" if field_name else "")
        super().__init__(f"{where}: {message}")


@dataclass(frozen=True)
class Session:
    """A validated session; all paths are absolute.

    Attributes
    ----------
    root : Path
        The session folder.
    kind, subject, trial, leg, view : str
    sid_mm : float
        Nominal SID (mm).
    pixel_spacing_mm : tuple[float, float]
        (row, column) spacing in mm.
    pulse_channel : str or None
        The C3D analog channel with the exposure pulses; None when ``files.pulses`` is given.
    c3d_path, fluoro_path : Path
    bone_path : Path or None
        The bone model: NIfTI file, DICOM folder or STL/PLY/OBJ mesh.
    bone_mesh_path : Path or None
        ``files.bone_mesh``: a surface mesh of the same bone (same scanner coordinates as the volume).
    bone_ct_path : Path or None
        ``files.bone_ct``: a CT-like intensity volume (NIfTI file or DICOM folder).
    pulse_polarity : {"positive", "negative"}
        Of the pulse channel: ``"negative"`` for an active-low channel (default ``"positive"``).
    pulses_path : Path or None
        ``files.pulses``: a CSV of exposure times (s, MoCap clock), instead of a pulse channel.
    calibration_file, box_session : Path or None
    tube_markers : tuple[str, ...]
    truth_dir : Path
        ``truth/`` (exists only for phantoms; only evaluation tools may read it).
    raw : dict
        The parsed YAML.
    """

    root: Path
    kind: str
    subject: str
    trial: str
    leg: str
    view: str
    sid_mm: float
    pixel_spacing_mm: tuple[float, float]
    pulse_channel: str | None
    c3d_path: Path
    fluoro_path: Path
    bone_path: Path | None
    calibration_file: Path | None
    box_session: Path | None
    tube_markers: tuple[str, ...]
    raw: dict[str, Any] = field(repr=False, compare=False)
    bone_mesh_path: Path | None = None
    bone_ct_path: Path | None = None
    pulse_polarity: str = POLARITIES[0]
    pulses_path: Path | None = None

    @property
    def pulse_source(self) -> str:
        """The pulse source in words: ``"C3D channel 'XRAY_SYNC' (positive)"`` or ``"file /.../pulses.csv"``."""
        if self.pulses_path is not None:
            return f"file {self.pulses_path}"
        return f"C3D channel {self.pulse_channel!r} ({self.pulse_polarity})"

    @property
    def truth_dir(self) -> Path:
        return self.root / "truth"

    @property
    def has_truth(self) -> bool:
        return self.truth_dir.is_dir()

    @property
    def leg_prefix(self) -> str:
        """Marker-label side prefix of the target leg: ``"L"`` or ``"R"``."""
        return "L" if self.leg == "left" else "R"


def _req(d: dict, key: str, path: Path, prefix: str = "") -> Any:
    name = f"{prefix}{key}"
    if key not in d or d[key] is None:
        raise SessionError(path, name, "is missing")
    return d[key]


def _str(d: dict, key: str, path: Path, *, choices=None, prefix: str = "", required: bool = True) -> str | None:
    name = f"{prefix}{key}"
    if not required and d.get(key) is None:
        return None
    v = _req(d, key, path, prefix)
    if not isinstance(v, str) or not v.strip():
        raise SessionError(path, name, f"must be a non-empty string, got {v!r}")
    if choices and v not in choices:
        raise SessionError(path, name, f"must be one of {', '.join(choices)}; got {v!r}")
    return v


def _positive(v: Any, path: Path, name: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise SessionError(path, name, f"must be a number, got {v!r}")
    if not v > 0:
        raise SessionError(path, name, f"must be positive, got {v!r}")
    return float(v)


def _file(root: Path, rel: Any, path: Path, name: str, *, must_exist: bool = True) -> Path:
    if not isinstance(rel, str) or not rel:
        raise SessionError(path, name, f"must be a relative path string, got {rel!r}")
    p = (root / rel).resolve()
    if must_exist and not p.exists():
        raise SessionError(path, name, f"refers to {p}, which does not exist")
    return p


_BONE_KINDS = {
    (True, True): "a NIfTI, DICOM folder or STL/PLY/OBJ mesh (.nii, .nii.gz, a folder, .stl, .ply, .obj)",
    (False, True): "a NIfTI or DICOM folder (.nii, .nii.gz or a folder of DICOM files)",
    (True, False): "an STL/PLY/OBJ mesh (.stl, .ply, .obj)",
}


def _bone_file(root: Path, rel: Any, path: Path, name: str, *, mesh: bool, volume: bool) -> Path:
    """An existing bone file whose kind (volume file, DICOM folder, mesh) is one the field accepts."""
    p = _file(root, rel, path, name)
    low = p.name.lower()
    if (volume and (p.is_dir() or low.endswith(VOLUME_SUFFIXES))) or (
            mesh and p.is_file() and low.endswith(MESH_SUFFIXES)):
        return p
    raise SessionError(path, name, f"must be {_BONE_KINDS[mesh, volume]}; got {p}")


def load_session(path: str | Path) -> Session:
    """Read and validate a session folder (or its ``session.yaml``).

    Raises
    ------
    SessionError
        Naming the file and the field for every problem found first.
    """
    path = Path(path)
    if path.is_dir():
        path = path / "session.yaml"
    if not path.is_file():
        raise SessionError(path, None, "no such session file")
    try:
        raw = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise SessionError(path, None, f"is not valid YAML ({exc.__class__.__name__}: {exc})") from None
    if not isinstance(raw, dict):
        raise SessionError(path, None, "must be a YAML mapping")
    root = path.parent.resolve()
    fmt = raw.get("format")
    if fmt != FORMAT:
        raise SessionError(path, "format", f"must be {FORMAT!r}, got {fmt!r}")
    kind = _str(raw, "kind", path, choices=KINDS)
    subject = _str(raw, "subject", path)
    trial = _str(raw, "trial", path)
    leg = _str(raw, "leg", path, choices=LEGS)
    view = _str(raw, "view", path, choices=VIEWS)
    sid = _positive(_req(raw, "sid_mm", path), path, "sid_mm")
    sp_raw = _req(raw, "pixel_spacing_mm", path)
    if isinstance(sp_raw, list):
        if len(sp_raw) != 2:
            raise SessionError(path, "pixel_spacing_mm", f"must be a number or [row, column], got {sp_raw!r}")
        sp = tuple(_positive(v, path, "pixel_spacing_mm") for v in sp_raw)
    else:
        v = _positive(sp_raw, path, "pixel_spacing_mm")
        sp = (v, v)
    files = _req(raw, "files", path)
    if not isinstance(files, dict):
        raise SessionError(path, "files", "must be a mapping with c3d, fluoro and (for walk) bone "
                           "(a NIfTI, DICOM folder or STL/PLY/OBJ mesh)")
    pulse, polarity, pulses = _pulse_source(raw, files, root, path)
    c3d = _file(root, _req(files, "c3d", path, "files."), path, "files.c3d")
    fluoro = _file(root, _req(files, "fluoro", path, "files."), path, "files.fluoro")
    bone = None
    if kind == "walk" or files.get("bone") is not None:
        if files.get("bone") is None:
            raise SessionError(path, "files.bone", f"is missing: a {kind} session needs the bone model, "
                                                   f"{_BONE_KINDS[True, True]}")
        bone = _bone_file(root, files["bone"], path, "files.bone", mesh=True, volume=True)
    bone_mesh = None
    if files.get("bone_mesh") is not None:
        bone_mesh = _bone_file(root, files["bone_mesh"], path, "files.bone_mesh", mesh=True, volume=False)
    bone_ct = None
    if files.get("bone_ct") is not None:
        bone_ct = _bone_file(root, files["bone_ct"], path, "files.bone_ct", mesh=False, volume=True)
    calib = raw.get("calibration") or {}
    if not isinstance(calib, dict):
        raise SessionError(path, "calibration", "must be a mapping")
    cal_file = None
    if calib.get("file") is not None:
        cal_file = _file(root, calib["file"], path, "calibration.file", must_exist=False)
    box = None
    if calib.get("box_session") is not None:
        box = _file(root, calib["box_session"], path, "calibration.box_session", must_exist=False)
    tube = calib.get("tube_markers") or []
    if not isinstance(tube, list) or not all(isinstance(t, str) and t for t in tube):
        raise SessionError(path, "calibration.tube_markers", f"must be a list of marker labels, got {tube!r}")
    return Session(
        root=root, kind=kind, subject=subject, trial=trial, leg=leg, view=view, sid_mm=sid,
        pixel_spacing_mm=sp, pulse_channel=pulse, c3d_path=c3d, fluoro_path=fluoro, bone_path=bone,
        calibration_file=cal_file, box_session=box, tube_markers=tuple(tube), raw=raw,
        bone_mesh_path=bone_mesh, bone_ct_path=bone_ct, pulse_polarity=polarity, pulses_path=pulses,
    )


def _pulse_source(raw: dict, files: dict, root: Path, path: Path) -> tuple[str | None, str, Path | None]:
    """``pulse_channel`` + ``pulse_polarity`` or ``files.pulses``: exactly one source of exposure times."""
    has_channel = raw.get("pulse_channel") is not None
    has_file = files.get("pulses") is not None
    if has_channel and has_file:
        raise SessionError(path, "files.pulses", "and pulse_channel are both given; give exactly one source of "
                           "exposure times: pulse_channel (a C3D analog channel) or files.pulses (a CSV file)")
    if not has_channel and not has_file:
        raise SessionError(path, "pulse_channel", "is missing: give the C3D analog channel with one pulse per "
                           "exposure, or files.pulses (a CSV file of exposure times, s on the MoCap clock)")
    if has_file:
        if raw.get("pulse_polarity") is not None:
            raise SessionError(path, "pulse_polarity", "applies to pulse_channel only; the exposure times come "
                               "from files.pulses")
        pulses = _file(root, files["pulses"], path, "files.pulses")
        if not pulses.is_file():
            raise SessionError(path, "files.pulses", f"must be a CSV file of exposure times; {pulses} is a folder")
        return None, POLARITIES[0], pulses
    channel = _str(raw, "pulse_channel", path)
    polarity = _str(raw, "pulse_polarity", path, choices=POLARITIES, required=False) or POLARITIES[0]
    return channel, polarity, None
