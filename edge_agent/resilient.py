"""Resilient consensus against Byzantine neighbours: W-MSR (LeBlanc, Zhang, Koutsoukos, Sundaram,
"Resilient asymptotic consensus in robust networks", IEEE JSAC 31(4), 2013,
doi:10.1109/JSAC.2013.130413).

Weighted Mean-Subsequence-Reduced, parameter ``F`` (the number of faulty neighbours tolerated):
at each round node ``i`` sorts the values it heard from its neighbours; among the values
**strictly above** its own it discards the ``F`` largest (all of them if there are fewer than
``F``), and among those **strictly below** its own the ``F`` smallest (all if fewer); values equal
to its own are kept. It then moves to a convex combination of its own value and the kept ones::

    x_i ← x_i + ε Σ_{j kept} (x_j − x_i)        (ε ≤ 1/(|kept|+1): a convex combination)

Guarantee (F-local model): if every node has at most ``F`` Byzantine neighbours and the graph is
``(2F+1)``-robust (a complete graph on ``n ≥ 4F+1`` nodes is), every honest node stays inside,
and converges to a point of, ``[min, max]`` of the honest initial values — whatever the Byzantine
nodes send (extreme values, oscillations, different values to different receivers).

How it composes with the agent's consensus (``edge_agent.gossip``):

* W-MSR works on **values**, so it runs on the Laplace-mode gossip frames (``m = 1``: ``y`` is
  the sender's current frequency, ``z = 1``). It cannot run on the running sums of ratio
  consensus: σ, τ grow without bound and are not comparable with the receiver's own value, and
  trimming any part of them destroys the mass conservation that makes ratio consensus exact.
* It therefore does **not** preserve the exact average: the honest nodes agree on *some* value
  within the honest range (trimming honest extremes biases it). It is the option for adversarial
  settings (``consensus.algorithm = "wmsr"``, ``consensus.f_byzantine = F``); lossy-but-honest
  fleets keep ratio consensus.
* **Rounds carry no authority here.** Ratio consensus needs rounds (mass of a departed agent must
  be discarded together), W-MSR does not: its whole state is one value, and any value it holds is
  already inside the honest range. So a frame of a higher round does *not* restart the receiver
  (in ``LaplaceConsensus`` it does, and a Byzantine agent bumping the round in every frame keeps
  the fleet from ever converging), and :meth:`restart` (called by the agent on membership changes,
  which a Byzantine agent can also provoke by toggling its liveliness token) only moves to the new
  round and forgets the neighbours' sequence numbers — it keeps the current value. Staleness is
  judged per sender on ``(round, seq)``.
* A neighbour that sends nothing in a round is simply absent from that round's sort (under loss
  the trimming acts on the frames that arrived).

:class:`ResilientConsensus` has the same interface as ``LaplaceConsensus`` (``receive``,
``step``, ``estimate``, ``restart``, ``forget``, ``y``, ``z``), so the agent hosts it unchanged.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

from .gossip import ValueGossip

WMSR = "wmsr"


def wmsr_keep(own: float, values: Iterable[float], F: int) -> list[float]:
    """The neighbour values W-MSR keeps: drop the ``F`` largest strictly above ``own`` and the
    ``F`` smallest strictly below it (all of them on a side holding fewer than ``F``)."""
    if F < 0:
        raise ValueError("F must be >= 0")
    vals = [float(v) for v in values if math.isfinite(v)]
    above = sorted(v for v in vals if v > own)
    below = sorted(v for v in vals if v < own)
    equal = [v for v in vals if v == own]
    above = above[:max(len(above) - F, 0)]
    below = below[min(F, len(below)):]
    return below + equal + above


def wmsr_step(own: float, values: Iterable[float], F: int, eps: float | None = None) -> float:
    """One W-MSR update of ``own`` from the neighbour ``values`` heard this round.

    ``eps`` (default ``1/(kept + 1)``: the uniform average of own and kept values) must satisfy
    ``0 < eps ≤ 1/(kept + 1)`` for the update to be a convex combination."""
    kept = wmsr_keep(own, values, F)
    if not kept:
        return own
    e = 1.0 / (len(kept) + 1) if eps is None else float(eps)
    if not 0 < e <= 1.0 / (len(kept) + 1) + 1e-12:
        raise ValueError(f"eps must lie in (0, 1/(kept+1)] = (0, {1.0 / (len(kept) + 1):.4g}], got {e}")
    return own + e * sum(v - own for v in kept)


class ResilientConsensus(ValueGossip):
    """W-MSR on the frequency, driven like :class:`edge_agent.gossip.LaplaceConsensus`.

    Parameters
    ----------
    value : float
        Own natural frequency (Hz).
    F : int
        Byzantine neighbours tolerated (trimmed on each side).
    step : float or None
        ``ε``; ``None`` uses ``1/(kept+1)`` every round (uniform weights, always convex).
    """

    algorithm = WMSR

    def __init__(self, value: float, F: int = 1, step: float | None = None, round_: int = 0) -> None:
        if int(F) != F or F < 0:
            raise ValueError("F must be a non-negative integer")
        self.value = float(value)
        self.F = int(F)
        self.eps = step
        self.trimmed = 0          # cumulative count of neighbour values discarded
        self.f = self.value
        self.restarted = False
        self.restart(round_)

    def restart(self, round_: int) -> None:
        """Enter round ``round_``: fresh sequence numbers, the current value is kept (see module doc)."""
        self.round = max(int(round_), getattr(self, "round", 0))
        self._new_round()

    def receive(self, src: str, round_: int, seq: int, y: float, z: float) -> str | None:
        self.restarted = False
        return self._hear(src, (int(round_), int(seq)), (-1, 0), y)   # staleness per sender on (round, seq)

    def step(self, degree: int) -> tuple[int, float, float]:
        vals = list(self.inbox.values())
        kept = wmsr_keep(self.f, vals, self.F)
        self.trimmed += len(vals) - len(kept)
        if kept:
            e = 1.0 / (len(kept) + 1) if self.eps is None else min(self.eps, 1.0 / (len(kept) + 1))
            self.f = self.f + e * sum(v - self.f for v in kept)
        return self._sent()
