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

Short absences
--------------
Compacting on every leave is right for agents that are gone, wrong for agents that are only out of
reach for a while: a host partition takes half the fleet out of the live set, compaction
re-numbers the other half (every phase target moves by up to π, minutes of re-locking while the
fleet regulates), and the heal moves nearly everybody again. :class:`SlotBook` therefore holds an
absent agent's slot for ``hold_s``: the survivors keep their slots and α keeps tiling the whole
layout (``n_layout`` slots, the vacant ones spread wherever their holders sat); an agent that
comes back within the hold gets its own slot back, and nobody moves. Only when a hold expires does
the layout compact as above. ``hold_s = 0`` is the plain policy.

The hold has a price: while it lasts, the vacant slots are a gap in the phase layout, and the live
fleet's ON count ripples by about the gap's own (≈ √(L d (1 − d)) devices for L absent agents spread
at random, more when they sat together). An agent that is gone for good (a dead host) pays that
ripple for the whole hold, one that comes back saves the survivors' re-locking (several TCL cycles).
Both costs are counted in cycles, so the coordinator runs the book on **fleet time** (the TCLs'
clock, :meth:`coordinator.service.Coordinator.fleet_time`): a 60-s hold is a fifth of a 5-min cycle
at any speedup. Measured on ``fleet_regulation.toml`` (300 agents at 20×, one worker of 50
SIGKILLed): a 60-s *wall* hold (20 fleet minutes, four cycles) cost the hour's composite 0.925 →
0.867, the 60-s fleet hold none of it.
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


class SlotBook:
    """The slot layout over time: :func:`assign_slots` with the slots of absent agents held for
    ``hold_s`` seconds (see *Short absences* above). Times are the caller's clock (wall s)."""

    def __init__(self, hold_s: float = 0.0) -> None:
        if not (hold_s >= 0.0):
            raise ValueError(f"slot hold must be >= 0 s, got {hold_s!r}")
        self.hold_s = float(hold_s)
        self.layout: dict[str, int] = {}     # every agent with a slot, present or held
        self.away: dict[str, float] = {}     # held agents: since when they are absent
        self.compactions = 0                 # holds that expired and compacted the layout

    @property
    def n_layout(self) -> int:
        """Slots the layout spans (live and held): α = 2π / n_layout tiles the cycle."""
        return max(self.layout.values()) + 1 if self.layout else 0

    def reset(self, slots: Mapping[str, int]) -> None:
        """Replace the layout (a balanced layout, or the slots a restarted coordinator adopts)."""
        self.layout = {a: int(k) for a, k in slots.items()}
        self.away.clear()

    def update(self, live: Iterable[str], now: float) -> dict[str, int]:
        """The slots of the ``live`` agents at ``now``: holds start for agents that left, end for
        those back; expired holds compact the layout; joiners are appended."""
        live = set(live)
        for a in self.layout:
            if a not in live:
                self.away.setdefault(a, now)
        for a in [a for a in self.away if a in live]:
            del self.away[a]
        expired = [a for a, t in self.away.items() if now - t >= self.hold_s]
        if expired:
            for a in expired:
                del self.away[a]
            self.compactions += 1
            keep = set(self.layout) - set(expired)
            self.layout = assign_slots({a: k for a, k in self.layout.items() if a in keep}, keep)
        base = self.n_layout
        for i, a in enumerate(sorted(live - self.layout.keys())):
            self.layout[a] = base + i        # joiners after everybody placed or held: nobody moves
        return {a: k for a, k in self.layout.items() if a in live}


def moved(previous: Mapping[str, int], new: Mapping[str, int]) -> int:
    """How many agents present in both maps changed slot."""
    return sum(1 for a, k in new.items() if a in previous and previous[a] != k)


