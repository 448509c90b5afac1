"""Hybrid thermal model of one TCL, eq. (1) of Singh & Bajaria, vectorised over TCLs.

Conventions used throughout tclfleet
-------------------------------------
* time in seconds, temperature in °C, power in kW;
* R in °C/kW and C in kWh/°C (the paper's Table I units), so the time constant is
  ``tau = 3600 * R * C`` seconds;
* the TCL is a cooling load (air conditioner / fridge): ``s = 1`` draws ``P`` and pulls the
  temperature towards ``Ta - P R``; ``s = 0`` lets it relax to ``Ta``.

Eq. (1) is a linear ODE with a piecewise-constant input, so it is integrated **exactly**:
over a step of ``dt`` with constant ``s`` the solution is an exponential relaxation towards
the equilibrium, with no discretisation error at any step size.

References
----------
.. [1] K. Singh, P. Bajaria, "Thermostatic control for demand response using distributed
   averaging and deep neural networks", eq. (1).
.. [2] D. S. Callaway, "Tapping the energy storage potential in electric loads to deliver load
   following and regulation", Energy Conversion and Management 50 (2009).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

SECONDS_PER_HOUR = 3600.0


def time_constant(R: ArrayLike, C: ArrayLike) -> NDArray[np.float64]:
    """Thermal time constant ``tau = R C`` in seconds.

    Parameters
    ----------
    R : array_like
        Thermal resistance, °C/kW.
    C : array_like
        Thermal capacitance, kWh/°C.

    Returns
    -------
    numpy.ndarray
        ``3600 R C``, s.
    """
    return SECONDS_PER_HOUR * np.asarray(R, dtype=float) * np.asarray(C, dtype=float)


def equilibrium_temperature(s: ArrayLike, Ta: ArrayLike, P: ArrayLike, R: ArrayLike) -> NDArray[np.float64]:
    """Temperature the room relaxes to with the switch held at ``s``, eq. (1).

    ``T_eq = Ta - s P R`` (°C): ambient when off, ``Ta - P R`` when cooling.
    """
    return np.asarray(Ta, dtype=float) - np.asarray(s, dtype=float) * np.asarray(P, dtype=float) * np.asarray(R, dtype=float)


def temperature_step(T: ArrayLike, s: ArrayLike, Ta: ArrayLike, P: ArrayLike, R: ArrayLike,
                     decay: ArrayLike) -> NDArray[np.float64]:
    """Exact update of eq. (1) over one step with the switch held constant.

    ``T(t+dt) = T_eq + (T(t) - T_eq) * exp(-dt / tau)``.

    Parameters
    ----------
    T : array_like
        Temperature at the start of the step, °C.
    s : array_like
        Switch state during the step (0 or 1).
    Ta, P, R : array_like
        Ambient temperature (°C), power (kW), thermal resistance (°C/kW).
    decay : array_like
        ``exp(-dt / tau)`` for the step, from :func:`step_decay` (precomputed because the step
        is fixed and ``exp`` is the costly part).

    Returns
    -------
    numpy.ndarray
        Temperature at the end of the step, °C.
    """
    Teq = equilibrium_temperature(s, Ta, P, R)
    return Teq + (np.asarray(T, dtype=float) - Teq) * decay


def step_decay(dt: float, R: ArrayLike, C: ArrayLike) -> NDArray[np.float64]:
    """``exp(-dt / tau)`` for a step of ``dt`` seconds (dimensionless)."""
    return np.exp(-float(dt) / time_constant(R, C))


def deadband(Ts: ArrayLike, delta: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Hysteresis limits ``(Tmin, Tmax) = (Ts - δ/2, Ts + δ/2)``, °C, eq. (1)."""
    Ts = np.asarray(Ts, dtype=float)
    half = 0.5 * np.asarray(delta, dtype=float)
    return Ts - half, Ts + half


