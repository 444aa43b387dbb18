"""``fluo info``: JSON keys per kind, text output, and one-line errors through the ``fluo`` dispatcher."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO_ROOT, shared_file

from fluo_mocap_bringup.cli import main as fluo

FIX = REPO_ROOT / "bags" / "fixtures"


def _json(capsys, *args) -> dict:
    rc = fluo(["info", *map(str, args), "--json"])
    out = capsys.readouterr()
    assert rc == 0, out.err
    return json.loads(out.out)


def _error(capsys, *args) -> str:
    rc = fluo(["info", *map(str, args)])
    out = capsys.readouterr()
    assert rc == 2
    lines = out.err.strip().splitlines()
    assert len(lines) == 1, out.err  # one line, no traceback
    assert lines[0].startswith("fluo info: error: ")
    return lines[0]


def test_c3d_json(capsys):
    d = _json(capsys, FIX / "tiny_walk.c3d")
    for key in ("kind", "point_rate_hz", "frames", "first_frame", "labels", "analog_rate_hz", "analog_labels"):
        assert key in d
    assert d["kind"] == "c3d"
    assert (d["point_rate_hz"], d["frames"], d["first_frame"]) == (100.0, 150, 250)
    assert "LKNM" in d["labels"] and d["analog_labels"] == ["XRAY_SYNC", "FZ1"]
    assert d["analog_rate_hz"] == 1000.0
    assert "pulses" not in d


def test_c3d_json_with_pulses(capsys):
    d = _json(capsys, FIX / "tiny_walk.c3d", "--pulse-channel", "XRAY_SYNC")
    p = d["pulses"]
    assert set(p) >= {"channel", "count", "times_s"}
    assert p["channel"] == "XRAY_SYNC" and p["count"] == 22 and len(p["times_s"]) == 22
    np.testing.assert_allclose(p["times_s"], 2.53 + np.arange(22) / 15.0, atol=1e-4)


def test_dicom_json(capsys):
    d = _json(capsys, FIX / "tiny_fluoro.dcm")
    for key in ("kind", "frames", "rows", "columns", "frame_time_ms", "sid_mm", "pixel_spacing_mm"):
        assert key in d
    assert d["kind"] == "dicom"
    assert (d["frames"], d["rows"], d["columns"]) == (22, 40, 48)
    assert d["sid_mm"] == 1100.0 and d["pixel_spacing_mm"] == [0.5, 0.5]
    d = _json(capsys, FIX / "tiny_fluoro_frames")
    assert d["frames"] == 7 and d["missing_frames"] == [4]


def test_volume_json(capsys):
    d = _json(capsys, FIX / "tiny_femur.nii.gz")
    assert d["kind"] == "volume" and d["shape"] == [20, 18, 40] and d["spacing_mm"] == [1.5, 1.5, 1.5]


def test_session_json(capsys):
    for target in (FIX / "session", FIX / "session" / "session.yaml"):
        d = _json(capsys, target)
        assert d["kind"] == "session"
        assert (d["session_kind"], d["subject"], d["leg"], d["view"]) == ("walk", "P001", "left", "lateral")
        assert d["pulses"]["count"] == 22 == d["files"]["fluoro"]["frames"]
        assert d["files"]["c3d"]["kind"] == "c3d" and d["files"]["bone"]["kind"] == "volume"
        assert d["warnings"] == []
        assert d["has_truth"] is False


def test_text_output(capsys):
    assert fluo(["info", str(FIX / "session")]) == 0
    out = capsys.readouterr().out
    assert "walk session, subject P001" in out and "pulses on 'XRAY_SYNC': 22" in out
    assert fluo(["info", str(FIX / "tiny_fluoro_frames")]) == 0
    assert "missing acquisition frames: 4" in capsys.readouterr().out


def test_help_teaches(capsys):
    with pytest.raises(SystemExit) as exc:
        fluo(["info", "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "--pulse-channel" in out and "Examples" in out and "pixel_spacing_mm" in out


def test_real_files_json(capsys, shared_data):
    d = _json(capsys, shared_file(shared_data, "dicom/XA_multiframe_96f_jpeg_rubo_0002.dcm"))
    assert (d["frames"], d["frame_time_ms"]) == (96, 33.0)
    assert d["sid_mm"] is None and d["pixel_spacing_mm"] is None
    rc = fluo(["info", str(shared_file(shared_data, "dicom/MG_geometry_tags_fodicom.dcm")), "--json"])
    raw = capsys.readouterr().out
    assert rc == 0 and "AAAAAA" not in raw and "202009101100" not in raw  # patient tags never shown
    d = json.loads(raw)
    assert d["sid_mm"] == 650.0 and d["pixel_spacing_mm"] == [0.085, 0.085]
    d = _json(capsys, shared_file(shared_data, "c3d/pyCGM_Movement_trial.c3d"))
    assert (d["point_rate_hz"], d["frames"], len(d["analog_labels"])) == (120.0, 323, 69)
    d = _json(capsys, shared_file(shared_data, "c3d/pyCGM_59993_Frame_Static.c3d"))
    assert d["analog_rate_hz"] is None and d["analog_labels"] == []
    d = _json(capsys, shared_file(shared_data, "volume/example_ct_sm.nii.gz"))
    assert d["shape"] == [122, 101, 30] and d["spacing_mm"] == [3.0, 3.0, 3.0]


def _box_stl(path: Path, shift=(0.0, 0.0, 0.0), drop_face: bool = False) -> Path:
    import trimesh

    box = trimesh.creation.box((20.0, 30.0, 40.0))
    faces = box.faces[1:] if drop_face else box.faces
    trimesh.Trimesh(box.vertices + np.asarray(shift), faces, process=False).export(str(path))
    return path


def test_mesh_json_and_text(capsys, tmp_path):
    p = _box_stl(tmp_path / "femur.stl", shift=(1.0, -2.0, 3.0))
    d = _json(capsys, p)
    assert d["kind"] == "mesh" and d["path"] == str(p)
    assert (d["vertices"], d["faces"], d["watertight"]) == (8, 12, True)
    assert d["volume_mm3"] == pytest.approx(24000.0) and d["volume_cm3"] == pytest.approx(24.0)
    assert d["area_mm2"] == pytest.approx(2 * (600 + 800 + 1200))
    assert d["extent_mm"] == [20.0, 30.0, 40.0] and d["centre_mm"] == [1.0, -2.0, 3.0]
    assert d["bounds_mm"] == [[-9.0, -17.0, -17.0], [11.0, 13.0, 23.0]]
    assert len(d["sha256"]) == 64
    assert fluo(["info", str(p)]) == 0
    out = capsys.readouterr().out
    assert "surface mesh" in out and "8 vertices, 12 faces, watertight: yes" in out
    assert "24.00 cm³" in out and "(1, -2, 3) mm" in out and d["sha256"] in out


def test_real_mesh_json(capsys, shared_data):
    d = _json(capsys, shared_file(shared_data, "bone/femur_r_TLEM2.stl"))
    assert (d["kind"], d["faces"], d["watertight"]) == ("mesh", 75486, True)
    assert 413.5 < max(d["extent_mm"]) < 414.5


def test_open_mesh_one_line(capsys, tmp_path):
    line = _error(capsys, _box_stl(tmp_path / "holey.stl", drop_face=True))
    assert "holey.stl" in line and "open mesh" in line and "not watertight" in line


def _mesh_session(tmp_path: Path, **files: str) -> Path:
    import yaml

    d = tmp_path / "walk"
    d.mkdir()
    raw = yaml.safe_load((FIX / "session" / "session.yaml").read_text())
    raw["files"] = {"c3d": str(FIX / "tiny_walk.c3d"), "fluoro": str(FIX / "tiny_fluoro.dcm"), **files}
    (d / "session.yaml").write_text(yaml.safe_dump(raw))
    return d


def test_session_with_mesh_bone_and_optional_files(capsys, tmp_path):
    stl = _box_stl(tmp_path / "femur.stl")
    d = _json(capsys, _mesh_session(tmp_path, bone=str(stl)))
    assert d["files"]["bone"]["kind"] == "mesh" and d["files"]["bone"]["faces"] == 12
    assert "bone_mesh" not in d["files"] and "bone_ct" not in d["files"]
    shutil.rmtree(tmp_path / "walk")
    session = _mesh_session(tmp_path, bone=str(FIX / "tiny_femur.nii.gz"), bone_mesh=str(stl),
                            bone_ct=str(FIX / "tiny_femur.nii.gz"))
    d = _json(capsys, session)
    f = d["files"]
    assert (f["bone"]["kind"], f["bone_mesh"]["kind"], f["bone_ct"]["kind"]) == ("volume", "mesh", "volume")
    assert f["bone_mesh"]["volume_mm3"] == pytest.approx(24000.0) and f["bone_ct"]["shape"] == [20, 18, 40]
    assert fluo(["info", str(session)]) == 0
    out = capsys.readouterr().out
    assert out.count("surface mesh") == 1 and out.count("volume (RAS") == 2


# --- errors ------------------------------------------------------------------------------------------------


def test_bad_c3d_one_line(capsys, tmp_path):
    bad = tmp_path / "broken.c3d"
    bad.write_bytes(np.random.default_rng(1).bytes(4000))
    line = _error(capsys, bad)
    assert "broken.c3d" in line and "not a C3D file" in line
    cut = tmp_path / "cut.c3d"
    cut.write_bytes((FIX / "tiny_walk.c3d").read_bytes()[:20000])
    assert "truncated" in _error(capsys, cut)


def test_bad_dicom_one_line(capsys, tmp_path):
    bad = tmp_path / "headless.dcm"
    bad.write_bytes((FIX / "tiny_fluoro.dcm").read_bytes()[132:])
    line = _error(capsys, bad)
    assert "headless.dcm" in line and "preamble" in line


def test_unknown_pulse_channel_lists_channels(capsys):
    line = _error(capsys, FIX / "tiny_walk.c3d", "--pulse-channel", "TRIGGER")
    assert "tiny_walk.c3d" in line and "'TRIGGER'" in line and "XRAY_SYNC, FZ1" in line


def test_pulse_channel_on_dicom_refused(capsys):
    assert "--pulse-channel applies to a C3D file or a session" in _error(
        capsys, FIX / "tiny_fluoro.dcm", "--pulse-channel", "XRAY_SYNC")


def test_missing_and_unknown_paths(capsys, tmp_path):
    assert "no such file" in _error(capsys, tmp_path / "nothing.c3d")
    odd = tmp_path / "notes.bin"
    odd.write_bytes(b"hello world")
    assert "unknown file type" in _error(capsys, odd)
    assert "neither a session folder" in _error(capsys, tmp_path)


def test_bad_session_one_line(capsys, tmp_path):
    (tmp_path / "session.yaml").write_text((FIX / "session" / "session.yaml").read_text().replace(
        "sid_mm: 1100.0", "sid_mm: far"))
    line = _error(capsys, tmp_path)
    assert "session.yaml: field 'sid_mm': must be a number" in line


def test_console_script_subprocess(tmp_path):
    exe = shutil.which("fluo", path=str(Path(sys.executable).parent))
    assert exe is not None, "the fluo console script is not installed next to this interpreter"
    r = subprocess.run([exe, "info", str(FIX / "tiny_walk.c3d"), "--json", "--pulse-channel", "XRAY_SYNC"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["pulses"]["count"] == 22
    bad = tmp_path / "junk.c3d"
    bad.write_bytes(b"\x00" * 1000)
    r = subprocess.run([exe, "info", str(bad)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "junk.c3d" in r.stderr and "Traceback" not in r.stderr
