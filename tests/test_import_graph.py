"""The import graph of the four packages has no cycle (every import counted, also those inside
functions or under ``TYPE_CHECKING``): boundaries run one way. Walked with ``ast``, nothing imported."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("tclbase", "edge_agent", "coordinator", "tclfleet")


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
    assert graph["edge_agent.worker"] >= {"edge_agent.agent", "edge_agent.scheduler"}
    assert graph["edge_agent.scheduler"] >= {"edge_agent.runtime"}
    assert cycles(graph) == []


# Layers, bottom up, by package: a module imports only from its own package or one below it.
#   tclbase     declarations (schema), errors, CLI policy, modes, run folders, atomic files, the bounded
#               inbox, key expressions, Zenoh sessions, neighbour graphs: imports nothing of the others
#   edge_agent  the agent, its law, consensus and wire
#   coordinator the fleet's coordinator
#   tclfleet    CLI, fleet harness, simulator, firmware, deploy, gateway, dashboard
LAYERS = ("tclbase", "edge_agent", "coordinator", "tclfleet")


def layer(mod: str) -> int:
    return LAYERS.index(mod.split(".")[0])


def test_layers_import_downwards_only():
    """tclbase < edge_agent < coordinator < tclfleet: no arrow from a lower package into a higher one."""
    mods = modules()
    up = sorted((m, t) for m, p in mods.items() for t in imports(m, p, mods) if layer(t) > layer(m))
    assert up == []
    assert layer("tclbase.schema.frames") == 0 and layer("edge_agent.wire") == 1 and layer("tclfleet.fleet.run") == 3


def test_layer_check_sees_an_upward_arrow(tmp_path):
    """The checker is not vacuous: an import of edge_agent from tclbase is an upward arrow."""
    p = tmp_path / "bad.py"
    p.write_text("from edge_agent import wire\n")
    mods = modules()
    found = imports("tclbase.bad", p, mods)
    assert "edge_agent.wire" in found and layer("edge_agent.wire") > layer("tclbase.bad")


MAX_LINES = 450   # a source file that outgrows this does more than one job: split it along its seams


def test_every_source_file_does_one_job():
    """No source file of the four packages is longer than MAX_LINES."""
    long = sorted((n, len(p.read_text().splitlines())) for n, p in modules().items()
                  if len(p.read_text().splitlines()) > MAX_LINES)
    assert long == []
