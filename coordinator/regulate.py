"""Live regulation: the coordinator publishes one signed signal frame; the agents allocate.

Every ``period_s`` of fleet time (PJM RegD changes every 2 s) the coordinator signs
``{"r": r(t), "cap": capacity kW, "base": Σ P d kW}`` with a sequence number and an expiry
(``kind = "sig"``, :mod:`edge_agent.envelope`) and puts it on ``tclfleet/<fleet>/cmd/signal``. It
dispatches nothing: each agent turns ``r · cap`` into its own duty offset from its flexibility
and the fleet totals it gossips (:meth:`edge_agent.agent_regulation.Regulation._regulation_offset`). When the
frames stop (coordinator gone) they expire and the agents fall back to plain desynchronisation.

The baseline is Σ P d of the live agents from their hellos — or, when the fleet follows the
weather and its duties drift, the fleet's own estimate of it (:mod:`coordinator.baseline`: the sum
of every live agent's prediction of its unregulated draw, the gossiped estimates recorded beside);
the capacity a fraction of it (or kW). The capacity the fleet can *offer* for the agents' holding time is what the agents report
from the same totals (telemetry ``offer``: up and down, kW); :meth:`LiveRegulator.offer` takes
the median report, and a committed capacity above it is counted (``capacity_over_offer``).
"""

from __future__ import annotations

import math
import statistics
from dataclasses import dataclass, field

from .regsignal import Signal


@dataclass
class LiveRegulator:
    """Plays ``signal`` from the moment regulation starts (fleet clock), one frame per ``period_s``."""

    signal: Signal
    capacity_frac: float = 0.1
    capacity_kW: float | None = None
    period_s: float = 2.0          # fleet seconds between frames
    ttl_periods: float = 10.0      # a frame lives this many periods (20 fleet s at 2 s: PJM allows ~10 s
    min_ttl_s: float = 1.0         # ... and at least this long in wall time (a loaded host delays frames)
    t_start: float | None = None   # fleet time regulation started
    frames: int = 0
    log: list[dict] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.capacity_kW is None and not (0 < self.capacity_frac <= 1):
            raise ValueError(f"capacity fraction must lie in (0, 1], got {self.capacity_frac!r}")
        if self.capacity_kW is not None and not (math.isfinite(self.capacity_kW) and self.capacity_kW > 0):
            raise ValueError(f"capacity must be a positive number of kW, got {self.capacity_kW!r}")
        if not (math.isfinite(self.period_s) and self.period_s > 0):
            raise ValueError("period_s must be positive")

    def body(self, t_fleet: float, baseline_kW: float) -> dict[str, float]:
        """The frame body at fleet time ``t_fleet`` (0 after the signal's end)."""
        if self.t_start is None:
            self.t_start = t_fleet
        r = float(self.signal.at(t_fleet - self.t_start))
        cap = self.capacity_kW if self.capacity_kW is not None else self.capacity_frac * baseline_kW
        return {"r": max(-1.0, min(1.0, r)), "cap": max(cap, 1e-6), "base": max(baseline_kW, 0.0)}

    @staticmethod
    def offer(reports: list[list[float]]) -> tuple[float, float] | None:
        """Median of the agents' offered (up, down) capacity, kW; ``None`` without reports."""
        ok = [r for r in reports if len(r) == 2 and r[0] >= 0 and r[1] >= 0]
        if not ok:
            return None
        return statistics.median(r[0] for r in ok), statistics.median(r[1] for r in ok)
