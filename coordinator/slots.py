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
