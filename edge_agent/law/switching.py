"""Switching laws of a TCL: thermostat, Boolean phase oscillator, distributed averaging.

All functions are pure and vectorised over TCLs (numpy arrays of shape ``(N,)``).

* :func:`hysteresis_switch` — the plain thermostat, eq. (1) ("no control").
* :func:`kuramoto_rate` — the Boolean phase oscillator of Bajaria et al., eq. (4)–(6).
* :func:`duty_bias`, :func:`phase_switch` — the switching signal of eq. (6)/(11).
* :func:`slot_phase`, :func:`locked_phase_rate` — how a distributed-averaging agent keeps its
  phase continuous yet aligned to the shared fleet clock of eq. (11) (see below).

Phase continuity (a choice tclfleet makes, not in the paper)
-------------------------------------------------------------
Eq. (11) writes the switching signal as ``Θ[sin(2π f_i t + α k_i) − s_i0]`` with ``t`` the
absolute (shared) clock. While ``f_i`` is still converging, ``2π f_i(t) t`` jumps whenever
``f_i`` changes — by ``2π Δf t`` rad, large once ``t`` is large — so compressors would chatter.
tclfleet keeps a continuous phase ``θ_i`` and steers it towards the eq. (11) target
``2π f_i t + α k_i`` with a rate-limited phase-locked loop: over each control tick the phase
advances at ``2π f_i + u_i``, ``u_i = clip(κ · wrap(target − θ_i), ±ρ · 2π f_i)``. Once the
frequencies agree the targets of all agents differ by exactly ``α (k_i − k_j)``: the steady
state is the paper's desynchronised state, reached without a phase jump and without ever
running more than ``ρ`` (relative) away from the consensus frequency. ``phase_mode =
"absolute"`` reproduces the paper as written (θ_i = target, jumps included).

References
----------
.. [1] K. Singh, P. Bajaria, eq. (4)–(6), (10), (11).
.. [2] P. Bajaria, N. M. Singh, "Dynamic phase synchronisation of TCLs ...", Sustainable
   Energy, Grids and Networks 18 (2019).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

TWO_PI = 2.0 * np.pi


def wrap_angle(x: ArrayLike) -> NDArray[np.float64]:
    """Wrap an angle to ``[-π, π)`` rad."""
    return (np.asarray(x, dtype=float) + np.pi) % TWO_PI - np.pi


def heaviside(x: ArrayLike) -> NDArray[np.int8]:
    """Θ of eq. (5): 1 where ``x >= 0``, else 0."""
    return (np.asarray(x) >= 0).astype(np.int8)


def duty_bias(d: ArrayLike) -> NDArray[np.float64]:
    """Bias ``s_i0 = sin((π − T_ON,i) / 2)`` with ``T_ON,i = 2π d_i``, eq. (6)/(11).

    ``sin θ ≥ s_i0`` holds on an arc of width exactly ``2π d_i`` centred on ``π/2``, so the
    ON fraction of the switching signal is exactly the duty cycle ``d_i``.

    Parameters
    ----------
    d : array_like
        Duty cycle, in [0, 1].

    Returns
    -------
    numpy.ndarray
        ``s_i0 = cos(π d_i)``, dimensionless.
    """
    return np.sin((np.pi - TWO_PI * np.asarray(d, dtype=float)) / 2.0)


def phase_switch(theta: ArrayLike, s0: ArrayLike) -> NDArray[np.int8]:
    """Switching signal ``s = Θ[sin θ − s0]``, eq. (6) and (11).

    Parameters
    ----------
    theta : array_like
        Phase, rad (``2π f t + α k`` in eq. (11), ``φ`` in eq. (6)).
    s0 : array_like
        Bias from :func:`duty_bias`.
    """
    return heaviside(np.sin(theta) - s0)


def hysteresis_switch(T: ArrayLike, s_prev: ArrayLike, Tmin: ArrayLike, Tmax: ArrayLike) -> NDArray[np.int8]:
    """Thermostat of eq. (1): ON above ``Tmax``, OFF below ``Tmin``, else hold.

    Parameters
    ----------
    T : array_like
        Temperature, °C.
    s_prev : array_like
        Previous switch state (0/1).
    Tmin, Tmax : array_like
        Deadband limits, °C.
    """
    T = np.asarray(T, dtype=float)
    s = np.where(T > Tmax, 1, np.where(T < Tmin, 0, s_prev))
    return s.astype(np.int8)


def kuramoto_rate(phi: ArrayLike, omega: ArrayLike, K: float, alpha: float) -> NDArray[np.float64]:
    """Phase velocity of the Boolean phase oscillator, eq. (4), on the complete graph.

    ``dφ_i/dt = ω_i + K Σ_{j≠i} |Θ[sin φ_j] − Θ[sin(φ_i + α)]|`` with a uniform separation
    ``α_ij = α``. The sum only depends on how many oscillators are in their upper half-cycle,
    so it is evaluated in O(N) instead of O(N²).

    Parameters
    ----------
    phi : array_like
        Phases, rad.
    omega : array_like
        Natural angular rates ω_i, rad/s (the paper quotes them in "Hz"; see the Remark).
    K : float
        Coupling strength, rad/s.
    alpha : float
        Phase separation α, rad.
    """
    phi = np.asarray(phi, dtype=float)
    up = heaviside(np.sin(phi))
    shifted = heaviside(np.sin(phi + alpha))
    n_up = int(up.sum())
    n = phi.size
    # Σ_j |up_j − shifted_i| over all j, minus the j = i term
    mismatches = np.where(shifted == 1, n - n_up, n_up) - np.abs(up - shifted)
    return np.asarray(omega, dtype=float) + K * mismatches


def slot_phase(f: ArrayLike, t: float, k: ArrayLike, alpha: float) -> NDArray[np.float64]:
    """Eq. (11) phase target ``2π f_i t + α k_i`` on the shared clock, rad.

    Parameters
    ----------
    f : array_like
        Switching frequency, Hz.
    t : float
        Fleet clock, s since the fleet epoch.
    k : array_like
        Phase slot of each TCL (integer).
    alpha : float
        Phase separation, rad.
    """
    return TWO_PI * np.asarray(f, dtype=float) * t + alpha * np.asarray(k, dtype=float)


def locked_phase_rate(theta: ArrayLike, f: ArrayLike, t: float, k: ArrayLike, alpha: float,
                      gain: float, max_dev: float, clock: ArrayLike | None = None) -> NDArray[np.float64]:
    """Phase rate that steers ``θ`` onto the eq. (11) slot without a phase jump, rad/s.

    ``ω_i = 2π f_i + clip(κ · wrap(2π f_i t + α k_i − θ_i), −ρ 2π f_i, +ρ 2π f_i)``; with an
    integrated phase ``clock`` (rad, :func:`edge_agent.law.tick` keeps it) ``clock_i`` replaces
    ``2π f_i t``.

    Parameters
    ----------
    theta : array_like
        Current phase, rad.
    f : array_like
        Consensus switching frequency, Hz (eq. (10)).
    t : float
        Fleet clock at the start of the tick, s.
    k, alpha
        Slot and phase separation, see :func:`slot_phase`.
    gain : float
        Loop gain κ, 1/s; the tick ``h`` must satisfy ``κ h ≤ 1`` for a monotone lock.
    max_dev : float
        ρ, the largest relative deviation of the phase rate from ``2π f``.
    """
    base = TWO_PI * np.asarray(f, dtype=float)
    target = slot_phase(f, t, k, alpha) if clock is None else clock + alpha * np.asarray(k, dtype=float)
    err = wrap_angle(target - theta)
    return base + np.clip(gain * err, -max_dev * base, max_dev * base)


def order_parameter(theta: ArrayLike) -> float:
    """Kuramoto order parameter ``r = |mean exp(i θ)|`` (1: synchronised, 0: spread evenly)."""
    return float(np.abs(np.mean(np.exp(1j * np.asarray(theta, dtype=float)))))
