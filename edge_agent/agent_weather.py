"""An agent whose TCL follows the weather: its ambient, natural cycle and consensus value move.

A real thermostat gets the outdoor temperature from a service; the agent gets it from its
configuration's ``weather`` (the fleet harness puts the series in its worker's spec once and each
agent's building coefficients in its configuration: :mod:`tclfleet.fleet.weather`):
``series`` (a :class:`tclbase.weather.WeatherSeries` or its table), ``Ta_mean``, ``offset``,
``scale``, ``solar`` (:func:`tclbase.weather.building_ambient`), and optionally ``Ta_lo`` /
``Ta_hi`` (the ambients its law's model cycles between, :func:`edge_agent.law.ambient.cycling_range`;
computed here when absent) and ``step_s``.

At a control tick at fleet time ``t`` the agent samples the weather at ``held_time(t, step_s)``
(the last multiple of ``step_s``: every agent samples the same instants, and each sample is held
until the next — piecewise constant, so eq. (1) keeps its exact update) and, when that moved,

* moves its TCL there (:func:`edge_agent.law.ambient.set_ambient`: ``Ta``, the ON equilibrium, the
  natural ``(f, d)`` of its own model, the duty's bias and arc) — the law, the comfort guard and
  the lock-out run on it as before;
* sets its consensus value to the new natural frequency (``set_value``: the change joins its
  running mass — *dynamic average consensus*, so the fleet agrees on the current mean);
* gossips its current ``P d`` in the regulation totals (:meth:`edge_agent.agent_regulation.Regulation._fleet_totals`
  reads ``d_totals``, which follows ``d_nat`` — rate-limited under the defences, as ``set_value``
  spreads the frequency's change, so that a weather step is never judged a drift), reports ``Ta``, its natural ``fnat`` / ``dnat`` and its
  estimate of the fleet's baseline Σ P d (``base``, from the gossiped totals) in its telemetry.

``step_s`` (default :data:`WEATHER_STEP_S`) trades CPU for resolution: a sample costs ~30 µs per
agent, and an afternoon's outdoor temperature moves ~0.02 °C in 30 fleet s.

The phase clock. With ``[law] phase_clock = "integrated"`` (``2π ∫ f dt``: a frequency that
follows the weather moves no phase) the agent runs ``"time"`` until its first ``regulate`` tick and
the integrated clock from there on (anchored there by the law's own rule), as the simulator
anchors it at the regulation start. Agents without ``weather`` and with the default clock behave
exactly as before.
"""

from __future__ import annotations

import math
import time
from typing import Any

import msgspec
import numpy as np

from .law.ambient import set_ambient

WEATHER_STEP_S = 30.0     # fleet s between two weather samples (module docstring)


def held_time(t: Any, step_s: float) -> Any:
    """The weather sample in force at fleet time(s) ``t``: the last multiple of ``step_s``."""
    return np.floor(np.asarray(t, dtype=float) / step_s + 1e-9) * step_s


class _Weather:
    """One agent's building under the weather (see the module docstring)."""

    __slots__ = ("series", "Ta_mean", "offset", "scale", "solar", "lo", "hi", "step", "t_held")

    def __init__(self, w: dict, law: Any) -> None:
        from edge_agent.law.ambient import cycling_range
        from tclbase.weather import WeatherSeries

        s = w["series"]
        self.series = s if isinstance(s, WeatherSeries) else WeatherSeries.from_table(s)
        self.Ta_mean, self.offset = float(w["Ta_mean"]), float(w.get("offset", 0.0))
        self.scale, self.solar = float(w.get("scale", 1.0)), float(w.get("solar", 0.0))
        self.step = float(w.get("step_s", WEATHER_STEP_S))
        if not (math.isfinite(self.step) and self.step > 0):
            raise ValueError(f"weather.step_s must be positive, got {self.step!r}")
        p = law.p
        if "Ta_lo" in w and "Ta_hi" in w:
            self.lo, self.hi = np.array([float(w["Ta_lo"])]), np.array([float(w["Ta_hi"])])
        else:
            self.lo, self.hi = cycling_range(p.R, p.C, p.P, p.Ts, p.delta)
        self.t_held = math.nan

    def ambient(self, t: float) -> float:
        from tclbase.weather import building_ambient

        Ta, ghi = self.series.at(t)
        return float(building_ambient(float(Ta), float(ghi), self.Ta_mean, self.offset, self.scale, self.solar))


