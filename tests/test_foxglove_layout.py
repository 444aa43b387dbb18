"""The Foxglove layout (``docs/foxglove/fluo_layout.json``): it parses, it is what its generator writes, its
panels are all placed, and every topic it names is a topic of the contract or the output of one of its own
user scripts, whose inputs are contract topics. That those topics are in a recorded bag, with the frame ids
the scripts expect, is checked on the README's own recording in ``tests/test_readme_commands.py``."""

from __future__ import annotations

import importlib.util
import json
import os
import re
from pathlib import Path

import pytest

from fluo_common.topics import TOPICS

ROOT = Path(__file__).resolve().parents[1]
LAYOUT = ROOT / "docs" / "foxglove" / "fluo_layout.json"


def _generator():
    spec = importlib.util.spec_from_file_location("make_layout", ROOT / "docs" / "foxglove" / "make_layout.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _leaves(node) -> list[str]:
    if isinstance(node, str):
        return [node]
    assert set(node) >= {"first", "second", "direction"} and node["direction"] in ("row", "column"), node
    return _leaves(node["first"]) + _leaves(node["second"])


def _script_topics() -> dict[str, tuple[list[str], str]]:
    gen = _generator()
    layout = json.loads(LAYOUT.read_text())
    return {name: gen.script_topics(node["sourceCode"]) for name, node in layout["userNodes"].items()}


def layout_topics() -> set[str]:
    """Every topic a panel of the layout reads (image topics, 3D topics, plot paths, diagnostics)."""
    out: set[str] = set()
    for panel_id, cfg in json.loads(LAYOUT.read_text())["configById"].items():
        kind = panel_id.split("!")[0]
        if kind in ("Image", "3D"):
            out |= set(cfg.get("topics", {}))
            topic = cfg.get("imageMode", {}).get("imageTopic")
            if topic:
                out.add(topic)
        elif kind == "Plot":
            out |= {p["value"].split(".")[0] for p in cfg["paths"]}
        elif kind.startswith("Diagnostic"):
            out.add(cfg["topicToRender"])
        else:
            raise AssertionError(f"panel {panel_id}: a type this test does not know; teach layout_topics() it")
    return out


def contract_topics_of_layout() -> set[str]:
    """The contract topics the layout needs in a bag: those its panels read and its scripts' inputs."""
    scripts = _script_topics()
    outputs = {out for _, out in scripts.values()}
    return (layout_topics() - outputs) | {t for ins, _ in scripts.values() for t in ins}


def test_layout_parses_and_is_what_the_generator_writes():
    text = LAYOUT.read_text()
    layout = json.loads(text)
    assert set(layout) >= {"configById", "layout", "userNodes", "globalVariables", "playbackConfig"}
    assert text == _generator().render(), "docs/foxglove/fluo_layout.json is stale: run docs/foxglove/make_layout.py"


def test_every_panel_is_placed_once_and_every_placed_panel_is_configured():
    layout = json.loads(LAYOUT.read_text())
    placed = _leaves(layout["layout"])
    assert sorted(placed) == sorted(layout["configById"])
    assert len(set(placed)) == len(placed)
    assert all("!" in p for p in placed)


def test_every_topic_is_in_the_contract_or_made_by_a_script_of_the_layout():
    scripts = _script_topics()
    outputs = {out for _, out in scripts.values()}
    assert all(out.startswith("/studio_script/") for out in outputs), outputs
    for name, (inputs, _) in scripts.items():
        assert inputs and set(inputs) <= set(TOPICS), (name, inputs)
    unknown = layout_topics() - set(TOPICS) - outputs
    assert not unknown, f"topics neither in fluo_common.topics nor made by a user script: {sorted(unknown)}"
    # what the README promises to show
    assert {"/register/overlay", "/fluoro/image", "/calib/camera", "/fluo/status"} <= layout_topics()
    assert {"/mocap/markers", "/register/pose", "/init/pose", "/sync/image"} <= contract_topics_of_layout()


def test_plots_read_fields_their_script_returns():
    layout = json.loads(LAYOUT.read_text())
    by_output = {out: node["sourceCode"] for node, (_, out) in
                 zip(layout["userNodes"].values(), _script_topics().values(), strict=True)}
    for panel_id, cfg in layout["configById"].items():
        if panel_id.startswith("Plot!"):
            for path in cfg["paths"]:
                topic, _, fld = path["value"].partition(".")
                source = by_output[topic]
                assert f"{fld}: number" in source, (panel_id, path["value"])


def _to_javascript(source: str) -> str:
    """Our user scripts without their TypeScript types: a rough strip of the forms these four scripts use
    (imports, ``type`` declarations, annotations of parameters, returns and ``let``/``const``, ``as``, generic
    ``Map``), enough for Node to run their logic. Not a TypeScript compiler: the types themselves are unchecked."""
    t = re.sub(r"^import .*?;\n", "", source, flags=re.M)
    t = re.sub(r"^type \w+ = \{[^\n]*\};\n", "", t, flags=re.M)
    t = re.sub(r"^type \w+ = \{.*?^\};\n", "", t, flags=re.M | re.S)
    t = re.sub(r"^type \w+ = [^{\n].*?;\n", "", t, flags=re.M)
    t = re.sub(r"new Map<[^>]*>\(\)", "new Map()", t)
    t = re.sub(r"\): [A-Za-z<>\"/ |_]+ \{", ") {", t)
    t = re.sub(r"(\w+): (Input<[^)]*?>(?: \| Input<[^)]*?>)?|Stamp|string|number)\)", r"\1)", t)
    t = re.sub(r" as \w+", "", t)
    t = re.sub(r"^(let|const) (\w+): [^=]+=", r"\1 \2 =", t, flags=re.M)
    t = t.replace("export default function script", "module.exports.script = function script")
    return re.sub(r"export const (\w+) =", r"module.exports.\1 =", t)


_NODE_CHECK = """
const [m, r, p, c] = ["markers_in_mocap", "register_pose_in_cam", "pairing", "registration_change"]
  .map((n) => require(process.argv[1] + "/" + n + ".js"));
const out = {};
out.markers = m.script({topic: "/mocap/markers", message: {markers: [{header: {frame_id: "mocap#250"}, ns: "LKNE"}]}});
out.pose = r.script({topic: "/register/pose", message: {header: {frame_id: "cam#3"}, pose: {}}});
const img = (t, i, s) => ({topic: t, message: {header: {frame_id: "xray_detector#" + i, stamp: {sec: s, nsec: 5e8}}}});
p.script(img("/fluoro/image", 0, 10)); p.script(img("/fluoro/image", 2, 11));
out.pairs = [p.script(img("/sync/image", 0, 12)), p.script(img("/sync/image", 2, 13))];
const pose = (t, x, q) => ({topic: t, message: {header: {frame_id: "cam#4"}, pose: {position: {x, y: 0, z: 0},
  orientation: q}}});
c.script(pose("/init/pose", 0.1, {x: 0, y: 0, z: 0, w: 1}));
const turned = {x: 0, y: 0, z: Math.sin(Math.PI / 36), w: Math.cos(Math.PI / 36)};  // 10 deg about z
out.change = c.script(pose("/register/pose", 0.103, turned));
console.log(JSON.stringify(out));
"""


def test_user_scripts_do_what_their_comments_say(tmp_path):
    """Run the scripts' logic in Node (on the machine beside the project's Python) on hand-made messages."""
    import shutil
    import subprocess

    node = shutil.which("node")
    if node is None:  # the machine image has Node.js; under CI=true its absence fails the test
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail("CI=true: node (Node.js) is not installed: the layout's user scripts were not run")
        pytest.skip("node is not installed")
    for name, file in _generator().SCRIPTS.items():
        (tmp_path / f"{name}.js").write_text(_to_javascript((ROOT / "docs" / "foxglove" / file).read_text()))
    r = subprocess.run([node, "-e", _NODE_CHECK, str(tmp_path)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["markers"]["markers"][0]["header"]["frame_id"] == "mocap"
    assert out["pose"]["header"]["frame_id"] == "cam"
    assert out["pairs"] == [{"index": 0, "offset_ms": 2000, "skipped": 0},
                            {"index": 2, "offset_ms": 2000, "skipped": 1}]
    assert out["change"]["index"] == 4
    assert out["change"]["translation_mm"] == pytest.approx(3.0)
    assert out["change"]["rotation_deg"] == pytest.approx(10.0)
