"""The import graph of the three packages has no cycle (every import counted, also those inside
functions or under ``TYPE_CHECKING``): boundaries run one way. Walked with ``ast``, nothing imported."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("edge_agent", "coordinator", "tclfleet")


def modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for p in (ROOT / pkg).rglob("*.py"):
            parts = p.relative_to(ROOT).with_suffix("").parts
            out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = p
    return out


def imports(name: str, path: Path, mods: dict[str, Path]) -> set[str]:
    """The project modules ``name`` imports (a package's ``__init__`` counts for ``from pkg import x``
    only when ``x`` is not a submodule)."""
    is_pkg = path.name == "__init__.py"
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        targets = []
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                here = name.split(".") if is_pkg else name.split(".")[:-1]
                here = here[: len(here) - (node.level - 1)]
                base = ".".join(here + ([base] if base else []))
            for a in node.names:
                sub = f"{base}.{a.name}"
                targets.append(sub if sub in mods else base)
        for t in targets:
            while t and t not in mods:
                t = t.rpartition(".")[0]
            if t and t != name:
                found.add(t)
    return found


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack, on, out = [], set(), []
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on.add(root)
        while work:
            v, it = work[-1]
            for w in it:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                    break
                if w in on:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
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
    return out


def test_cycle_finder_finds_a_cycle():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycles_between_modules():
    mods = modules()
    assert len(mods) > 50
    graph = {m: imports(m, p, mods) for m, p in mods.items()}
    assert graph["edge_agent.worker"] >= {"edge_agent.agent", "edge_agent.host"}
    assert cycles(graph) == []


# Layers, bottom up: a module imports only from its own layer or below.
# base: declarations, errors and leaf utilities that import nothing of the project's (but modes)
# (tclfleet.cliutil: the CLI policy every entry point shares — exit codes, one-line errors, the
# connect timeout — on the standard library and the two modules before it)
BASE = ("tclfleet", "tclfleet.errors", "tclfleet.schema", "tclfleet.runfolder", "tclfleet.cliutil", "edge_agent.modes")


def layer(mod: str) -> int:
    if any(mod == b or mod.startswith(b + ".") for b in BASE[1:]) or mod in BASE:
        return 0
    return {"edge_agent": 1, "coordinator": 2, "tclfleet": 3}[mod.split(".")[0]]


def test_layers_import_downwards_only():
    """base (tclfleet.errors, tclfleet.schema, tclfleet.runfolder, tclfleet.cliutil, edge_agent.modes) < edge_agent <
    coordinator < tclfleet (CLI, harness, simulator, firmware, deploy): nothing imports back up."""
    mods = modules()
    up = sorted((m, t) for m, p in mods.items() for t in imports(m, p, mods) if layer(t) > layer(m))
    assert up == []
    assert layer("tclfleet.schema.frames") == 0 and layer("edge_agent.wire") == 1 and layer("tclfleet.fleet.run") == 3
    base = [m for m in mods if layer(m) == 0]
    assert all(layer(t) == 0 for m in base for t in imports(m, mods[m], mods)), "base modules import only base"
