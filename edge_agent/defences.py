"""What one faulty or hostile neighbour can do to an agent, and what bounds it — pure bookkeeping.

Ratio consensus (:mod:`edge_agent.gossip`) adds every frame's increments as they come: without
checks one frame with ``z = 1e12`` moves a neighbour's estimate anywhere in the plausible band,
one frame of round ``2**62`` pushes the fleet out of the schema's range, and one frame whose
slot-0 indicator sum is 1 makes every agent believe the fleet has one member. The checks here
run on every validated frame before consensus absorbs it (``edge_agent/PROTOCOL.md`` §3, "What
one neighbour can do"):

* **Rounds are wall-clock stamps.** A new round is ``max(r + 1, now in ms)``
  (:func:`next_round`), so a receiver knows how old any round can be. A frame whose round lies
  more than :data:`ROUND_AHEAD_MS` ahead of the receiver's clock is dropped (``round_future``),
  and one sender may interrupt a *settled* round of the receiver (one that has run ``settle``
  seconds) at most ``round_budget`` times per ``window_s`` (``round_budget``): a neighbour that
  keeps bumping the round is a violator, while the storm of rounds of a bring-up or of churn
  (young rounds overtaking young rounds) costs nothing.
* **Sequence numbers follow the round's age**: at most one per gossip period since the round
  began, with slack (``seq_future``); so a frame cannot claim more steps than have elapsed.
* **Mass per step**: the denominator sum τ may grow by at most ``n`` (the signed fleet size:
  no agent ever holds more than the whole fleet's mass) per claimed step (``mass_bound``).
* **Drift against the anchor**: once a round has run ``settle`` seconds, a neighbour whose
  increments (Δσ/Δτ, and the constant totals' Δw/Δτ) lie farther from the signed reference than
  the receiver's own estimate by more than ``drift_tol`` is not absorbed (``drift``). Honest
  neighbours are converged by then and pass; a stubborn one that keeps pumping a biased value
  cannot move the receiver away from the anchor.
* **Quarantine**: ``violations`` of the above within ``window_s`` put the sender out of the
  in-neighbour set for ``quarantine_s`` (counted ``nbr_quarantined``; its frames
  ``drop_quarantined``); the receiver starts a new round, which discards every bit of mass the
  offender had injected, fleet-wide, as the round floods.

:class:`Screen` keeps the per-neighbour state; its clock is passed in (wall seconds), so tests
drive it deterministically.
"""

from __future__ import annotations

import time
from collections import deque

from tclbase.schema.configs import DefencesTable

ROUND_AHEAD_MS = 60_000       # a round may lie this far ahead of the receiver's wall clock (clock skew)
SEQ_SLACK = 32                # steps a sender may be ahead of the round's age (scheduler bursts)
SEQ_AGE_SLACK_S = 2.0         # seconds of round age a sender may have seen before the receiver's clock
SETTLE_ROUNDS = 100           # a round is settled after at least this many gossip periods too
# the refusals that count against their sender. Not "implausible": a frame outside the band is
# never absorbed anyway, and honest transients produce a few (a catch-up after a router restart):
# counted against the sender they quarantined honest neighbours, and a one-sided quarantine
# leaks the shares that neighbour still sends (a biased consensus for quarantine_s)
VIOLATIONS = ("round_future", "round_budget", "seq_future", "mass_bound", "drift", "non_monotone")


def next_round(current: int, now: float | None = None) -> int:
    """The round an agent restarts into: ``max(current + 1, now in ms)`` (see module docstring)."""
    return max(int(current) + 1, int((time.time() if now is None else now) * 1000))


class Screen:
    """Per-neighbour violations, round adoptions and quarantine of one agent.

    Parameters
    ----------
    cfg : DefencesTable
        ``[consensus.defences]``.
    gossip_period_s : float
        The agent's gossip period (the sequence and settle bounds are counted in it).
    """

    def __init__(self, cfg: DefencesTable, gossip_period_s: float) -> None:
        self.cfg = cfg
        self.period = float(gossip_period_s)
        self.settle_s = max(cfg.settle_s, SETTLE_ROUNDS * self.period)
        self._viol: dict[str, deque[float]] = {}
        self._adopt: dict[str, deque[float]] = {}
        self.until: dict[str, float] = {}          # quarantined neighbour -> wall time it may return

    def quarantined(self, src: str, now: float) -> bool:
        t = self.until.get(src)
        if t is None:
            return False
        if now >= t:
            del self.until[src]
            self._viol.pop(src, None)
            return False
        return True

    def violation(self, src: str, now: float) -> bool:
        """Record one violation of ``src``; True when it is quarantined by it (now)."""
        q = self._viol.setdefault(src, deque())
        q.append(now)
        while q and q[0] < now - self.cfg.window_s:
            q.popleft()
        if len(q) >= self.cfg.violations and src not in self.until:
            self.until[src] = now + self.cfg.quarantine_s
            q.clear()
            return True
        return False

    def adopt(self, src: str, now: float, settled: bool) -> bool:
        """``src`` makes this agent adopt a new round: within its budget? Only the interruption
        of a ``settled`` round counts."""
        if not settled:
            return True
        q = self._adopt.setdefault(src, deque())
        q.append(now)
        while q and q[0] < now - self.cfg.window_s:
            q.popleft()
        return len(q) <= self.cfg.round_budget

    def round_ok(self, round_: int, now: float) -> bool:
        return round_ <= now * 1000 + ROUND_AHEAD_MS

    def seq_ok(self, round_: int, seq: int, now: float) -> bool:
        """Could the sender have taken ``seq`` steps in round ``round_`` by ``now``?"""
        age = max(0.0, now - round_ / 1000.0) + SEQ_AGE_SLACK_S
        return seq <= 1.5 * age / self.period + SEQ_SLACK

    @staticmethod
    def drifts(ratio: float, own: float, anchor: float, tol: float) -> bool:
        """Does an increment of ratio ``ratio`` lie farther from ``anchor`` than ``own`` by more
        than ``tol`` (relative to the anchor)?"""
        return abs(ratio - anchor) > abs(own - anchor) + tol * abs(anchor)
