"""The package's import graph: no cycles (function-level imports included), and every
module imports cleanly in a fresh interpreter."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import mergeirl

PACKAGE = "mergeirl"
SRC = Path(mergeirl.__file__).resolve().parent


def _modules(src: Path = SRC, package: str = PACKAGE) -> dict[str, Path]:
    """Every module of the package in ``src``, by dotted name (a package by its ``__init__``)."""
    mods = {}
    for path in sorted(src.rglob("*.py")):
        parts = (package,) + path.relative_to(src).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        mods[".".join(parts)] = path
    return mods


def _is_package(name: str, mods: dict[str, Path]) -> bool:
    return mods[name].name == "__init__.py"


def _resolve(name: str, mods: dict[str, Path]) -> str | None:
    """The innermost package module that ``name`` is or lies in (None outside the package)."""
    parts = name.split(".")
    while parts:
        cand = ".".join(parts)
        if cand in mods:
            return cand
        parts.pop()
    return None


def _imports(name: str, mods: dict[str, Path]) -> set[str]:
    """The package modules ``name`` imports anywhere in its file: at module level, inside
    functions, under ``if TYPE_CHECKING`` is skipped (it never runs)."""
    tree = ast.parse(mods[name].read_text(encoding="utf-8"), filename=str(mods[name]))
    package = name if _is_package(name, mods) else name.rpartition(".")[0]
    top = name.split(".")[0]
    skip: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            skip.update(id(n) for b in node.body for n in ast.walk(b))
    out: set[str] = set()
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            for alias in node.names:
                if (alias.name + ".").startswith(top + "."):
                    target = _resolve(alias.name, mods)
                    if target:
                        out.add(target)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                if node.level > 1:
                    base = base[: -(node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            if not (mod + ".").startswith(top + "."):
                continue
            for alias in node.names:
                sub = f"{mod}.{alias.name}"
                target = sub if sub in mods else _resolve(mod, mods)
                if target:
                    out.add(target)
    out.discard(name)
    return out


def _reaches(graph: dict[str, set[str]], start: str, goal: str) -> bool:
    seen, todo = {start}, [start]
    while todo:
        v = todo.pop()
        if v == goal:
            return True
        for w in graph.get(v, ()):
            if w not in seen:
                seen.add(w)
                todo.append(w)
    return False


def import_graph(src: Path = SRC, package: str = PACKAGE) -> dict[str, set[str]]:
    """Module -> package modules it imports (anywhere in its file).

    A package's ``__init__`` importing one of its own submodules is no cycle by itself
    (Python runs the ``__init__`` first, then the submodule), so that edge is kept only
    where the submodule leads back to the package, directly or through other modules."""
    mods = _modules(src, package)
    graph = {name: _imports(name, mods) for name in mods}
    own = {name: {d for d in deps if d.startswith(name + ".")}
           for name, deps in graph.items() if _is_package(name, mods)}
    without = {name: deps - own.get(name, set()) for name, deps in graph.items()}
    for pkg, subs in own.items():
        graph[pkg] = without[pkg] | {d for d in subs if _reaches(without, d, pkg)}
    return graph


def strongly_connected(graph: dict[str, set[str]]) -> list[list[str]]:
    """Tarjan's strongly connected components of ``graph``."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    comps: list[list[str]] = []
    counter = 0

    def visit(v: str) -> None:
        nonlocal counter
        index[v] = low[v] = counter
        counter += 1
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            comps.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return comps


def _cycle_in(comp: list[str], graph: dict[str, set[str]]) -> list[str]:
    """One closed path through the component, for the message: a -> b -> ... -> a."""
    members = set(comp)
    start = comp[0]
    # breadth-first from start back to start inside the component
    prev: dict[str, str] = {}
    frontier = [start]
    seen = {start}
    while frontier:
        nxt = []
        for v in frontier:
            for w in sorted(graph[v] & members):
                if w == start:
                    path = [v]
                    while path[-1] != start:
                        path.append(prev[path[-1]])
                    return [start] + path[::-1][1:] + [start]
                if w not in seen:
                    seen.add(w)
                    prev[w] = v
                    nxt.append(w)
        frontier = nxt
    return comp


def test_graph_finds_a_planted_cycle():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": set()}
    comps = [c for c in strongly_connected(graph) if len(c) > 1]
    assert comps == [["a", "b", "c"]]
    assert _cycle_in(comps[0], graph) == ["a", "b", "c", "a"]


def _package(tmp_path: Path, files: dict[str, str]) -> Path:
    root = tmp_path / "pkg"
    for rel, text in files.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text(text)
    return root


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    return [c for c in strongly_connected(graph) if len(c) > 1]


def test_graph_finds_a_cycle_hidden_in_a_function(tmp_path):
    root = _package(tmp_path, {
        "__init__.py": "",
        "a.py": "from pkg.b import g\n",
        "b.py": "def g():\n    from pkg import a\n    return a\n",
        "c.py": "import pkg.a\nfrom . import b\n",
        "sub/__init__.py": "from .x import f\n",
        "sub/x.py": "import os\ndef f():\n    pass\n",
    })
    graph = import_graph(root, "pkg")
    assert graph["pkg.a"] == {"pkg.b"} and graph["pkg.b"] == {"pkg.a"}
    assert graph["pkg.c"] == {"pkg.a", "pkg.b"}
    assert graph["pkg.sub"] == set()  # a package importing its own submodule: no cycle
    assert _cycles(graph) == [["pkg.a", "pkg.b"]]


def test_graph_keeps_a_package_init_cycle_that_comes_back(tmp_path):
    root = _package(tmp_path, {
        "__init__.py": "",
        "sub/__init__.py": "from pkg.sub.x import f\nVALUE = 1\n",
        "sub/x.py": "from pkg.y import h\ndef f():\n    pass\n",
        "y.py": "def h():\n    from pkg.sub import VALUE\n    return VALUE\n",
    })
    graph = import_graph(root, "pkg")
    assert graph["pkg.sub"] == {"pkg.sub.x"}
    assert _cycles(graph) == [["pkg.sub", "pkg.sub.x", "pkg.y"]]


def test_graph_sees_the_package():
    graph = import_graph()
    assert len(graph) == len(list(SRC.rglob("*.py")))
    assert "mergeirl.errors" in graph["mergeirl.cli"]  # module level
    assert "mergeirl.cli" in graph["mergeirl.__main__"]
    assert sum(len(deps) for deps in graph.values()) > len(graph)


def test_no_import_cycles_in_the_package():
    graph = import_graph()
    cycles = [c for c in strongly_connected(graph) if len(c) > 1]
    msg = "\n".join(f"import cycle among {len(c)} modules: " + " -> ".join(_cycle_in(c, graph))
                    for c in cycles)
    assert not cycles, msg


def test_every_module_imports_in_a_fresh_interpreter():
    names = sorted(n for n in _modules() if n != "mergeirl.__main__")
    code = ("import importlib, traceback, sys\nbad = []\n"
            f"for n in {names!r}:\n"
            "    try:\n        importlib.import_module(n)\n"
            "    except Exception:\n        bad.append(n + ':\\n' + traceback.format_exc())\n"
            "print('\\n'.join(bad)); sys.exit(1 if bad else 0)\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
