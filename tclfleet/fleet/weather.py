"""The weather of a live fleet run: what the harness gives each agent and what the checker scores against.

A fleet scenario's ``[weather]`` (:class:`tclbase.schema.weather.WeatherTable`) is read once by
the harness (:func:`tclbase.weather.load_weather`), trimmed to the run's span of fleet time, and
carried in every worker's spec **once** (``weather_series``, :meth:`FleetWeather.series_table`);
each agent's own view of it — its building's ``Ta_mean``, ``offset``, ``scale``, ``solar`` (drawn
from the scenario's seed over the fleet size, :meth:`tclbase.weather.BuildingWeather.draw`; agent
``i`` gets index ``i``, as in the simulator) and the ambients its law's model cycles between
(:func:`edge_agent.law.ambient.cycling_range`, computed here for the whole fleet at once: 11 ms per
agent alone) — rides in its configuration (``weather``, :meth:`FleetWeather.agent`). The agent
applies it (:mod:`edge_agent.agent_weather`): fleet time 0 (the run's epoch) is the file's
``start``.

The same knowledge gives the checker the **true** baseline: Σ P_i d_i(Ta_i(t)) over the agents
metering at ``t``, each at the ambient it held (:meth:`FleetWeather.true_baseline`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from edge_agent.agent_weather import WEATHER_STEP_S, held_time
from edge_agent.law import rc_from_cycle
from edge_agent.law.ambient import ambient_cycle, cycling_range
from tclbase.schema.weather import WeatherTable
from tclbase.weather import BuildingWeather, WeatherError, WeatherSeries, building_ambient, load_weather

BRINGUP_S = 120.0          # wall s allowed for bring-up besides 0.1 s per agent (the fleet clock runs meanwhile)
MARGIN_S = 3600.0          # fleet s of weather kept past the run's end


def run_span_s(duration_s: float, n: int, speedup: float) -> float:
    """Fleet seconds of weather a run needs: its duration, its bring-up and a margin."""
    return (duration_s + BRINGUP_S + 0.1 * n) * speedup + MARGIN_S


@dataclass
class FleetWeather:
    """The weather of a fleet scenario's ``n`` agents (index ``i``: agent ``a<i>``)."""

    table: WeatherTable
    series: WeatherSeries
    buildings: BuildingWeather
    Ta_lo: np.ndarray
    Ta_hi: np.ndarray

    @classmethod
    def for_scenario(cls, tab: WeatherTable, base_dir: str, tcl: list[dict[str, float]], seed: int,
                     span_s: float, source: str = "") -> FleetWeather:
        """Read the file, trim it to ``span_s`` fleet seconds and draw every building's coefficients
        (``tcl``: each agent's drawn thermostat). A file that cannot be read or does not cover the
        run is a :class:`~tclfleet.sim.scenario.ScenarioError` naming ``weather``."""
        from tclfleet.sim.scenario import ScenarioError

        try:
            full = load_weather(tab, Path(base_dir) if base_dir else None)
            bw = BuildingWeather.draw(full, tab, len(tcl), seed, span_s)
        except WeatherError as e:
            raise ScenarioError("weather.file", tab.file, str(e), source) from None
        keep = full.t_s <= span_s + 3600.0          # one record past the span: interpolation holds
        series = WeatherSeries(full.t_s[keep], full.Ta[keep], full.ghi[keep], full.label)
        arr = {k: np.array([c[k] for c in tcl]) for k in ("P", "Ta", "Ts", "delta", "f", "d")}
        R, C = rc_from_cycle(arr["f"], arr["d"], arr["P"], arr["Ta"], arr["Ts"], arr["delta"])
        lo, hi = cycling_range(R, C, arr["P"], arr["Ts"], arr["delta"])
        return cls(tab, series, BuildingWeather(series, bw.Ta_mean, bw.offset, bw.scale, bw.solar), lo, hi)

    @property
    def n(self) -> int:
        return int(self.Ta_lo.size)

    def series_table(self) -> dict[str, Any]:
        """The series as a worker spec carries it (once per worker)."""
        return self.series.as_table()

    def agent(self, i: int) -> dict[str, float]:
        """Agent ``i``'s view of the weather (its configuration's ``weather``; the series comes from
        its worker's spec). Agents beyond the drawn fleet (joiners) take the coefficients of
        agent ``i mod n``."""
        k = i % self.n
        b = self.buildings
        return {"Ta_mean": float(b.Ta_mean), "offset": float(b.offset[k]), "scale": float(b.scale[k]),
                "solar": float(b.solar[k]), "Ta_lo": float(self.Ta_lo[k]), "Ta_hi": float(self.Ta_hi[k]),
                "step_s": WEATHER_STEP_S}

    def outdoor(self, t_fleet: np.ndarray) -> np.ndarray:
        return self.series.at(np.asarray(t_fleet, dtype=float))[0]


def true_baseline(series: WeatherSeries, agents: dict[str, dict], t_fleet: np.ndarray,
                  metering: dict[str, tuple[float, float]]) -> tuple[np.ndarray, np.ndarray]:
    """The fleet's true unregulated draw Σ P_i d_i(Ta_i(t)) at fleet times ``t_fleet`` (kW), and the
    mean ambient of the agents counted (°C).

    ``agents``: each agent's configuration (with its ``weather``) as the run recorded it;
    ``metering``: the fleet-time span each agent's energy counter reported over (an agent counts
    only inside it: a killed agent's meter stops, and so does its draw). Each ``d_i`` is the
    natural duty of the agent's own model at the ambient it held (the weather sampled every
    ``step_s`` of fleet time, :func:`edge_agent.agent_weather.held_time`), clipped to its cycling
    range as its law's model is (:func:`edge_agent.law.ambient.ambient_cycle`)."""
    t_fleet = np.asarray(t_fleet, dtype=float)
    base, amb, cnt = np.zeros(t_fleet.size), np.zeros(t_fleet.size), np.zeros(t_fleet.size)
    for a, cfg in agents.items():
        w = cfg.get("weather")
        if not w or a not in metering:
            continue
        lo, hi = metering[a]
        on = (t_fleet >= lo) & (t_fleet <= hi)
        if not on.any():
            continue
        th = held_time(t_fleet[on], float(w.get("step_s", WEATHER_STEP_S)))
        Ta_out, ghi = series.at(th)
        Ta = building_ambient(Ta_out, ghi, w["Ta_mean"], w["offset"], w["scale"], w["solar"])
        P, Ts, delta = float(cfg["P"]), float(cfg["Ts"]), float(cfg["delta"])
        R, C = rc_from_cycle(cfg["f"], cfg["d"], P, cfg["Ta"], Ts, delta)
        _, d = ambient_cycle(R, C, P, Ta, Ts, delta, w["Ta_lo"], w["Ta_hi"])
        base[on] += P * d
        amb[on] += Ta
        cnt[on] += 1
    with np.errstate(invalid="ignore", divide="ignore"):
        return base, np.where(cnt > 0, amb / np.maximum(cnt, 1), math.nan)


__all__ = ["FleetWeather", "run_span_s", "true_baseline"]
