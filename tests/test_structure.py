"""Habits that keep the structure: short library functions, one BOP reader, no heavy imports at module top, click
only in the command modules."""
import ast
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
PACKAGES = ("matting_render", "reflow6d", "blender_scripts")
LIBRARY = sorted(p for pkg in PACKAGES for p in (REPO / pkg).rglob("*.py"))
MAX_FUNCTION_LINES = 80
# reflow6d's part of issue 26 (points 4 and 6) is in hand elsewhere: its two other click users are named here
CLICK_MODULES = {"matting_render/cli.py", "matting_render/commands.py", "reflow6d/cli.py", "reflow6d/commands.py",
                 "reflow6d/predict.py", "reflow6d/demo.py"}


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


def test_only_the_command_modules_import_click():
    users = sorted(str(p.relative_to(REPO)) for p in LIBRARY if str(p.relative_to(REPO)) not in CLICK_MODULES
                   for node in ast.walk(ast.parse(p.read_text()))
                   if isinstance(node, (ast.Import, ast.ImportFrom))
                   and any((a.name if isinstance(node, ast.Import) else node.module or "").split(".")[0] == "click"
                           for a in node.names))
    assert not users, f"stage modules that import click (move the command to commands.py): {users}"
