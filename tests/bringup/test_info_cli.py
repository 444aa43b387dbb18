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


# --- pulses: --pulse-polarity, pulse_polarity and files.pulses ---------------------------------------------


def _active_low_c3d(path: Path) -> Path:
    """tiny_walk.c3d with its XRAY_SYNC channel turned upside down (an active-low pulse train), written with
    the phantom's C3D writer (rewriting a read file with ezc3d aborted in a long test session)."""
    from fluo_common.io.c3d import read_c3d
    from fluo_mocap_bringup.phantom.writers import write_c3d

    t = read_c3d(FIX / "tiny_walk.c3d")
    analog = np.array(t.analog, dtype=np.float64)
    i = t.analog_labels.index("XRAY_SYNC")
    analog[i] = analog[i].max() - analog[i]
    return write_c3d(path, labels=t.labels, prefix="", points_mm=np.nan_to_num(t.points_mm), visible=t.visible,
                     rate_hz=t.point_rate_hz, first_frame=t.first_frame, analog=analog, analog_labels=t.analog_labels,
                     analog_units=["V"] * len(t.analog_labels), analog_rate_hz=float(t.analog_rate_hz), subject="P001")


def test_pulse_polarity_for_an_active_low_channel(capsys, tmp_path):
    low = _active_low_c3d(tmp_path / "active_low.c3d")
    line = _error(capsys, low, "--pulse-channel", "XRAY_SYNC")
    assert "active_low.c3d: analog channel 'XRAY_SYNC'" in line and "--pulse-polarity" in line
    assert "polarity='negative'" in line
    d = _json(capsys, low, "--pulse-channel", "XRAY_SYNC", "--pulse-polarity", "negative")
    want = _json(capsys, FIX / "tiny_walk.c3d", "--pulse-channel", "XRAY_SYNC")["pulses"]
    assert d["pulses"]["polarity"] == "negative" and d["pulses"]["source"] == "channel"
    assert d["pulses"]["times_s"] == want["times_s"] and d["pulses"]["count"] == 22
    assert fluo(["info", str(low), "--pulse-channel", "XRAY_SYNC", "--pulse-polarity", "negative"]) == 0
    assert "pulses on 'XRAY_SYNC' (negative polarity): 22" in capsys.readouterr().out


def test_session_pulse_polarity_field_and_override(capsys, tmp_path):
    low = _active_low_c3d(tmp_path / "active_low.c3d")
    session = _mesh_session(tmp_path, c3d=str(low), bone=str(FIX / "tiny_femur.nii.gz"))
    assert "--pulse-polarity" in _error(capsys, session)
    d = _json(capsys, session, "--pulse-polarity", "negative")
    assert (d["pulse_channel"], d["pulse_polarity"], d["pulses_file"]) == ("XRAY_SYNC", "negative", None)
    raw = (session / "session.yaml").read_text() + "pulse_polarity: negative\n"
    (session / "session.yaml").write_text(raw)
    d = _json(capsys, session)
    assert d["pulses"]["count"] == 22 and d["pulses"]["polarity"] == "negative" and d["warnings"] == []
    (session / "session.yaml").write_text(raw.replace("pulse_polarity: negative", "pulse_polarity: low"))
    line = _error(capsys, session)
    assert "session.yaml: field 'pulse_polarity': must be one of positive, negative; got 'low'" in line


def _csv_session(tmp_path: Path, csv_text: str) -> Path:
    import yaml

    session = _mesh_session(tmp_path, bone=str(FIX / "tiny_femur.nii.gz"), pulses="pulses.csv")
    raw = yaml.safe_load((session / "session.yaml").read_text())
    del raw["pulse_channel"]
    (session / "session.yaml").write_text(yaml.safe_dump(raw))
    (session / "pulses.csv").write_text(csv_text)
    return session


def test_session_with_a_pulse_file(capsys, tmp_path):
    times = 2.53 + np.arange(22) / 15.0
    session = _csv_session(tmp_path, "time_s\n" + "".join(f"{t:.6f}\n" for t in times))
    d = _json(capsys, session)
    p = d["pulses"]
    assert (p["source"], p["channel"], p["polarity"]) == ("file", None, None)
    assert p["file"] == d["pulses_file"] == str((session / "pulses.csv").resolve())
    assert d["pulse_channel"] is None and d["pulse_polarity"] is None
    assert p["count"] == 22 and p["times_s"] == [round(t, 6) for t in times]
    assert "pulses" not in d["files"]["c3d"] and d["warnings"] == []
    assert fluo(["info", str(session)]) == 0
    out = capsys.readouterr().out
    assert "pulses from file" in out and "exposure times in the file: 22, first at 2.5300 s" in out
    # --pulse-channel overrides the file; --pulse-polarity alone does not apply to a file
    assert _json(capsys, session, "--pulse-channel", "XRAY_SYNC")["pulses"]["source"] == "channel"
    assert "a polarity applies to an analog pulse channel only" in _error(capsys, session, "--pulse-polarity",
                                                                          "negative")


def test_pulse_file_outside_the_c3d_and_frame_count_warned(capsys, tmp_path):
    session = _csv_session(tmp_path, "time_s\n" + "".join(f"{0.1 + i / 15.0:.6f}\n" for i in range(20)))
    w = _json(capsys, session)["warnings"]
    assert "20 pulses in pulses.csv but 22 acquired frames (22 present)" in w
    assert any(x.startswith("20 of 20 exposure times in pulses.csv are outside the C3D's time range "
                            "(2.5000 to 3.9900 s)") for x in w), w


def test_bad_pulse_file_one_line(capsys, tmp_path):
    session = _csv_session(tmp_path, "time_s\n2.6\n2.7\n2.65\n")
    line = _error(capsys, session)
    assert "pulses.csv: line 4: time_s 2.65 is earlier than the time on line 3" in line
    # a decimal comma splits the row: time_s reads "2", earlier than 2.6, and the line is named
    (session / "pulses.csv").write_text("time_s\n2.6\n2,7\n")
    assert "pulses.csv: line 3: time_s 2 is earlier than the time on line 2" in _error(capsys, session)
    (session / "pulses.csv").write_text("time_s\n2.6\n2.7 s\n")
    assert "pulses.csv: line 3: time_s must be a finite number of seconds, got '2.7 s'" in _error(capsys, session)


def test_pulse_polarity_misuse(capsys, tmp_path):
    assert "--pulse-polarity needs --pulse-channel" in _error(capsys, FIX / "tiny_walk.c3d", "--pulse-polarity",
                                                              "negative")
    assert "--pulse-polarity applies to a C3D file or a session" in _error(capsys, FIX / "tiny_fluoro.dcm",
                                                                           "--pulse-polarity", "positive")
    with pytest.raises(SystemExit) as exc:
        fluo(["info", str(FIX / "tiny_walk.c3d"), "--pulse-channel", "XRAY_SYNC", "--pulse-polarity", "low"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "argument --pulse-polarity: invalid choice: 'low'" in err and "positive" in err and "negative" in err


def test_help_documents_the_pulse_sources(capsys):
    with pytest.raises(SystemExit):
        fluo(["info", "--help"])
    out = capsys.readouterr().out
    assert "--pulse-polarity {positive,negative}" in out and "files.pulses" in out and "time_s" in out
    assert "pulse_polarity: negative" in out