def balanced_slots(d: np.ndarray) -> np.ndarray:
    """Phase slots under which ON arcs anchored at their start also *end* evenly spread.

    With every arc starting at its slot's phase (``arc_anchor = "start"``), the starts tile the
    cycle; TCL i's arc ends ``d_i`` of a cycle later. The ON count is even when the ends tile the
    cycle too, i.e. when the duties along the slot order look like a *low-discrepancy* sequence:
    every run of consecutive slots holds a fair sample of the fleet's duties. Slot ``j`` therefore
    takes the TCL whose duty rank is the rank of ``frac(j φ)`` (φ the golden ratio, whose
    multiples mod 1 are the most even sequence known; Weyl, Kronecker): the ends then sit at
    ``j/N + d_(rank)`` with a discrepancy of ``O(log N / N)`` — a ripple of a few devices at any
    spread of duties, where random slots leave ≈ √(N Var d) devices. A common duty offset
    (regulation) moves every end rigidly and keeps them so; duties that drift apart (weather)
    degrade it towards random slots, never below.

    Measured on 1,000 duties (benchmarks: ON-count std over a cycle): uniform in [0.42, 0.48]
    0.18 % (random slots 0.62 %), in [0.2, 0.8] 0.24 % (random 1.2 %).

    Returns ``k`` per TCL (0…N−1).

    References
    ----------
    .. [1] H. Weyl, "Über die Gleichverteilung von Zahlen mod. Eins", Math. Ann. 77 (1916).
    """
    d = np.asarray(d, dtype=float)
    n = d.size
    by_duty = np.argsort(d, kind="stable")                   # duty rank -> TCL
    golden = (np.arange(n) * ((np.sqrt(5.0) - 1.0) / 2.0)) % 1.0
    rank_of_slot = np.argsort(np.argsort(golden, kind="stable"), kind="stable")
    start = np.empty(n, dtype=np.int64)
    start[by_duty[rank_of_slot]] = np.arange(n)               # slot position j holds that rank's TCL
    # eq. (11): a larger slot starts earlier (θ = 2π f t + α k), so slot = −start
    return (-start) % n


HORIZON_HARMONICS = 48     # ripple harmonics of the cycle weighed (the ON count's Fourier series falls as 1/m)


def _arc_shift(D: np.ndarray, d0: np.ndarray, edges: str) -> np.ndarray:
    """Where each arc starts, in cycles, relative to where it started at the layout's duties
    ``d0`` once its duty has moved to ``D`` (``edge_agent.law.regulation``, *Which edge moves*)."""
    if edges == "centred":
        return -(D - d0) / 2.0                # both edges move by half
    if edges == "retreat":
        return -np.maximum(D - d0, 0.0)       # a wider arc starts earlier, a narrower one ends earlier
    raise ValueError(f"edges must be 'centred' or 'retreat', got {edges!r}")


def ripple_energy(k: np.ndarray, D: np.ndarray, P: np.ndarray, edges: str = "centred",
                  harmonics: int = HORIZON_HARMONICS) -> float:
    """Σ over the forecast times and harmonics of ``|S_m(t)|²``, the ON-power ripple energy of
    phase slots ``k`` (kW²; twice the ripple's variance over a cycle, Parseval).

    TCL i runs its ON arc from ``x_i / N + shift_i(t)`` for ``D[t, i]`` of a cycle, ``x_i = −k_i
    mod N`` the arc's start at the layout (eq. (11); :func:`balanced_slots`): the aggregate of eq.
    (2) over a cycle is ``Σ P d + Σ_m Re(S_m e^{2πimθ})`` with
    ``S_m = Σ_i P_i (e^{−2πim s_i} − e^{−2πim e_i}) / (πim)`` — the harmonics an even layout
    cancels. ``D``: duties (T, N) at the forecast times, ``D[0]`` those the layout is made at."""
    n = k.size
    x = (-np.asarray(k)) % n
    S = (_harmonic_terms(np.asarray(D, float), np.asarray(P, float), edges, harmonics)
         * _positions(x, n, harmonics)).sum(0)
    return float((np.abs(S) ** 2).sum())


