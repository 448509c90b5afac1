"""Comfort: the guard that overrides a switching law, and comfort metrics.

The guard (on by default; off reproduces the paper as written): when a TCL's temperature leaves
the deadband ``[Tmin, Tmax]`` by more than ``margin`` °C, thermostat action takes over — cooling
forced ON above, forced OFF below — until the temperature is back inside the band. It is
evaluated at control-tick boundaries, by the simulator, the networked agent and the firmware
alike.

Guard state is an ``int8`` per TCL: ``0`` free, ``+1`` forcing ON (too warm), ``−1`` forcing
OFF (too cold).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

GUARD_FREE, GUARD_FORCE_ON, GUARD_FORCE_OFF = 0, 1, -1


def guard_update(T: ArrayLike, guard: ArrayLike, Tmin: ArrayLike, Tmax: ArrayLike,
                 margin: float) -> tuple[NDArray[np.int8], NDArray[np.bool_]]:
    """Advance the comfort guard at a tick boundary.

    Parameters
    ----------
    T : array_like
        Temperature, °C.
    guard : array_like
        Guard state before the tick (``int8``: 0, +1, −1).
    Tmin, Tmax : array_like
        Deadband, °C.
    margin : float
        Excursion beyond the deadband that triggers an override, °C (≥ 0).

    Returns
    -------
    guard : numpy.ndarray
        New guard state.
    engaged : numpy.ndarray of bool
        TCLs whose override starts at this tick (to be counted).
    """
    T = np.asarray(T, dtype=float)
    g = np.asarray(guard, dtype=np.int8).copy()
    # release once back inside the band
    g[(g == GUARD_FORCE_ON) & (T <= Tmax)] = GUARD_FREE
    g[(g == GUARD_FORCE_OFF) & (T >= Tmin)] = GUARD_FREE
    hot = T > np.asarray(Tmax) + margin
    cold = T < np.asarray(Tmin) - margin
    engaged = (g == GUARD_FREE) & (hot | cold)
    g[engaged & hot] = GUARD_FORCE_ON
    g[engaged & cold] = GUARD_FORCE_OFF
    return g, engaged


def apply_guard(s_law: ArrayLike, guard: ArrayLike) -> NDArray[np.int8]:
    """Switch state after the guard: the law's where the guard is free, forced elsewhere."""
    g = np.asarray(guard)
    return np.where(g == GUARD_FORCE_ON, 1, np.where(g == GUARD_FORCE_OFF, 0, s_law)).astype(np.int8)


def excursion(T: ArrayLike, Tmin: ArrayLike, Tmax: ArrayLike) -> NDArray[np.float64]:
    """Distance outside the deadband, °C (0 inside)."""
    T = np.asarray(T, dtype=float)
    return np.maximum(T - Tmax, 0.0) + np.maximum(Tmin - T, 0.0)


class ComfortAccumulator:
    """Per-TCL comfort tallies from temperatures sampled every ``h`` seconds.

    Records time outside the band (s), degree-minutes outside (°C·min) and the worst
    excursion (°C), treating each sample as holding for ``h`` seconds.
    """

    def __init__(self, n: int) -> None:
        self.time_outside = np.zeros(n)
        self.degree_minutes = np.zeros(n)
        self.worst = np.zeros(n)
        self.duration = 0.0

    def add(self, T: ArrayLike, Tmin: ArrayLike, Tmax: ArrayLike, h: float) -> None:
        """Account one sample of all TCLs, held for ``h`` seconds."""
        e = excursion(T, Tmin, Tmax)
        self.time_outside += (e > 0) * h
        self.degree_minutes += e * (h / 60.0)
        np.maximum(self.worst, e, out=self.worst)
        self.duration += h

    def add_many(self, T: ArrayLike, Tmin: ArrayLike, Tmax: ArrayLike, h: float) -> None:
        """Account ``K`` samples of all TCLs at once, ``T`` of shape ``(K, N)``, each held for ``h``
        seconds: :meth:`add` of each row, summed over the rows first (equal up to rounding)."""
        e = excursion(T, Tmin, Tmax)
        self.time_outside += (e > 0).sum(axis=0) * h
        self.degree_minutes += e.sum(axis=0) * (h / 60.0)
        np.maximum(self.worst, e.max(axis=0, initial=0.0), out=self.worst)
        self.duration += h * e.shape[0]

    def summary(self) -> dict[str, float]:
        """Fleet summary: means and maxima over TCLs."""
        dur = max(self.duration, 1e-12)
        return {
            "time_outside_frac_mean": float(self.time_outside.mean() / dur),
            "time_outside_s_max": float(self.time_outside.max(initial=0.0)),
            "degree_minutes_mean": float(self.degree_minutes.mean()),
            "degree_minutes_max": float(self.degree_minutes.max(initial=0.0)),
            "worst_excursion_C": float(self.worst.max(initial=0.0)),
            "tcls_ever_outside_frac": float((self.worst > 0).mean()) if self.worst.size else 0.0,
        }
