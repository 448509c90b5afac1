"""Live load following by the networked coordinator (Section V-B, on a real fleet).

Every ``window_s`` seconds the follower reads the requested normalised power P_norm(t) from a
reference (e.g. the PJM regulation signal mapped onto the fleet's reachable P_norm range), asks
the delay calculator (exact inverse of eq. (11)'s steady state, for the live agents' P, d and
slots) for the α that gives it, and has the coordinator sign and push it. At the end of each
window it measures what the fleet did — the RMS of the telemetry-based P_agg over the window's
second half — and records the window: requested and achieved P_norm, and eq. (12)'s RMSE% on the
RMS aggregate with P_base = Σ P d.

α only reshapes the ripple: P_norm (an RMS quantity) follows the request, the mean aggregate
stays Σ P d (recorded per window too).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from .delay_calculator import DelayCalculator


@dataclass
class Window:
    t0: float
    t1: float
    alpha: float
    target_pct: float
    achieved_pct: float = math.nan
    p_mean_kW: float = math.nan
    p_rms_kW: float = math.nan
    rms0_kW: float = math.nan


@dataclass
class LiveFollower:
    """Policy object for :class:`coordinator.service.Coordinator` (``follower=``).

    Parameters
    ----------
    request : callable
        ``request(t) -> (P_norm %, or None)``, ``t`` in seconds since the follower started.
        :meth:`pjm` builds one from the PJM signal.
    window_s : float
        Control window, wall seconds.
    """

    request: Callable[[float, DelayCalculator], float]
    window_s: float = 10.0
    windows: list[Window] = field(default_factory=list)
    t_start: float | None = None

    def choose(self, now: float, calc: DelayCalculator) -> tuple[float, float]:
        """α (rad) and the requested P_norm (%) for the window starting at ``now``."""
        if self.t_start is None:
            self.t_start = now
        target = float(self.request(now - self.t_start, calc))
        lo, hi = calc.reachable()
        target = min(max(target, lo), hi)
        return float(calc.alpha_for(target, clip=True)), target

    def open(self, now: float, alpha: float, target: float, rms0: float) -> None:
        self.windows.append(Window(now, now + self.window_s, alpha, target, rms0_kW=rms0))

    def close(self, samples: list[tuple[float, float]], period_s: float | None = None) -> None:
        """Measure the last window from ``(wall time, P_agg)`` samples: over the largest whole number
        of TCL cycles (``period_s``, wall) that fits after the first quarter of the window (the
        phase lock's settling) — the RMS and mean of a rippled signal over a fractional cycle
        would be biased."""
        if not self.windows:
            return
        w = self.windows[-1]
        usable = 0.75 * (w.t1 - w.t0)
        span = math.floor(usable / period_s) * period_s if period_s and period_s <= usable else usable
        half = [p for t, p in samples if w.t1 - span <= t <= w.t1]
        if len(half) >= 3:
            a = np.asarray(half)
            w.p_mean_kW = float(a.mean())
            w.p_rms_kW = float(np.sqrt(np.mean(a * a)))
            w.achieved_pct = (w.rms0_kW - w.p_rms_kW) / w.rms0_kW * 100

    def summary(self) -> dict[str, float]:
        done = [w for w in self.windows if math.isfinite(w.achieved_pct)]
        if not done:
            return {"windows": 0}
        tgt = np.array([w.target_pct for w in done])
        ach = np.array([w.achieved_pct for w in done])
        rms0 = np.array([w.rms0_kW for w in done])
        base = float(np.mean([w.p_mean_kW for w in done]))
        # eq. (12) on the RMS aggregate: requested rms0·(1 − target) against the measured RMS
        ref_rms, got_rms = rms0 * (1 - tgt / 100), np.array([w.p_rms_kW for w in done])
        return {"windows": len(done), "p_norm_rmse_pp": float(np.sqrt(np.mean((tgt - ach) ** 2))),
                "p_norm_max_err_pp": float(np.max(np.abs(tgt - ach))),
                "rmse_pct_eq12": float(np.sqrt(np.mean((ref_rms - got_rms) ** 2)) / base * 100),
                "p_mean_spread_pct": float(np.ptp([w.p_mean_kW for w in done]) / base * 100)}

    @classmethod
    def pjm(cls, window_s: float = 10.0, day: int | str = 0, time_scale: float = 60.0,
            fill: float = 0.8) -> LiveFollower:
        """Follow the PJM regulation signal r(t) ∈ [−1, 1], mapped onto ``fill`` of the live fleet's
        reachable P_norm range: P_norm(t) = mid + fill·half·r(t)."""
        from .reference import PJMRegulation

        sig = PJMRegulation(p_base=0.0, amplitude=1.0, day=day, time_scale=time_scale)

        def request(t: float, calc: DelayCalculator) -> float:
            lo, hi = calc.reachable()
            return 0.5 * (lo + hi) + fill * 0.5 * (hi - lo) * float(sig.signal(t))
        return cls(request=request, window_s=window_s)