def _harmonic_terms(D: np.ndarray, P: np.ndarray, edges: str, harmonics: int) -> np.ndarray:
    """``g[i, m, t]``: TCL i's term of ``S_m(t)`` without its position's factor ``e^{−2πim x_i/N}``."""
    D = np.atleast_2d(D)
    m = np.arange(1, harmonics + 1)[None, :, None]
    s = _arc_shift(D, D[0], edges).T[:, None, :]           # (N, 1, T), cycles
    e = s + D.T[:, None, :]
    return P[:, None, None] * (np.exp(-2j * np.pi * m * s) - np.exp(-2j * np.pi * m * e)) / (1j * np.pi * m)


def _positions(x: np.ndarray, n: int, harmonics: int) -> np.ndarray:
    return np.exp(-2j * np.pi * np.outer(x, np.arange(1, harmonics + 1)) / n)[:, :, None]


def horizon_slots(D: np.ndarray, P: np.ndarray, edges: str = "centred", seed: int = 0,
                  harmonics: int = HORIZON_HARMONICS, batch: int = 2000, max_rounds: int = 60) -> np.ndarray:
    """Phase slots that stay balanced while the duties move along a forecast ``D`` (T, N).

    :func:`balanced_slots` spreads the arc ends of the duties of one moment; when the weather moves
    each TCL's duty by its own amount (its own gains and exposure), those ends scatter and the
    flat aggregate ripples again — at N = 1,000 over a Miami afternoon the ripple triples by the
    evening and the last hours' composites fall to 0.93. Here the layout starts from
    :func:`balanced_slots` at ``D[0]`` and is improved by swapping pairs of TCLs (a local search:
    each round draws ``batch`` random pairs, computes every swap's change of
    :func:`ripple_energy` summed over all the forecast times exactly, and applies the best
    disjoint improving ones, each re-checked against the sums as they stand) until a round finds
    none. Deterministic for a ``seed``. Cost per round ``O(batch · harmonics · T)``.

    Parameters
    ----------
    D : array_like (T, N)
        Each TCL's natural duty at T forecast times (the layout's own moment first), e.g. from the
        weather forecast and each TCL's model (``edge_agent.law.ambient.ambient_cycle``).
    P : array_like (N,)
        Rated power, kW.
    edges : {"centred", "retreat"}
        The law's ``arc_edges``: how a duty change moves the ON arc.

    Returns ``k`` per TCL (0…N−1), like :func:`balanced_slots`.
    """
    D = np.atleast_2d(np.asarray(D, dtype=float))
    P = np.broadcast_to(np.asarray(P, dtype=float), D.shape[1:]).copy()
    n = D.shape[1]
    k0 = balanced_slots(D[0])
    if n < 4 or D.shape[0] < 2:
        return k0
    x = (-k0) % n
    g = _harmonic_terms(D, P, edges, harmonics)
    E = _positions(np.arange(n), n, harmonics)          # each position's factors, once
    S = (g * E[x]).sum(0)
    rng = np.random.default_rng(seed)
    for r in range(max_rounds):
        i, j = rng.integers(0, n, batch), rng.integers(0, n, batch)
        dS = (g[i] - g[j]) * (E[x[j]] - E[x[i]])
        gain = 2.0 * np.real(np.conj(S)[None] * dS).sum((1, 2)) + (np.abs(dS) ** 2).sum((1, 2))
        used: set[int] = set()
        for b in np.argsort(gain)[: max(1, batch // 20)]:
            if gain[b] >= 0:
                break
            a, c = int(i[b]), int(j[b])
            if a == c or a in used or c in used:
                continue
            # the swaps applied before in this round moved S: re-check this one against it
            if 2.0 * np.real(np.conj(S) * dS[b]).sum() + (np.abs(dS[b]) ** 2).sum() >= 0:
                continue
            used.update((a, c))
            S = S + dS[b]
            x[a], x[c] = x[c], x[a]
        if not used:
            break
        if r % 25 == 24:
            S = (g * E[x]).sum(0)     # exact again now and then (no drift of the running sum)
    return (-x) % n