class AgentWeather:
    """The weather and phase-clock share of :class:`edge_agent.agent.Agent` (module docstring)."""

    def _weather_init(self) -> None:
        """Called at the end of ``Agent.__init__``: natural cycle from the configuration, the
        phase clock to start on, and the weather (moved to the ambient of the fleet time now)."""
        self.f_nat, self.d_nat = float(self.cfg.f), float(self.cfg.d)
        self.d_totals = self.d_nat          # the duty the gossiped totals carry (follows d_nat, pre_tick)
        self.Ta_now: float | None = None
        self._wx: _Weather | None = None
        self._clock_law = None
        law = self.law
        if getattr(self.cfg.law, "phase_clock", "time") == "integrated" and hasattr(law, "cfg_free"):
            self._clock_law = law.cfg                       # swapped in at the first regulate tick
            _set_law_cfg(law, msgspec.structs.replace(law.cfg, phase_clock="time"))
        w = getattr(self.cfg, "weather", None)
        if not w:
            return
        if not hasattr(law, "p"):
            self.count("weather_unsupported")   # a law run elsewhere (a board) keeps its own ambient
            return
        self._wx = _Weather(w, law)
        self.follow_weather(self.clock.fleet(time.time()), first=True)
        self.d_totals = self.d_nat

    def pre_tick(self, t: float) -> None:
        """Before the control tick at fleet time ``t``: the phase clock and the weather."""
        if self._clock_law is not None and self.mode == "regulate":
            _set_law_cfg(self.law, self._clock_law)   # the integrated clock from here on (anchored by the law)
            self._clock_law = None
            self.count("phase_clock_integrated")
        if self._wx is not None:
            self.follow_weather(t)
            self._follow_totals()

    def _follow_totals(self) -> None:
        """The duty the gossiped totals carry follows the natural duty; with the defences on, by at
        most :data:`edge_agent.gossip.SPREAD_TOL` × ``drift_tol`` of it per gossip round, as
        ``set_value`` spreads the frequency's change: a weather step is no drift."""
        gap = self.d_nat - self.d_totals
        if not gap:
            return
        if self.screen is not None:
            from .gossip import SPREAD_TOL

            per_round = min(1.0, self.cfg.law.h / self.clock.speedup / self.cfg.gossip_period_s)
            cap = SPREAD_TOL * self.cfg.defences.drift_tol * self.d_totals * per_round
            gap = max(-cap, min(cap, gap))
        self.d_totals += gap

    def follow_weather(self, t: float, first: bool = False) -> None:
        """Move this TCL to its ambient at the weather sample in force at fleet time ``t``
        (``first``: before the agent gossips, its consensus value is replaced at once)."""
        wx = self._wx
        # held_time of one fleet time, in scalar arithmetic (the same operations: this runs every tick)
        x = t / wx.step + 1e-9
        th = math.floor(x) * wx.step if math.isfinite(x) else float(held_time(t, wx.step))
        if th == wx.t_held:
            return
        wx.t_held = th
        Ta = wx.ambient(th)
        law = self.law
        set_ambient(law.p, np.array([Ta]), wx.lo, wx.hi)
        law.version = getattr(law, "version", 0) + 1    # tick_many's cached parameters are stale
        self.f_nat, self.d_nat, self.Ta_now = float(law.p.f_nat[0]), float(law.p.d[0]), Ta
        set_value = getattr(self.cons, "set_value", None)
        if set_value is not None:
            set_value(self.f_nat, spread=not first)   # dynamic average consensus: Σ f follows Σ f_nat(t)
        else:
            self.count("weather_consensus_fixed")   # a consensus without running values (W-MSR)
        if Ta < wx.lo[0] or Ta > wx.hi[0]:
            self.count("weather_saturated_steps")   # beyond its cycling range: the guard holds the room
        self.count("weather_steps")

    def weather_telemetry(self) -> dict[str, float]:
        """What the telemetry adds under weather: the ambient (``Ta``) and this agent's estimate of
        the fleet's baseline Σ P d from the gossiped totals (``base``, kW; absent while unknown)."""
        if self._wx is None or self.Ta_now is None:
            return {}
        out = {"Ta": self.Ta_now}
        if self.gossips_totals:
            est = self.cons.extra_estimate
            if est[0] > 1e-9 and est[2] > 0:
                b = est[2] / est[0]
                if math.isfinite(b) and b < 1e9:
                    out["base"] = b
        return out


def _set_law_cfg(runner: Any, cfg: Any) -> None:
    """Give a :class:`edge_agent.lawpath.LawRunner` another law configuration (and its free twin
    and grouping key, as its constructor derives them)."""
    runner.cfg = cfg
    runner.cfg_free = msgspec.structs.replace(cfg, phase_mode="locked", lock_gain=0.0)
    runner.cfg_key = msgspec.structs.astuple(cfg)


__all__ = ["WEATHER_STEP_S", "AgentWeather", "held_time"]
