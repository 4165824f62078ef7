"""The layers hold: the core never imports bpy, no two core modules import each other in a circle,
and what the Blender add-on reads at registration (btf_core.params) imports nothing heavy."""

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CORE = ROOT / "btf_core"


def modules() -> dict:
    out = {}
    for f in CORE.rglob("*.py"):
        parts = f.relative_to(ROOT).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = f
    return out


def imports(name: str, path: Path, known) -> set:
    """Every btf_core module that ``name`` imports anywhere in it (functions included: a lazy import
    is still a dependency), and the top-level names of other packages."""
    found = set()
    base = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            mod = ".".join(base[:len(base) - node.level + 1] + ([node.module] if node.module else [])) \
                if node.level else node.module
            targets = [mod] + [f"{mod}.{a.name}" for a in node.names]
        elif isinstance(node, ast.Call) and getattr(node.func, "id", "") == "__import__" and node.args \
                and isinstance(node.args[0], ast.Constant):
            targets = [node.args[0].value]
        else:
            continue
        for t in targets:
            if t.split(".")[0] != "btf_core":
                found.add(t.split(".")[0])
                continue
            while t and t not in known:
                t = t.rpartition(".")[0]
            if t and t != name and not name.startswith(t + "."):
                found.add(t)
    return found


def test_the_core_never_imports_bpy():
    mods = modules()
    users = [n for n, f in mods.items() if {"bpy", "bmesh", "mathutils", "addon_utils"} & imports(n, f, mods)]
    assert not users, users


def test_no_import_circles_in_the_core():
    mods = modules()
    graph = {n: {t for t in imports(n, f, mods) if t in mods} for n, f in mods.items()}
    # Tarjan's strongly connected components: any with two or more modules is a circle
    index, low, stack, on, circles = {}, {}, [], set(), []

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
                circles.append(sorted(comp))

    limit = sys.getrecursionlimit()
    sys.setrecursionlimit(max(limit, 10000))
    try:
        for v in graph:
            if v not in index:
                visit(v)
    finally:  # other tests rely on the default (a parser's nesting limit)
        sys.setrecursionlimit(limit)
    assert not circles, circles


def test_the_parameter_declarations_import_nothing_heavy():
    code = ("import sys, btf_core.params; "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('numpy', 'scipy', 'cv2', 'OpenImageIO')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]", out
