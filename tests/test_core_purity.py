"""Cores stay free of ROS: only modules under ``<pkg>/ros/`` and ``<pkg>/nodes/`` may import rclpy or any
message package (DESIGN.md, layers)."""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ["fluo_common", "fluo_mocap_bringup", "fluo_calib", "fluo_init", "fluo_register", "fluo_segment"]
ROS_DIRS = {"ros", "nodes"}
ROS_MODULES = {"rclpy", "rosidl_runtime_py", "rosbag2_py", "builtin_interfaces", "message_filters",
               "rosgraph_msgs", "rcl_interfaces", "std_srvs", "launch"}


def _is_ros(module: str) -> bool:
    top = module.split(".")[0]
    return top in ROS_MODULES or top.endswith("_msgs") or top.endswith("_srvs") or top.endswith("_interfaces")


def _imports(path: Path) -> list[tuple[int, str]]:
    tree = ast.parse(path.read_text(), filename=str(path))
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.append((node.lineno, node.module))
    return out


def core_modules() -> list[Path]:
    mods = []
    for pkg in PACKAGES:
        root = REPO / "src" / pkg / pkg
        for f in root.rglob("*.py"):
            rel = f.relative_to(root)
            if not (set(rel.parts[:-1]) & ROS_DIRS):
                mods.append(f)
    return mods


def test_there_are_core_modules_to_check():
    names = {p.name for p in core_modules()}
    assert {"transforms.py", "camera.py", "session.py", "topics.py"} <= names


def test_no_core_module_imports_ros():
    bad = []
    for f in core_modules():
        for line, mod in _imports(f):
            if _is_ros(mod) or (mod.startswith("fluo_") and (".ros" in mod or ".nodes" in mod)):
                bad.append(f"{f.relative_to(REPO)}:{line} imports {mod}")
    assert not bad, "core modules must not import ROS:\n" + "\n".join(bad)


def test_checker_catches_a_ros_import(tmp_path):
    f = tmp_path / "x.py"
    f.write_text("import numpy\nfrom sensor_msgs.msg import Image\nimport rclpy.node\n")
    found = [m for _, m in _imports(f) if _is_ros(m)]
    assert found == ["sensor_msgs.msg", "rclpy.node"]
