"""Evaluations read the phantom's truth only where they compare (issue 13): every use of truth in an
evaluation module sits in its ``_truth_for_comparison`` (or a helper of that name pattern), so the
estimates are made from what a lab has."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"
#: Evaluation modules whose truth access is confined (fluo_segment's has its own test in tests/segment).
MODULES = [
    "fluo_init/fluo_init/evaluate.py",
    "fluo_calib/fluo_calib/evaluate_sync.py",
    "fluo_calib/fluo_calib/evaluate_projection.py",
    "fluo_register/fluo_register/evaluate.py",
]
#: Names that read truth when called or used.
READERS = {"load_truth", "_load_truth", "truth_errors", "_mesh_bone_shift"}
#: Functions allowed to read truth (the comparison step and the loaders it calls).
ALLOWED = {"_truth_for_comparison", "_load_truth", "_mesh_bone_shift"}


def truth_uses_outside_comparison(source: str) -> list[str]:
    """``"function:line name"`` for every truth read outside the allowed functions."""
    tree = ast.parse(source)
    bad: list[str] = []

    def visit(node, func):
        for child in ast.iter_child_nodes(node):
            f = child.name if isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef) else func
            name = None
            if isinstance(child, ast.Name) and (child.id in READERS or child.id == "truth"):
                name = child.id
            elif isinstance(child, ast.Attribute) and child.attr in READERS:
                name = child.attr
            elif isinstance(child, ast.ImportFrom) and child.module == "fluo_common.truth":
                name = "import fluo_common.truth"
            if name and f not in ALLOWED:
                bad.append(f"{f}:{child.lineno} {name}")
            visit(child, f)

    visit(tree, "<module>")
    return bad


@pytest.mark.parametrize("module", MODULES)
def test_truth_is_read_only_in_the_comparison(module):
    bad = truth_uses_outside_comparison((SRC / module).read_text())
    assert not bad, f"src/{module} reads truth outside _truth_for_comparison: {bad}"


def test_the_check_fails_on_a_truth_read_in_an_estimate():
    src = ("def estimate(session):\n    from fluo_common.truth import load_truth\n"
           "    return load_truth(session).T_cam_from_mocap\n")
    assert len(truth_uses_outside_comparison(src)) == 2
    ok = ("def _truth_for_comparison(session):\n    from fluo_common.truth import load_truth\n"
          "    truth = load_truth(session)\n    return truth.pose6\n")
    assert truth_uses_outside_comparison(ok) == []
