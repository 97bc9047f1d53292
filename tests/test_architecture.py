"""The layer rule of docs/architecture.md, checked on every import in the tree (lazy ones too)."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PROCESSES = ("plant_server", "controller_client", "servo_bridge", "recorder", "netem_proxy", "host_check")
# Each layer of hil/ and the layers it may import (besides itself and the package's own AXES).
ALLOWED = {
    "hil.core": (),
    "hil.config": ("hil.core",),
    "hil.io": ("hil.core", "hil.config"),
    "hil.realtime": ("hil.core", "hil.config", "hil.io"),
    "hil.sim": ("hil.core", "hil.config", "hil.io"),
    "hil.bench": ("hil.core", "hil.config", "hil.io", "hil.realtime", "hil.sim"),
    "hil.studies": ("hil.core", "hil.config", "hil.io", "hil.sim"),
    "hil.cli": ("hil.core", "hil.config", "hil.io", "hil.realtime", "hil.sim", "hil.bench", "hil.studies"),
}


def modules() -> dict[str, Path]:
    found = {}
    for root in ("hil", *PROCESSES):
        for path in (ROOT / root).rglob("*.py"):
            parts = path.relative_to(ROOT).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            found[name] = path
    return found


def imports(name: str, path: Path, known: dict[str, Path]) -> set[str]:
    """The project modules that ``name`` imports, anywhere in its body."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            candidates = [target] + [f"{target}.{alias.name}" for alias in node.names]
        elif isinstance(node, ast.Import):
            candidates = [alias.name for alias in node.names]
        else:
            continue
        out.update(c for c in candidates if c in known and c != name)
    return out


GRAPH = {name: imports(name, path, modules()) for name, path in modules().items()}


def layer(name: str) -> str | None:
    for prefix in ALLOWED:
        if name == prefix or name.startswith(prefix + "."):
            return prefix
    return None


def test_every_hil_module_belongs_to_a_layer():
    loose = [m for m in GRAPH if m.startswith("hil.") and layer(m) is None]
    assert loose == []


def test_hil_imports_no_process_package():
    wrong = [
        (m, d)
        for m, deps in GRAPH.items()
        if m.split(".")[0] == "hil"
        for d in deps
        if d.split(".")[0] in PROCESSES
    ]
    assert wrong == []


def test_processes_import_no_other_process():
    wrong = [
        (m, d)
        for m, deps in GRAPH.items()
        if m.split(".")[0] in PROCESSES
        for d in deps
        if d.split(".")[0] in PROCESSES and d.split(".")[0] != m.split(".")[0]
    ]
    assert wrong == []


def test_arrows_point_down_only():
    wrong = []
    for m, deps in GRAPH.items():
        own = layer(m)
        if own is None:
            continue
        for d in deps:
            theirs = layer(d)
            if d != "hil" and theirs != own and theirs not in ALLOWED[own]:
                wrong.append((m, d))
    assert wrong == []


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Every strongly connected component of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_no_import_cycle():
    assert cycles(GRAPH) == []


def test_the_checks_catch_a_cycle_and_an_upward_arrow():
    """The checker itself: a made-up cycle is found, and core importing sim is an upward arrow."""
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert layer("hil.sim.batch") not in ALLOWED["hil.core"]
    assert layer("hil.core.observer") in ALLOWED["hil.sim"]
