"""Habits that keep the structure: short library functions and modules, one BOP reader, no heavy imports at module
top, no import cycles, click only in the command modules."""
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
MAX_MODULE_LINES = 500
# reflow6d's part of issue 26 (points 4 and 6) is in hand elsewhere: what it still has to remove is named here
KNOWN_LONG_MODULES: set = set()
KNOWN_CYCLES: set = set()
CLICK_MODULES = {"matting_render/cli.py", "matting_render/commands.py", "reflow6d/cli.py", "reflow6d/commands.py"}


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


def _module_name(path: Path) -> str:
    parts = path.relative_to(REPO).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path, known: set[str]) -> set[str]:
    """Library modules `path` imports, at the top or inside functions (a lazy import closes a loop too)."""
    name = _module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[:len(package.split(".")) - node.level + 1]
                base = ".".join(up + ([base] if base else []))
            targets = [f"{base}.{a.name}" for a in node.names] + [base]
        else:
            continue
        for t in targets:
            if name.startswith("blender_scripts.") and f"blender_scripts.{t}" in known:   # `import bcommon`
                t = f"blender_scripts.{t}"
            while t and t not in known:
                t = t.rpartition(".")[0]
            if t and t != name and not (path.name == "__init__.py" and t.startswith(name + ".")):
                found.add(t)
    return found


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_no_import_cycles_in_the_library():
    known = {_module_name(p) for p in LIBRARY}
    graph = {_module_name(p): _imports(p, known) for p in LIBRARY}
    cycles = [c for c in _cycles(graph) if frozenset(c) not in KNOWN_CYCLES]
    assert not cycles, f"modules that import each other (directly or round a loop): {cycles}"


def test_no_library_module_is_longer_than_500_lines():
    long = {str(p.relative_to(REPO)): n for p in LIBRARY
            if (n := len(p.read_text().splitlines())) > MAX_MODULE_LINES}
    assert set(long) <= KNOWN_LONG_MODULES, {k: v for k, v in long.items() if k not in KNOWN_LONG_MODULES}


def test_only_the_command_modules_import_click():
    users = sorted(str(p.relative_to(REPO)) for p in LIBRARY if str(p.relative_to(REPO)) not in CLICK_MODULES
                   for node in ast.walk(ast.parse(p.read_text()))
                   if isinstance(node, (ast.Import, ast.ImportFrom))
                   and any((a.name if isinstance(node, ast.Import) else node.module or "").split(".")[0] == "click"
                           for a in node.names))
    assert not users, f"stage modules that import click (move the command to commands.py): {users}"