def natural_cycle(R: ArrayLike, C: ArrayLike, P: ArrayLike, Ta: ArrayLike, Ts: ArrayLike,
                  delta: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Natural switching frequency and duty cycle of a hysteresis thermostat, eq. (1).

    With the temperature cycling between ``Tmin`` and ``Tmax``:

    * ON (cooling) from ``Tmax`` down to ``Tmin``:
      ``t_on = tau ln((Tmax - Ta + P R) / (Tmin - Ta + P R))``;
    * OFF (warming) from ``Tmin`` up to ``Tmax``:
      ``t_off = tau ln((Ta - Tmin) / (Ta - Tmax))``.

    Returns
    -------
    f : numpy.ndarray
        ``1 / (t_on + t_off)``, Hz.
    d : numpy.ndarray
        ``t_on / (t_on + t_off)``, the ON fraction (dimensionless).

    Raises
    ------
    ValueError
        If a TCL cannot cycle: the ambient is not above ``Tmax`` or the cooling equilibrium
        ``Ta - P R`` is not below ``Tmin``.
    """
    tau = time_constant(R, C)
    Tmin, Tmax = deadband(Ts, delta)
    Ta = np.asarray(Ta, dtype=float)
    PR = np.asarray(P, dtype=float) * np.asarray(R, dtype=float)
    if np.any(Ta <= Tmax) or np.any(Ta - PR >= Tmin):
        raise ValueError("TCL cannot cycle: need Ta > Ts + delta/2 and Ta - P*R < Ts - delta/2")
    t_on = tau * np.log((Tmax - Ta + PR) / (Tmin - Ta + PR))
    t_off = tau * np.log((Ta - Tmin) / (Ta - Tmax))
    period = t_on + t_off
    return 1.0 / period, t_on / period


def rc_from_cycle(f: ArrayLike, d: ArrayLike, P: ArrayLike, Ta: ArrayLike, Ts: ArrayLike,
                  delta: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Inverse of :func:`natural_cycle`: the (R, C) whose thermostat cycles at ``(f, d)``.

    The paper drives the switching law from measured ``(f, d)`` but quotes R and C that do not
    reproduce them through eq. (1) (see the reproduction report). tclfleet instead derives a
    thermal model *consistent* with ``(f, d)``. With ``A = Ta - Tmin`` the ON-time logarithm is
    ``ln(1 + δ / (P R - A))``, and ``t_on / t_off = d / (1 - d)`` gives the closed form

    ``P R = A + δ / expm1( d/(1-d) * ln((Ta - Tmin) / (Ta - Tmax)) )``,

    then ``tau = t_off / ln((Ta - Tmin) / (Ta - Tmax))`` with ``t_off = (1 - d) / f``.

    Parameters
    ----------
    f : array_like
        Natural switching frequency, Hz.
    d : array_like
        Duty cycle, in (0, 1).
    P, Ta, Ts, delta : array_like
        Power (kW), ambient (°C), set point (°C), deadband (°C); needs ``Ta > Ts + delta/2``.

    Returns
    -------
    R : numpy.ndarray
        °C/kW.
    C : numpy.ndarray
        kWh/°C.
    """
    f, d, P, Ta, Ts, delta = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (f, d, P, Ta, Ts, delta)))
    if np.any((d <= 0) | (d >= 1)):
        raise ValueError("duty cycle d must lie in (0, 1)")
    if np.any(f <= 0) or np.any(P <= 0):
        raise ValueError("f and P must be positive")
    Tmin, Tmax = deadband(Ts, delta)
    if np.any(Ta <= Tmax):
        raise ValueError("ambient Ta must exceed Ts + delta/2 for a cooling TCL to cycle")
    off_log = np.log((Ta - Tmin) / (Ta - Tmax))
    x = (Ta - Tmin) + (Tmax - Tmin) / np.expm1(d / (1.0 - d) * off_log)
    R = x / P
    tau = (1.0 - d) / f / off_log
    C = tau / (SECONDS_PER_HOUR * R)
    return R, C
