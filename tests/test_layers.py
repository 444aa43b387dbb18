"""Layers point one way (DESIGN.md, "Packages and their layers"; STYLE.md 12).

Every import in ``src/`` (module level and function-local alike: a lazy import is still an import) is held
against :data:`ALLOWED`, and each package's ``package.xml`` must declare, as ``<exec_depend>``, every one of
our packages and every ROS package (rclpy, message packages) that its code imports, and nothing of ours that
it does not import. Third-party Python libraries are pinned by the workspace (``constraints.txt``), not
checked here.
"""

from __future__ import annotations

import ast
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

#: package -> the packages of ours it may import (besides itself). common at the bottom, bringup on top.
ALLOWED: dict[str, frozenset[str]] = {
    "fluo_common": frozenset(),
    "fluo_calib": frozenset({"fluo_common"}),
    "fluo_segment": frozenset({"fluo_common", "fluo_calib"}),
    "fluo_init": frozenset({"fluo_common", "fluo_calib"}),
    "fluo_register": frozenset({"fluo_common", "fluo_calib", "fluo_init"}),
    "fluo_mocap_bringup": frozenset({"fluo_common", "fluo_calib", "fluo_init", "fluo_segment", "fluo_register"}),
}
PACKAGES = tuple(ALLOWED)
#: ROS packages (not message packages, which are recognised by their suffix) a package.xml must name.
ROS_PACKAGES = frozenset({"rclpy", "rosidl_runtime_py", "builtin_interfaces", "rosgraph_msgs", "rcl_interfaces"})


def _is_ros(top: str) -> bool:
    return top in ROS_PACKAGES or top.endswith(("_msgs", "_srvs", "_interfaces"))


def imports_of(path: Path) -> list[tuple[int, str]]:
    """``(line, top-level module)`` of every absolute import in ``path``, at any depth of the file."""
    tree = ast.parse(path.read_text(), filename=str(path))
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name.split(".")[0]) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.append((node.lineno, node.module.split(".")[0]))
    return out


def _shown(path: Path) -> str:
    """``path`` relative to the repository when it is inside it."""
    try:
        return str(Path(path).resolve().relative_to(REPO))
    except ValueError:
        return str(path)


def layer_violations(package: str, files) -> list[str]:
    """Imports of ``files`` (belonging to ``package``) that :data:`ALLOWED` forbids, one line each."""
    bad = []
    for f in files:
        for line, top in imports_of(f):
            if top in ALLOWED and top != package and top not in ALLOWED[package]:
                allowed = ", ".join(sorted(ALLOWED[package])) or "nothing of ours"
                bad.append(f"{_shown(f)}:{line}: {package} imports {top} (allowed: {allowed})")
    return bad


def package_files(package: str) -> list[Path]:
    return sorted((REPO / "src" / package / package).rglob("*.py"))


def declared_depends(package: str) -> set[str]:
    root = ET.parse(REPO / "src" / package / "package.xml").getroot()
    return {e.text.strip() for tag in ("depend", "exec_depend") for e in root.iter(tag) if e.text}


def test_the_table_covers_every_package_under_src():
    found = {p.parent.name for p in (REPO / "src").glob("*/package.xml")}
    assert found == set(PACKAGES)


@pytest.mark.parametrize("package", PACKAGES)
def test_imports_follow_the_layers(package):
    files = package_files(package)
    assert files, f"no modules found for {package}"
    bad = layer_violations(package, files)
    assert not bad, "imports against the layers (DESIGN.md):\n" + "\n".join(bad)


def test_no_stage_reaches_into_bringup():
    for package in ("fluo_calib", "fluo_init", "fluo_segment", "fluo_register", "fluo_common"):
        for f in package_files(package):
            assert "fluo_mocap_bringup" not in {m for _, m in imports_of(f)}, f


@pytest.mark.parametrize("package", PACKAGES)
def test_package_xml_declares_what_the_package_imports(package):
    used = {top for f in package_files(package) for _, top in imports_of(f)}
    ours = {m for m in used if m in ALLOWED and m != package}
    ros = {m for m in used if _is_ros(m)}
    declared = declared_depends(package)
    missing = sorted((ours | ros) - declared)
    assert not missing, f"src/{package}/package.xml lacks <exec_depend> for: {', '.join(missing)}"
    unused = sorted(d for d in declared if d in ALLOWED and d not in ours)
    assert not unused, f"src/{package}/package.xml declares packages it never imports: {', '.join(unused)}"


def test_the_checker_catches_a_stage_importing_bringup(tmp_path):
    f = tmp_path / "lazy.py"
    f.write_text("import numpy\n\n\ndef load():\n"
                 "    from fluo_mocap_bringup.io.c3d import read_c3d\n"
                 "    return read_c3d\n")
    bad = layer_violations("fluo_calib", [f])
    assert len(bad) == 1 and "fluo_calib imports fluo_mocap_bringup" in bad[0] and ":5:" in bad[0]
    # the same import is fine one layer up, and a downward import is fine too
    assert layer_violations("fluo_mocap_bringup", [f]) == []
    g = tmp_path / "down.py"
    g.write_text("from fluo_init.pose import BoneModel\n")
    assert layer_violations("fluo_register", [g]) == []
    assert len(layer_violations("fluo_calib", [g])) == 1  # init sits above calib
