"""Hostile behaviour for the Byzantine nemesis: what an emulated thermostat sends once the harness
turns it hostile (ctl ``op = "byzantine"``, obeyed only under ``[harness] control = "open"`` or
``"signed"``, never by a production agent, whose control is ``"off"``).

The agent keeps running its own law and consensus honestly; only the gossip it puts is forged:

``inflate``  a mass pump: every frame adds one unit of denominator mass (within the per-step
             bound of the signed ``n``) at 1.3 × its own frequency (inside the plausible band):
             a *stubborn* neighbour that, unbounded, drags the whole fleet to its value.
``totals``   poisoned regulation totals: the slot-0 indicator's running sum grows by one each
             frame (one such frame makes every agent believe the fleet has one member: an N-fold
             overshoot at the grid connection).
``rounds``   round jumps: every other frame claims a round ten minutes ahead of the clock, the
             others a fresh round stamped now (each would restart every receiver).
``silent``   a mass sink: it absorbs its neighbours' shares and sends nothing back, token alive.
``replay``   re-puts the signed commands and signal frames it received, old ones first (a
             captured frame replayed on the fleet's keys), one every :data:`REPLAY_EVERY` frames.
``impersonate`` (host transport) gossips, inflated, in the names of its neighbours hosted
             elsewhere, and its host's roster claims them (a dead neighbour kept present).

``edge_agent.defences`` bounds each (``edge_agent/PROTOCOL.md`` §3); ``tests/agent/test_byzantine.py``
and the shipped ``fleet_byzantine.toml`` show it.
"""

from __future__ import annotations

import time

from tclbase.schema.frames import BYZ_ATTACKS

INFLATE_RATIO = 1.3       # × own f: inside the default plausible band (0.5-2 ×)
FUTURE_MS = 600_000       # a round ten minutes ahead
REPLAY_EVERY = 20         # gossip periods between two replayed signed frames
REPLAY_KEEP = 32          # signed frames remembered for replay


class Hostile:
    """The forging state of one hostile agent."""

    def __init__(self, attack: str) -> None:
        if attack not in BYZ_ATTACKS:
            raise ValueError(f"unknown attack {attack!r} (one of {BYZ_ATTACKS})")
        self.attack = attack
        self.es = self.et = 0.0     # mass pumped so far (σ, τ)
        self.ew0 = 0.0              # indicator mass pumped so far
        self.n = 0
        self.captured: list[tuple[str, bytes]] = []   # ("cmd" | "sig", raw envelope) to replay
        self.victims: list[str] | None = None          # impersonate: the foreign neighbours it speaks for

    def forge(self, f_own: float, round_: int, seq: int, y: float, z: float,
              w: list[float] | None) -> tuple[int, int, float, float, list[float] | None] | None:
        """The frame to put instead of the honest ``(round, seq, σ, τ, w)``; ``None``: put nothing."""
        self.n += 1
        a = self.attack
        if a == "silent":
            return None
        if a in ("replay", "impersonate"):
            return round_, seq, y, z, w       # its own gossip stays honest
        if a == "inflate":
            self.es += INFLATE_RATIO * f_own
            self.et += 1.0
            return round_, seq, y + self.es, z + self.et, w
        if a == "totals":
            if w is None:
                return round_, seq, y, z, w
            self.ew0 += 1.0
            return round_, seq, y, z, [w[0] + self.ew0, *w[1:]]
        # rounds
        now_ms = int(time.time() * 1000)
        if self.n % 2:
            return now_ms + FUTURE_MS, 1, f_own, 1.0, None
        return max(round_ + 1, now_ms), 1, f_own, 1.0, None


    # ------------------------------------------------------------------ replay
    def capture(self, kind: str, raw: bytes) -> None:
        """Remember a signed frame this agent received (``kind`` "cmd" or "sig") to replay it."""
        if self.attack == "replay":
            self.captured.append((kind, bytes(raw)))
            del self.captured[:-REPLAY_KEEP]

    def replay_due(self) -> tuple[str, bytes] | None:
        """The captured frame to re-put now (oldest first, in turn), or ``None``."""
        if self.attack != "replay" or not self.captured or self.n % REPLAY_EVERY:
            return None
        return self.captured[(self.n // REPLAY_EVERY) % len(self.captured)]

    # ------------------------------------------------------------------ impersonation
    def impersonated(self, f_own: float, round_: int, seq: int, y: float, z: float,
                     w: list[float] | None) -> tuple[int, int, float, float, list[float] | None]:
        """The sums to send in a victim's name: an inflated pump like ``inflate``'s."""
        self.es += INFLATE_RATIO * f_own
        self.et += 1.0
        return round_, seq, y + self.es, z + self.et, w
