"""session.yaml validation: every problem names the file and the field (fluo_common.session)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import yaml
from conftest import REPO_ROOT

from fluo_common.session import Session, SessionError, load_session

FIX = REPO_ROOT / "bags" / "fixtures"


def _base() -> dict:
    return {
        "format": "fluo-session/1",
        "kind": "walk",
        "subject": "P001",
        "trial": "walk01",
        "leg": "left",
        "view": "lateral",
        "sid_mm": 1100.0,
        "pixel_spacing_mm": 0.5,
        "pulse_channel": "XRAY_SYNC",
        "files": {"c3d": "trial.c3d", "fluoro": "fluoro.dcm", "bone": "bone/femur.nii.gz"},
        "calibration": {"file": "../box/calibration.yaml", "box_session": "../box",
                        "tube_markers": ["TUBE1", "TUBE2", "TUBE3", "TUBE4"]},
    }


@pytest.fixture
def session_dir(tmp_path) -> Path:
    d = tmp_path / "walk"
    (d / "bone").mkdir(parents=True)
    shutil.copy(FIX / "tiny_walk.c3d", d / "trial.c3d")
    shutil.copy(FIX / "tiny_fluoro.dcm", d / "fluoro.dcm")
    shutil.copy(FIX / "tiny_femur.nii.gz", d / "bone" / "femur.nii.gz")
    return d


def _write(d: Path, raw) -> Path:
    p = d / "session.yaml"
    p.write_text(raw if isinstance(raw, str) else yaml.safe_dump(raw, sort_keys=False))
    return p


def _fails(d: Path, raw, field: str | None, message: str) -> SessionError:
    p = _write(d, raw)
    with pytest.raises(SessionError) as exc:
        load_session(d)
    e = exc.value
    assert isinstance(e, ValueError)  # the fluo dispatcher prints ValueError as one line
    assert e.field == field
    text = str(e)
    assert str(p) in text, text
    if field:
        assert f"field '{field}'" in text, text
    assert message in text, text
    return e


def test_fixture_session_loads():
    s = load_session(FIX / "session")
    assert isinstance(s, Session)
    assert (s.kind, s.subject, s.trial, s.leg, s.view) == ("walk", "P001", "tiny_walk", "left", "lateral")
    assert s.sid_mm == 1100.0 and s.pixel_spacing_mm == (0.5, 0.5)
    assert s.pulse_channel == "XRAY_SYNC"
    assert s.c3d_path == (FIX / "tiny_walk.c3d").resolve() and s.c3d_path.is_file()
    assert s.fluoro_path.is_file() and s.bone_path is not None and s.bone_path.is_file()
    assert s.tube_markers == ("TUBE1", "TUBE2", "TUBE3", "TUBE4")
    assert s.calibration_file is None and s.box_session is None
    assert s.has_truth is False and s.leg_prefix == "L"


def test_full_session_loads(session_dir):
    _write(session_dir, _base())
    s = load_session(session_dir / "session.yaml")
    assert s.root == session_dir.resolve()
    assert s.calibration_file == (session_dir.parent / "box" / "calibration.yaml").resolve()
    assert s.box_session == (session_dir.parent / "box").resolve()


def test_pixel_spacing_pair(session_dir):
    raw = _base() | {"pixel_spacing_mm": [0.3, 0.4]}
    _write(session_dir, raw)
    assert load_session(session_dir).pixel_spacing_mm == (0.3, 0.4)


def test_box_session_needs_no_bone(session_dir):
    raw = _base() | {"kind": "box"}
    del raw["files"]["bone"]
    _write(session_dir, raw)
    assert load_session(session_dir).bone_path is None


@pytest.mark.parametrize("key", ["kind", "subject", "trial", "leg", "view", "sid_mm", "pixel_spacing_mm",
                                 "pulse_channel", "files"])
def test_missing_field(session_dir, key):
    raw = _base()
    del raw[key]
    _fails(session_dir, raw, key, "is missing")


@pytest.mark.parametrize("key", ["c3d", "fluoro", "bone"])
def test_missing_file_entry(session_dir, key):
    raw = _base()
    del raw["files"][key]
    _fails(session_dir, raw, f"files.{key}", "is missing")


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        ("format", "fluo-session/0", "must be 'fluo-session/1'"),
        ("kind", "run", "must be one of walk, box, pendulum"),
        ("leg", "middle", "must be one of left, right"),
        ("view", "oblique", "must be one of lateral, ap"),
        ("subject", "", "must be a non-empty string"),
        ("trial", 7, "must be a non-empty string, got 7"),
        ("pulse_channel", ["A"], "must be a non-empty string"),
        ("sid_mm", "1100", "must be a number, got '1100'"),
        ("sid_mm", -5.0, "must be positive"),
        ("sid_mm", True, "must be a number"),
        ("pixel_spacing_mm", [0.3, 0.3, 0.3], "must be a number or [row, column]"),
        ("pixel_spacing_mm", [0.3, "x"], "must be a number"),
        ("pixel_spacing_mm", 0, "must be positive"),
        ("files", ["trial.c3d"], "must be a mapping"),
        ("calibration", "box", "must be a mapping"),
    ],
)
def test_mistyped_field(session_dir, key, value, message):
    _fails(session_dir, _base() | {key: value}, key, message)


def test_missing_format_is_named(session_dir):
    raw = _base()
    del raw["format"]
    _fails(session_dir, raw, "format", "got None")


def test_mistyped_tube_markers(session_dir):
    raw = _base()
    raw["calibration"]["tube_markers"] = "TUBE1 TUBE2"
    _fails(session_dir, raw, "calibration.tube_markers", "must be a list of marker labels")


def test_mistyped_file_entry(session_dir):
    raw = _base()
    raw["files"]["c3d"] = 12
    _fails(session_dir, raw, "files.c3d", "must be a relative path string")


@pytest.mark.parametrize("key", ["c3d", "fluoro", "bone"])
def test_referenced_file_missing(session_dir, key):
    raw = _base()
    raw["files"][key] = f"nothere/{key}.bin"
    _fails(session_dir, raw, f"files.{key}", "which does not exist")


def test_not_yaml_or_not_a_mapping(session_dir):
    _fails(session_dir, "kind: [walk\n", None, "is not valid YAML")
    _fails(session_dir, "- walk\n- box\n", None, "must be a YAML mapping")


def test_no_session_file(tmp_path):
    with pytest.raises(SessionError, match=r"session\.yaml: no such session file"):
        load_session(tmp_path)


# --- bone as a mesh; the optional bone_mesh and bone_ct ------------------------------------------------


def _mesh_file(path: Path) -> Path:
    import trimesh

    trimesh.creation.box((10.0, 12.0, 30.0)).export(str(path))
    return path


def test_bone_may_be_a_mesh_or_a_dicom_folder(session_dir):
    _mesh_file(session_dir / "bone" / "femur.stl")
    _write(session_dir, _base() | {"files": _base()["files"] | {"bone": "bone/femur.stl"}})
    assert load_session(session_dir).bone_path == (session_dir / "bone" / "femur.stl").resolve()
    (session_dir / "bone" / "ct").mkdir()
    _write(session_dir, _base() | {"files": _base()["files"] | {"bone": "bone/ct"}})
    assert load_session(session_dir).bone_path == (session_dir / "bone" / "ct").resolve()


def test_optional_bone_mesh_and_ct(session_dir):
    s = load_session(_write(session_dir, _base()))
    assert s.bone_mesh_path is None and s.bone_ct_path is None
    _mesh_file(session_dir / "bone" / "femur.ply")
    shutil.copy(FIX / "tiny_femur.nii.gz", session_dir / "bone" / "ct.nii.gz")
    raw = _base()
    raw["files"] |= {"bone_mesh": "bone/femur.ply", "bone_ct": "bone/ct.nii.gz"}
    s = load_session(_write(session_dir, raw))
    assert s.bone_mesh_path == (session_dir / "bone" / "femur.ply").resolve()
    assert s.bone_ct_path == (session_dir / "bone" / "ct.nii.gz").resolve()
    assert s.bone_path == (session_dir / "bone" / "femur.nii.gz").resolve()


@pytest.mark.parametrize("key", ["bone_mesh", "bone_ct"])
def test_optional_bone_file_missing(session_dir, key):
    raw = _base()
    raw["files"][key] = f"bone/nothere_{key}.stl"
    _fails(session_dir, raw, f"files.{key}", "which does not exist")


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        ("bone", "trial.c3d", "must be a NIfTI, DICOM folder or STL/PLY/OBJ mesh"),
        ("bone_mesh", "bone/femur.nii.gz", "must be an STL/PLY/OBJ mesh"),
        ("bone_ct", "bone/femur.stl", "must be a NIfTI or DICOM folder"),
        ("bone_mesh", 3, "must be a relative path string"),
    ],
)
def test_bone_file_of_the_wrong_kind(session_dir, key, value, message):
    _mesh_file(session_dir / "bone" / "femur.stl")
    raw = _base()
    raw["files"][key] = value
    _fails(session_dir, raw, f"files.{key}", message)


def test_missing_bone_names_the_accepted_kinds(session_dir):
    raw = _base()
    del raw["files"]["bone"]
    _fails(session_dir, raw, "files.bone", "is missing: a walk session needs the bone model, a NIfTI, DICOM "
                                           "folder or STL/PLY/OBJ mesh")


# --- the pulse source: pulse_channel (+ pulse_polarity) or files.pulses ---------------------------------


def test_pulse_polarity_defaults_to_positive_and_accepts_negative(session_dir):
    s = load_session(_write(session_dir, _base()))
    assert (s.pulse_channel, s.pulse_polarity, s.pulses_path) == ("XRAY_SYNC", "positive", None)
    assert s.pulse_source == "C3D channel 'XRAY_SYNC' (positive)"
    s = load_session(_write(session_dir, _base() | {"pulse_polarity": "negative"}))
    assert s.pulse_polarity == "negative"


@pytest.mark.parametrize("value", ["low", "Negative", "active-low", 1, True])
def test_pulse_polarity_accepts_nothing_else(session_dir, value):
    message = "must be one of positive, negative" if isinstance(value, str) else "must be a non-empty string"
    _fails(session_dir, _base() | {"pulse_polarity": value}, "pulse_polarity", message)


def _with_pulse_file(raw: dict, rel: str = "pulses.csv") -> dict:
    raw = dict(raw)
    del raw["pulse_channel"]
    raw["files"] = raw["files"] | {"pulses": rel}
    return raw


def test_pulse_file_instead_of_a_channel(session_dir):
    (session_dir / "pulses.csv").write_text("time_s\n2.6\n2.7\n")
    s = load_session(_write(session_dir, _with_pulse_file(_base())))
    assert s.pulse_channel is None and s.pulses_path == (session_dir / "pulses.csv").resolve()
    assert s.pulse_source == f"file {s.pulses_path}"


def test_pulse_file_missing_or_a_folder(session_dir):
    _fails(session_dir, _with_pulse_file(_base()), "files.pulses", "which does not exist")
    (session_dir / "pulses").mkdir()
    _fails(session_dir, _with_pulse_file(_base(), "pulses"), "files.pulses", "is a folder")


def test_exactly_one_pulse_source(session_dir):
    (session_dir / "pulses.csv").write_text("time_s\n2.6\n")
    raw = _base()
    raw["files"] = raw["files"] | {"pulses": "pulses.csv"}
    _fails(session_dir, raw, "files.pulses", "and pulse_channel are both given; give exactly one")
    raw = _base()
    del raw["pulse_channel"]
    _fails(session_dir, raw, "pulse_channel", "is missing: give the C3D analog channel with one pulse per "
                                              "exposure, or files.pulses")


def test_polarity_with_a_pulse_file_is_refused(session_dir):
    (session_dir / "pulses.csv").write_text("time_s\n2.6\n")
    _fails(session_dir, _with_pulse_file(_base()) | {"pulse_polarity": "negative"}, "pulse_polarity",
           "applies to pulse_channel only")
