"""Plug-ins (STYLE.md 11): a package adds a role, a ``fluo`` verb and a ``fluo eval`` stage from its own
entry points, and bringup discovers them without an edit.

A fake installed distribution (``fluo_dummy-0.1.dist-info``) is written to ``tmp_path`` and put on
``sys.path``; the real packages' entry points must be there too (the editable install of ``make venv``).
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from fluo_common.plugins import (
    ORDER_INITIALIZER,
    ORDER_SEGMENTATION,
    CommandSpec,
    RoleSpec,
    eval_stages,
    roles,
    verbs,
)
from fluo_mocap_bringup.cli import main as fluo
from fluo_mocap_bringup.cli.evaluate import main as fluo_eval
from fluo_mocap_bringup.plugin import FLUORO_REPLAY, MOCAP_REPLAY, RECORDER, SYNC

PLUGIN = f"""
from fluo_common.plugins import CommandSpec, RoleSpec

ROLE = RoleSpec(node="fluo_dummy_node:DummyNode", order={(ORDER_INITIALIZER + ORDER_SEGMENTATION) // 2},
                help="a dummy stage", params={{"depth": 3}})
VERB = CommandSpec("fluo_dummy_cli", "a dummy verb")
EVAL = CommandSpec("fluo_dummy_eval", "a dummy evaluation")
MISSING_VERB = CommandSpec("fluo_dummy_absent", "names a module that is not installed")
NOT_A_SPEC = 42
"""

NODE = """
from rclpy.node import Node


class DummyNode(Node):
    def __init__(self, **kw):
        super().__init__("dummy", **kw)
"""

CLI = """
CALLS = []


def main(argv=None):
    CALLS.append(list(argv or []))
    print("dummy verb", *(argv or []))
    return 7
"""

EVAL = """
def main(argv=None):
    print("dummy eval", *(argv or []))
    return 0
"""

ENTRY_POINTS = """
[fluo.roles]
dummy = fluo_dummy_plugin:ROLE
dummy_broken = fluo_dummy_gone:ROLE

[fluo.verbs]
dummy = fluo_dummy_plugin:VERB
dummy_missing = fluo_dummy_plugin:MISSING_VERB
dummy_bad = fluo_dummy_plugin:NOT_A_SPEC

[fluo.eval]
dummy = fluo_dummy_plugin:EVAL
"""


@pytest.fixture
def dummy(tmp_path, monkeypatch) -> Path:
    """An installed-looking distribution ``fluo_dummy`` with one role, verbs and an eval stage."""
    info = tmp_path / "fluo_dummy-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: fluo_dummy\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(ENTRY_POINTS.lstrip())
    for name, text in (("fluo_dummy_plugin", PLUGIN), ("fluo_dummy_node", NODE), ("fluo_dummy_cli", CLI),
                       ("fluo_dummy_eval", EVAL)):
        (tmp_path / f"{name}.py").write_text(textwrap.dedent(text).lstrip())
    monkeypatch.syspath_prepend(str(tmp_path))
    yield tmp_path
    for name in ("fluo_dummy_plugin", "fluo_dummy_node", "fluo_dummy_cli", "fluo_dummy_eval"):
        sys.modules.pop(name, None)


# ---------------------------------------------------------------- the real packages
def test_the_real_packages_plug_in():
    found = roles()
    for role in (MOCAP_REPLAY, FLUORO_REPLAY, SYNC, "calibration", "initializer", "segmentation", "registration",
                 RECORDER):
        assert role in found and found[role].available, (role, found.get(role))
    order = list(found)
    # start order: replays, sync, calibration, initializer, segmentation, ..., recorder last
    assert order.index(MOCAP_REPLAY) < order.index(FLUORO_REPLAY) < order.index(SYNC) < order.index(
        "calibration") < order.index("initializer") < order.index("segmentation") < order.index(
        "registration") < order.index(RECORDER)
    assert [r for r in order if found[r].available][-1] == RECORDER
    assert found[RECORDER].spec.optional and found[SYNC].spec.reads_mocap
    assert found["segmentation"].spec.params["queue_size"] >= 25
    v = verbs()
    for verb in ("info", "phantom", "run", "bag", "calibrate", "segment", "register", "eval", "demo"):
        assert verb in v and v[verb].available, verb
    assert v["calibrate"].spec.module == "fluo_calib.cli" and v["calibrate"].distribution == "fluo_calib"
    s = eval_stages()
    for stage in ("sync", "projection", "init", "segment", "register"):
        assert stage in s and s[stage].available, stage
    assert found["registration"].spec.params["queue_size"] >= 64


def test_listing_imports_no_heavy_module():
    """Listing roles, verbs and stages imports only the light plug-in modules (no rclpy, torch, nnU-Net)."""
    code = ("import sys; from fluo_common.plugins import roles, verbs, eval_stages; roles(); verbs(); "
            "eval_stages(); print(sorted(m for m in sys.modules if m.split('.')[0] in "
            "{'torch', 'nnunetv2', 'rclpy', 'cv2', 'scipy'}))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


# ---------------------------------------------------------------- a dummy plug-in
def test_dummy_role_is_discovered_in_order(dummy):
    found = roles()
    assert "dummy" in found and found["dummy"].distribution == "fluo_dummy"
    order = list(found)
    assert order.index("initializer") < order.index("dummy") < order.index("segmentation")
    assert "fluo_dummy_node" not in sys.modules  # listing does not import the node
    spec = found["dummy"].spec
    assert isinstance(spec, RoleSpec) and spec.load_class().__name__ == "DummyNode"
    broken = found["dummy_broken"]
    assert not broken.available and "fluo_dummy_gone" in broken.error
    assert order[-1] == "dummy_broken"  # unloadable roles come last


def test_runner_selects_and_parametrises_the_dummy_role(dummy):
    from fluo_mocap_bringup.ros.runner import RunConfig
    from fluo_mocap_bringup.ros.runner.params import node_params
    from fluo_mocap_bringup.ros.runner.roles import select_roles

    selected, skipped = select_roles(RunConfig(Path("S"), nodes=("dummy",)))
    assert list(selected) == ["dummy"] and skipped == []
    p = node_params("dummy", selected, RunConfig(Path("S")), processes=False, tmp=None)
    assert p["depth"] == 3 and p["use_sim_time"] is True and p["session"].endswith("S")
    with pytest.raises(RuntimeError, match="not available in this build"):
        select_roles(RunConfig(Path("S"), nodes=("dummy", "dummy_broken")))
    with pytest.raises(ValueError, match="unknown role"):
        select_roles(RunConfig(Path("S"), nodes=("nope",)))


def test_fluo_dispatches_the_dummy_verb(dummy, capsys):
    assert fluo(["dummy", "a", "b"]) == 7
    assert "dummy verb a b" in capsys.readouterr().out
    import fluo_dummy_cli

    assert fluo_dummy_cli.CALLS == [["a", "b"]]


def test_fluo_help_lists_the_dummy_verb(dummy, capsys):
    assert fluo(["--help"]) == 0
    out = capsys.readouterr().out
    assert "dummy" in out and "a dummy verb" in out
    assert "calibrate" in out and "segment" in out
    bad = next(line for line in out.splitlines() if line.strip().startswith("dummy_bad"))
    assert "not available in this build" in bad and "not a CommandSpec" in bad


def test_unavailable_verbs_say_so(dummy, capsys):
    assert fluo(["dummy_missing"]) == 2
    assert "not available in this build (fluo_dummy_absent)" in capsys.readouterr().err
    assert fluo(["dummy_bad"]) == 2
    assert "not available in this build" in capsys.readouterr().err


def test_fluo_eval_dispatches_the_dummy_stage(dummy, capsys):
    assert fluo(["eval", "dummy", "SESSION", "--json"]) == 0
    assert "dummy eval SESSION --json" in capsys.readouterr().out
    assert fluo_eval(["--help"]) == 0
    out = capsys.readouterr().out
    assert "a dummy evaluation" in out and "sync" in out and "init" in out
    assert fluo(["eval", "nope"]) == 2
    err = capsys.readouterr().err
    assert "unknown stage 'nope'" in err and "dummy" in err


def test_spec_checks():
    with pytest.raises(ValueError, match=r"package\.module:Class"):
        RoleSpec(node="no_colon", order=1)
    with pytest.raises(ValueError, match="order"):
        RoleSpec(node="a:B", order=1.5)
    with pytest.raises(ValueError, match=r"package\.module"):
        CommandSpec("a:main")
    spec = RoleSpec(node="a.b:C", order=1, params={"x": 1})
    with pytest.raises(TypeError):
        spec.params["x"] = 2  # frozen, parameters included
    assert spec.module == "a.b" and spec.runnable_module == "a.b"
