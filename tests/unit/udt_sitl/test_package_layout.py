"""The packages' import graph (issue 14 item 4), read from the source with ``ast`` (imports inside
functions count too): no circles, and the dependency direction the README states.
firmware_interface <- sim, firmware_interface <- udt_sitl.companion <- udt_sitl.harness; the
companion, which deploys, never imports the harness, the plant, PyBullet or Rerun."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[3]
PACKAGES = ("firmware_interface", "sim", "udt_sitl")


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for f in (ROOT / pkg).rglob("*.py"):
            name = ".".join(f.relative_to(ROOT).with_suffix("").parts)
            out[name.removesuffix(".__init__")] = f
    return out


def _imports(f: Path) -> set[str]:
    """Every module name f imports (absolute imports; the project uses no relative ones)."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(f.read_text())):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            assert node.level == 0, f"{f}: relative import"
            names.add(node.module)
            names.update(f"{node.module}.{a.name}" for a in node.names)
    return names


def _graph() -> dict[str, set[str]]:
    mods = _modules()

    def first_party(name: str) -> str | None:
        while name and name not in mods:
            name = name.rpartition(".")[0]
        return name or None

    graph = {}
    for name, f in mods.items():
        deps = {m for n in _imports(f) if (m := first_party(n)) is not None}
        deps.discard(name)
        graph[name] = deps
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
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


def test_no_import_circles() -> None:
    assert _cycles(_graph()) == []


def test_a_circle_would_be_found() -> None:
    # the check itself: a two-module circle and a self-contained chain
    assert _cycles({"a": {"b"}, "b": {"a"}, "c": {"a"}}) == [["a", "b"]]


def test_dependency_direction() -> None:
    mods = _modules()
    for name, f in mods.items():
        imported = _imports(f)
        tops = {n.split(".")[0] for n in imported}
        if name.startswith("firmware_interface"):
            assert not tops & {"sim", "udt_sitl"}, (name, sorted(imported))
        if name.startswith("sim"):
            assert "udt_sitl" not in tops, (name, sorted(imported))
        if name.startswith("udt_sitl.companion"):
            assert not tops & {"sim", "pybullet", "rerun"}, (name, sorted(imported))
            assert not any(n.startswith("udt_sitl.harness") for n in imported), name
