"""An agent's share of a regulation request: the fleet totals it gossips and the duty offset it
takes from them (``regulate`` mode).

The regulation totals ride the gossip with the frequency (running sums, same denominator): an
indicator that is 1 at slot 0 only (its mean is 1/N), Σ P, Σ P d, and on a grid of duty levels
λ_g the water-filling sums Σ P min(λ_g, up_i) and Σ P min(λ_g, down_i)
(``edge_agent.law.regulation``).

A mixin of :class:`edge_agent.agent.Agent`: its methods run on the agent's scheduler thread and
use the agent's state.
"""

from __future__ import annotations

import math
import time

from tclbase.schema.types import MAX_SUM

from .law.regulation import fill_level_grid

REG_GRID = (0.002, 0.005, 0.01, 0.015, 0.02, 0.03, 0.04, 0.05, 0.07, 0.1)


class Regulation:
    """The gossiped totals of one agent, its duty offset in ``regulate`` and its offer."""

    def law_fn(self):
        """What the law calls each tick with this TCL's flexibility: the duty offset in
        ``regulate``; in ``desync`` (with ``[consensus] totals``) the totals only, so they are
        converged before the first signal frame; nothing otherwise."""
        if self.mode == "regulate":
            return self._dd_fn
        if self.mode == "desync" and self.gossips_totals:
            return self._totals_only
        return None

    def _fleet_totals(self, up: float, down: float) -> list[float]:
        """This TCL's terms of the gossiped sums (slot-0 indicator, P, P d, the duty grids) —
        joined to the running-sum consensus when it carries totals. ``d`` is its natural duty now
        (under weather it moves: ``d_totals``, edge_agent.agent_weather), so Σ P d is the fleet's baseline now."""
        P = self.cfg.P
        iota = 1.0 if (self.cmd_seq >= 0 and self.indicator) else 0.0
        vals = [iota, P, P * self.d_totals] + [P * min(g, up) for g in REG_GRID] + [P * min(g, down) for g in REG_GRID]
        if self.gossips_totals:
            self.cons.inject(vals)
        return vals

    def _totals_only(self, up: float, down: float) -> float:
        self._fleet_totals(up, down)
        return 0.0

    def _regulation_offset(self, up: float, down: float) -> float:
        """This TCL's duty offset for the tick, from its flexibility and the fleet totals.

        Called by the law in ``regulate`` mode with this TCL's flexibility (duty it can add /
        shed and hold within comfort, :func:`edge_agent.law.regulation_state`). Its totals join
        the gossiped running sums; the fleet's come back as consensus estimates. No signal in
        force (none yet, or expired): Δd = 0, plain desynchronisation."""
        vals = self._fleet_totals(up, down)
        reg = self.reg
        if reg is None:
            self.count("reg_no_signal")
            return 0.0
        if time.time() > reg["expires"]:
            self.reg = None
            self.count("sig_expired")
            return 0.0
        est = self.cons.extra_estimate if self.gossips_totals else vals
        req = reg["r"] * reg["cap"]
        own = up if req >= 0 else down
        guarded = self.screen is not None and bool(self.n_signed)
        if guarded:
            # the signed live n is the fleet size: the gossiped slot-0 indicator, which one
            # neighbour can poison (N -> 1: an N-fold share), only has to agree with it
            n = float(self.n_signed)
            if getattr(self, "_indicator_exact", False) and not (est[0] > 1e-9 and abs(1.0 / (est[0] * n) - 1.0) <= self.cfg.defences.totals_tol):
                self.count("reg_n_mismatch")
        elif est[0] > 1e-9:
            n = 1.0 / est[0]
        elif est[2] > 0:
            n = reg["base"] / est[2]        # no slot-0 indicator heard yet: N from the baseline
            self.count("reg_n_from_baseline")
        else:
            return 0.0
        self.count("reg_ticks")
        if req == 0:
            return 0.0
        g = len(REG_GRID)
        scale = n
        if guarded:
            # allocation safety. The gossiped totals share one denominator, so mass pumped into it
            # (a stubborn neighbour inside the per-frame bound, or the shares of agents that just
            # died) dilutes every estimate alike: their shape, each sum over Σ P d, holds, and the
            # scale comes from the signed base. The shape must agree with the signed frame (mean
            # duty Σ P d / Σ P against base / rated) and be physical, else the share that needs
            # no gossip; and never more than share_cap times the request spread evenly over the
            # signed fleet.
            dfc = self.cfg.defences
            cap_dd = dfc.share_cap * abs(req) / (n * self.cfg.P)
            base = reg["base"]
            if not self._totals_agree(est, base, reg.get("rated"), dfc.totals_tol):
                self.count("reg_fallback")
                dd = self.d_nat * abs(req) / base if base > 0 else 0.0
                return math.copysign(min(dd, own, cap_dd), req)
            if abs(n * est[2] / base - 1.0) > dfc.totals_tol:
                self.count("reg_base_diluted")   # scaled back to the signed base (counted, harmless)
            scale = base / est[2]
        else:
            cap_dd = math.inf
        sums = [scale * e for e in (est[3:3 + g] if req >= 0 else est[3 + g:3 + 2 * g])]
        if abs(req) > sums[-1]:
            self.count("reg_saturated")      # the fleet cannot deliver this much (counted per tick)
        lam = fill_level_grid(abs(req), REG_GRID, sums)
        if lam > cap_dd:
            self.count("reg_share_capped")
        return math.copysign(min(lam, own, cap_dd), req)

    @staticmethod
    def _totals_agree(est: list[float], base: float, rated: float | None, tol: float) -> bool:
        """Whether the gossiped totals ``est`` (per-agent means of ``[1, P, P d, up grid, down
        grid]``) have a shape the signed frame allows: Σ P d and Σ P positive and finite, the mean
        duty Σ P d / Σ P within ``tol`` (relative) of the signed ``base / rated`` (when the frame
        carries ``rated``), and no flexibility sum above what the fleet physically has (adding
        λ of duty to every TCL adds at most λ Σ P; shedding at most Σ P d)."""
        g = len(REG_GRID)
        vals = est[1:3 + 2 * g]
        if not (base > 0 and all(math.isfinite(v) for v in vals) and est[2] > 0 and est[1] >= est[2]):
            return False
        if rated and rated > 0 and abs((est[2] / est[1]) / (base / rated) - 1.0) > tol:
            return False
        slack = 1.0 + tol
        return all(est[3 + k] <= lam * est[1] * slack and est[3 + g + k] <= min(lam * est[1], est[2]) * slack
                   for k, lam in enumerate(REG_GRID))

    def offer(self) -> list[float]:
        """This agent's estimate of what the fleet can add / shed and hold (kW), from the gossiped
        totals at the top of the duty grid; ``[-1, -1]`` when it carries no totals or N is unknown."""
        if not self.gossips_totals:
            return [-1.0, -1.0]
        est = self.cons.extra_estimate
        if not est[0] > 1e-9:
            return [-1.0, -1.0]
        g = len(REG_GRID)
        out = [est[2 + g] / est[0], est[2 + 2 * g] / est[0]]
        if not all(math.isfinite(v) and v < MAX_SUM for v in out):
            self.count("offer_unknown")      # a vanishing indicator estimate: no honest offer to make
            return [-1.0, -1.0]
        return [max(v, 0.0) for v in out]
