"""An agent's share of a regulation request: the fleet totals it gossips and the duty offset it
takes from them (``regulate`` mode).

The regulation totals ride the gossip with the frequency (running sums, same denominator): an
indicator that is 1 at slot 0 only (its mean is 1/N), Σ P, Σ P d, and on a grid of duty levels
λ_g the water-filling sums Σ P clip(λ_g, −down_i, up_i) and Σ P clip(λ_g, −up_i, down_i): the
fleet's signed fill function S at ±λ_g (``edge_agent.law.regulation.signed_fill_level``). With
every TCL inside its lock-out limits they are Σ P min(λ_g, up_i) and Σ P min(λ_g, down_i); a TCL
the clip already holds below its own duty (up_i < 0) counts that shift at every level.

A mixin of :class:`edge_agent.agent.Agent`: its methods run on the agent's scheduler thread and
use the agent's state.
"""

from __future__ import annotations

import math
import time

from tclbase.schema.types import MAX_SUM

from .law.regulation import signed_fill_level_grid

REG_GRID = (0.002, 0.005, 0.01, 0.015, 0.02, 0.03, 0.04, 0.05, 0.07, 0.1)
SIGNED_GRID = tuple(-g for g in reversed(REG_GRID)) + REG_GRID   # the levels of S, increasing


def _shift_at_zero(est: list[float]) -> float:
    """S(0) per agent from gossiped totals ``est``: the fleet's shift at λ = 0 (the lock-out's clip),
    read between the grid's two innermost (symmetric) levels, ``(S(+λ_1) + S(−λ_1)) / 2``."""
    return 0.5 * (est[3] - est[3 + len(REG_GRID)])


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
        vals = ([iota, P, P * self.d_totals] + [P * min(max(g, -down), up) for g in REG_GRID]
                + [P * min(max(g, -up), down) for g in REG_GRID])
        if self.gossips_totals:
            self.cons.inject(vals)
        return vals

    def _totals_only(self, up: float, down: float) -> float:
        self._fleet_totals(up, down)
        return 0.0

    def _regulation_offset(self, up: float, down: float) -> float:
        """This TCL's duty offset for the tick, from its flexibility and the fleet totals.

        Called by the law in ``regulate`` mode with this TCL's flexibility (duty it can add /
        shed and hold within comfort, :func:`edge_agent.law.regulation_state`; signed: its offsets
        lie in ``[−down, up]``). Its totals join the gossiped running sums; the fleet's come back
        as consensus estimates, and every agent takes the same level λ where the fleet's S(λ)
        meets the request — at r = 0 too, where the TCLs inside their limits make up for those the
        lock-out holds off their own duty. No signal in force (none yet, or expired): Δd = 0,
        plain desynchronisation."""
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
        g = len(REG_GRID)
        scale = n
        if guarded:
            # allocation safety. The gossiped totals share one denominator, so mass pumped into it
            # (a stubborn neighbour inside the per-frame bound, or the shares of agents that just
            # died) dilutes every estimate alike: their shape, each sum over Σ P d, holds, and the
            # scale comes from the signed base. The shape must agree with the signed frame (mean
            # duty Σ P d / Σ P against base / rated) and be physical, else the share that needs
            # no gossip; and never more than share_cap times the request (or the fleet's gap from
            # it at λ = 0, never above the signed capacity) spread evenly over the signed fleet.
            dfc = self.cfg.defences
            base = reg["base"]
            why = self._totals_shape_error(est, base, reg.get("rated"), dfc.totals_tol)
            if why is not None:
                self.count("reg_fallback")
                self.count(f"reg_fallback_{why}")     # which rule the totals broke: duty, fill or value
                dd = self.d_nat * abs(req) / base if base > 0 else 0.0
                dd = math.copysign(min(dd, dfc.share_cap * abs(req) / (n * self.cfg.P)), req)
                return min(max(dd, -down), up)
            if abs(n * est[2] / base - 1.0) > dfc.totals_tol:
                self.count("reg_base_diluted")   # scaled back to the signed base (counted, harmless)
            scale = base / est[2]
        sums = [-scale * e for e in reversed(est[3 + g:3 + 2 * g])] + [scale * e for e in est[3:3 + g]]
        if not sums[0] <= req <= sums[-1]:
            self.count("reg_saturated")      # the fleet cannot deliver this much (counted per tick)
        lam = signed_fill_level_grid(req, SIGNED_GRID, sums)
        if guarded:
            gap = abs(req - scale * _shift_at_zero(est))
            cap_dd = dfc.share_cap * min(max(abs(req), gap), reg["cap"]) / (n * self.cfg.P)
            if abs(lam) > cap_dd:
                self.count("reg_share_capped")
                lam = math.copysign(cap_dd, lam)
        return min(max(lam, -down), up)

    @staticmethod
    def _totals_shape_error(est: list[float], base: float, rated: float | None, tol: float) -> str | None:
        """Which rule of the shape the signed frame allows the gossiped totals ``est`` (per-agent
        means of ``[1, P, P d, up grid, down grid]``) break, ``None`` if none: ``"value"`` — Σ P d
        and Σ P positive and finite, Σ P ≥ Σ P d; ``"duty"`` — the mean duty Σ P d / Σ P within
        ``tol`` (relative) of the signed ``base / rated`` (when the frame carries ``rated``);
        ``"fill"`` — no fill function S above what the fleet physically has. Every TCL's
        ``P clip(λ, −down, up)`` moves at most P λ away from its value at λ = 0, sheds at most P d
        and adds at most P (1 − d): so ``S(±λ_g)`` lies within ``λ_g Σ P`` (+ ``tol``) of the
        fleet's shift ``S(0)`` (read between the two innermost levels) and S within
        ``[−Σ P d, Σ P − Σ P d]``. With ``S(0) = 0`` (no TCL clipped) these are the grid sums'
        bounds ``λ Σ P`` and ``min(λ Σ P, Σ P d)``. The bounds are per level, as loose as
        ``tol`` of ``λ_g Σ P``: the running sums of the agents' moving terms can cross slightly
        between levels (the fill makes S monotone)."""
        g = len(REG_GRID)
        vals = est[1:3 + 2 * g]
        if not (base > 0 and all(math.isfinite(v) for v in vals) and est[2] > 0 and est[1] >= est[2]):
            return "value"
        if rated and rated > 0 and abs((est[2] / est[1]) / (base / rated) - 1.0) > tol:
            return "duty"
        P, Pd, slack = est[1], est[2], 1.0 + tol
        ups, downs = est[3:3 + g], est[3 + g:3 + 2 * g]
        s0 = _shift_at_zero(est)
        if -downs[-1] < -Pd * slack or ups[-1] > P - Pd + tol * P:
            return "fill"
        if any(u - s0 > lam * P * slack or s0 + w > lam * P * slack for lam, u, w in zip(REG_GRID, ups, downs)):
            return "fill"
        return None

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
