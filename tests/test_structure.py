"""Habits that keep the structure: short library functions, one BOP reader, no heavy imports at module top."""
import ast
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
LIBRARY = sorted(p for pkg in ("matting_render", "reflow6d", "blender_scripts") for p in (REPO / pkg).glob("*.py"))
MAX_FUNCTION_LINES = 80


def _functions(path):
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            yield node.name, node.lineno, node.end_lineno - node.lineno + 1


def test_no_library_function_is_longer_than_80_lines():
    long = [f"{p.relative_to(REPO)}:{line} {name} ({n} lines)" for p in LIBRARY for name, line, n in _functions(p)
            if n > MAX_FUNCTION_LINES]
    assert not long, long


def test_only_the_bop_module_names_scene_json_files():
    names = "scene_gt|scene_gt_info|scene_camera|scene_rfa|models_info|camera|test_targets_bop19"
    pattern = re.compile(rf"""["']({names})\.json["']""")
    users = [str(p.relative_to(REPO)) for p in LIBRARY if p.name != "bop.py"
             for node in ast.walk(ast.parse(p.read_text()))
             if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Div) and isinstance(node.right, ast.Constant)
             and isinstance(node.right.value, str) and pattern.fullmatch(repr(node.right.value))]
    assert not users, f"paths to scene JSONs built outside matting_render/bop.py: {users}"


@pytest.mark.parametrize("cli", ["matting_render.cli", "reflow6d.cli"])
def test_help_imports_no_heavy_module(cli):
    code = (f"import sys, {cli} as c; from click.testing import CliRunner; "
            "r = CliRunner().invoke(c.main, ['--help']); assert r.exit_code == 0, r.output; "
            "print(sorted(m for m in ('torch', 'bpy', 'mitsuba', 'trimesh') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, check=True)
    assert out.stdout.strip() == "[]"
