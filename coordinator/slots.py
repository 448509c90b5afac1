"""Phase-slot assignment with minimal disruption (eq. (11): TCL i sits at phase offset α k_i).

Policy
------
Slots are always the contiguous set ``0 … N−1`` over the *live* agents, so that α = 2π/N tiles
the cycle. On a change of membership:

* survivors keep their **cyclic order**: they are re-numbered by rank of their previous slot,
  so an agent moves only by the slots vacated before it — a leave of L agents shifts any
  survivor's phase by at most ``2π L / N`` (and most by far less);
* joiners are appended after the survivors (ordered by id, so every coordinator replica derives
  the same assignment), and nobody already placed moves for a join;
* an unchanged membership gives back exactly the previous assignment.

The result is a pure function of ``(previous, live)``.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import numpy as np


def assign_slots(previous: Mapping[str, int], live: Iterable[str]) -> dict[str, int]:
    """New slot map for the ``live`` agents given the ``previous`` one (see module docstring)."""
    live = set(live)
    survivors = sorted((k, a) for a, k in previous.items() if a in live)
    out = {a: i for i, (_, a) in enumerate(survivors)}
    for a in sorted(live - out.keys()):
        out[a] = len(out)
    return out


def moved(previous: Mapping[str, int], new: Mapping[str, int]) -> int:
    """How many agents present in both maps changed slot."""
    return sum(1 for a, k in new.items() if a in previous and previous[a] != k)


def balanced_slots(d: np.ndarray) -> np.ndarray:
    """Phase slots under which ON arcs anchored at their start also *end* evenly spread.

    With every arc starting at its slot's phase (``arc_anchor = "start"``), the starts tile the
    cycle; TCL i's arc ends ``e_i = N (d_i − d̄)`` slots from where an average arc would. If the
    ends collide or leave gaps, the ON count swings with the duty spread (≈ √(N Δd/6) devices
    for random slots). Pairing a TCL ``e > 0`` with one ``e < 0`` of about the same size and
    placing them ``e`` slots apart makes each swap its end with the other's start, so both edge
    sets stay evenly spread (blocks of ``2x`` slots hold ``x`` pairs of length ≈ ``x``). A common
    duty offset (regulation) then moves all starts or all ends rigidly and keeps it so.

    Returns ``k`` per TCL (0…N−1).
    """
    d = np.asarray(d, dtype=float)
    n = d.size
    e = np.rint(n * (d - d.mean())).astype(np.int64)
    pos = np.nonzero(e > 0)[0]
    neg = np.nonzero(e < 0)[0]
    pos = pos[np.argsort(-e[pos], kind="stable")]
    neg = neg[np.argsort(e[neg], kind="stable")]
    npair = min(pos.size, neg.size)
    rest = list(np.nonzero(e == 0)[0]) + list(pos[npair:]) + list(neg[npair:])
    start = np.full(n, -1, dtype=np.int64)   # start position of each TCL's arc, in slots
    b, t = 0, 0
    while t < npair:
        x = int(max(1, round((e[pos[t]] - e[neg[t]]) / 2)))
        take = min(x, npair - t)
        if take < x:   # too few pairs of this length left: lay them at their own length
            x = take
        for u in range(take):
            start[pos[t + u]] = b + u
            start[neg[t + u]] = b + x + u
        b += 2 * x
        t += take
    for i in rest:
        start[i] = b
        b += 1
    assert b == n and np.all(start >= 0)
    # eq. (11): a larger slot starts earlier (θ = 2π f t + α k), so slot = −start
    return (-start) % n
