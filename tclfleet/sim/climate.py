"""The simulator's weather: each building's ambient over the run, applied tick by tick.

A scenario's ``[weather]`` (:class:`tclbase.schema.weather.WeatherTable`) is read once
(:func:`series_for`, cached per file and start), each building's coefficients are drawn from the
scenario's seed (:class:`tclbase.weather.BuildingWeather`), and at every control tick
:meth:`Climate.step` moves every TCL to its ambient at the tick's start
(:func:`edge_agent.law.ambient.set_ambient`): held over the tick, so eq. (1) keeps its exact
update. The law follows from each TCL's own model (its natural ``(f, d)`` at that ambient) and
the consensus follows the moving mean (dynamic average consensus, in :func:`.population.simulate`).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from edge_agent.law import TCLParams
from edge_agent.law.ambient import ambient_cycle, cycling_range, saturated, set_ambient
from tclbase.schema.weather import WeatherTable
from tclbase.weather import BuildingWeather, WeatherError, WeatherSeries, load_weather

WEATHER_SAMPLES = 97      # ambients checked over a run for the engine's shortest-run bound


@functools.lru_cache(maxsize=16)
def _cached(file: str, fmt: str, start: object, base: str) -> WeatherSeries:
    tab = WeatherTable(file=file, format=fmt, start=start)  # type: ignore[arg-type]
    return load_weather(tab, Path(base) if base else None)


def series_for(tab: WeatherTable, base_dir: str = "") -> WeatherSeries:
    """The series of a ``[weather]`` table (read once per file and start in a process)."""
    return _cached(tab.file, tab.format, tab.start, base_dir)


@dataclass
class Climate:
    """Each building's ambient over a run and the range its law's model cycles in."""

    weather: BuildingWeather
    Ta_lo: NDArray[np.float64]
    Ta_hi: NDArray[np.float64]

    @classmethod
    def for_fleet(cls, tab: WeatherTable, base_dir: str, p: TCLParams, seed: int, duration: float) -> Climate:
        try:
            bw = BuildingWeather.draw(series_for(tab, base_dir), tab, p.n, seed, duration)
        except WeatherError as e:
            from .scenario import ScenarioError
            raise ScenarioError("weather", tab.file, str(e)) from None
        lo, hi = cycling_range(p.R, p.C, p.P, p.Ts, p.delta)
        return cls(bw, lo, hi)

    def ambient(self, t: float) -> NDArray[np.float64]:
        return self.weather.ambient(t)

    def step(self, p: TCLParams, t: float) -> NDArray[np.float64]:
        """Move the fleet to its ambient at ``t`` (s); returns each natural frequency's change (Hz)."""
        return set_ambient(p, self.ambient(t), self.Ta_lo, self.Ta_hi)

    def saturated(self, p: TCLParams) -> NDArray[np.bool_]:
        return saturated(p.Ta, self.Ta_lo, self.Ta_hi)

    def duty_extremes(self, p: TCLParams, duration: float) -> tuple[NDArray, NDArray, float]:
        """Each TCL's least and greatest natural duty over ``[0, duration]`` and the greatest
        natural frequency (Hz), from :data:`WEATHER_SAMPLES` ambients (the weather is linear
        between records, so a sample per record would do; these are denser for short files)."""
        dmin, dmax, fmax = np.ones(p.n), np.zeros(p.n), 0.0
        for t in np.linspace(0.0, duration, WEATHER_SAMPLES):
            f, d = ambient_cycle(p.R, p.C, p.P, self.ambient(float(t)), p.Ts, p.delta, self.Ta_lo, self.Ta_hi)
            dmin, dmax, fmax = np.minimum(dmin, d), np.maximum(dmax, d), max(fmax, float(f.max()))
        return dmin, dmax, fmax


__all__ = ["Climate", "series_for"]
