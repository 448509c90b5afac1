"""Neighbour graphs for gossip and for the sparse form of eq. (10).

Every generator returns a sorted list of undirected edges ``(i, j)`` with ``i < j`` on nodes
``0..n-1``; :func:`neighbours` turns it into adjacency lists. All are seeded.
"""

from __future__ import annotations

import numpy as np

Edge = tuple[int, int]


def _norm(edges: set[Edge]) -> list[Edge]:
    return sorted((min(a, b), max(a, b)) for a, b in edges if a != b)


def complete(n: int) -> list[Edge]:
    """Every pair: the paper's communication graph, eq. (9)."""
    return [(i, j) for i in range(n) for j in range(i + 1, n)]


def ring(n: int) -> list[Edge]:
    """Cycle ``i — i+1``."""
    if n < 2:
        return []
    if n == 2:
        return [(0, 1)]
    return _norm({(i, (i + 1) % n) for i in range(n)})


def ring_chords(n: int, chords: int = 1, seed: int = 0) -> list[Edge]:
    """Ring plus ``chords`` random long-range links per node (seeded)."""
    rng = np.random.default_rng(seed)
    edges = set(ring(n))
    for i in range(n):
        for _ in range(chords):
            j = int(rng.integers(n))
            if j != i and (i - j) % n not in (1, n - 1):
                edges.add((min(i, j), max(i, j)))
    return _norm(edges)


def random_regular(n: int, k: int, seed: int = 0, tries: int = 200) -> list[Edge]:
    """k-regular random graph by the configuration model with rejection (``n k`` even)."""
    if k >= n or (n * k) % 2:
        raise ValueError(f"no {k}-regular graph on {n} nodes")
    rng = np.random.default_rng(seed)
    for _ in range(tries):
        stubs = np.repeat(np.arange(n), k)
        rng.shuffle(stubs)
        pairs = stubs.reshape(-1, 2)
        if np.any(pairs[:, 0] == pairs[:, 1]):
            continue
        edges = {(int(min(a, b)), int(max(a, b))) for a, b in pairs}
        if len(edges) == len(pairs) and is_connected(n, list(edges)):
            return sorted(edges)
    raise RuntimeError(f"could not draw a simple connected {k}-regular graph on {n} nodes")


def small_world(n: int, k: int = 4, p: float = 0.1, seed: int = 0) -> list[Edge]:
    """Watts–Strogatz: ring lattice of degree ``k`` (even), each edge rewired with prob. ``p``."""
    rng = np.random.default_rng(seed)
    edges: set[Edge] = set()
    for i in range(n):
        for step in range(1, k // 2 + 1):
            edges.add((min(i, (i + step) % n), max(i, (i + step) % n)))
    out: set[Edge] = set()
    for a, b in sorted(edges):
        if rng.random() < p:
            for _ in range(10):
                c = int(rng.integers(n))
                e = (min(a, c), max(a, c))
                if c != a and e not in edges and e not in out:
                    out.add(e)
                    break
            else:
                out.add((a, b))
        else:
            out.add((a, b))
    return _norm(out)


def neighbours(n: int, edges: list[Edge]) -> list[list[int]]:
    """Adjacency lists (sorted) from an edge list."""
    adj: list[set[int]] = [set() for _ in range(n)]
    for a, b in edges:
        adj[a].add(b)
        adj[b].add(a)
    return [sorted(s) for s in adj]


def is_connected(n: int, edges: list[Edge]) -> bool:
    """Breadth-first connectivity check."""
    if n <= 1:
        return True
    adj = neighbours(n, edges)
    seen = {0}
    todo = [0]
    while todo:
        for j in adj[todo.pop()]:
            if j not in seen:
                seen.add(j)
                todo.append(j)
    return len(seen) == n


GENERATORS = {
    "complete": lambda n, seed, **kw: complete(n),
    "ring": lambda n, seed, **kw: ring(n),
    "ring_chords": lambda n, seed, chords=1, **kw: ring_chords(n, chords, seed),
    "random_regular": lambda n, seed, k=4, **kw: random_regular(n, k, seed),
    "small_world": lambda n, seed, k=4, p=0.1, **kw: small_world(n, k, p, seed),
}


def make(kind: str, n: int, seed: int = 0, **kw: float) -> list[Edge]:
    """Build a named topology (``complete``, ``ring``, ``ring_chords``, ``random_regular``,
    ``small_world``)."""
    try:
        gen = GENERATORS[kind]
    except KeyError:
        raise ValueError(f"unknown topology {kind!r}; choose one of {sorted(GENERATORS)}") from None
    return gen(n, seed, **kw)
