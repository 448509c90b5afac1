"""A law that follows the weather: each TCL's natural cycle at the ambient it sees now.

With a constant ambient a TCL's natural duty ``d`` and frequency ``f`` (eq. (1)) are fixed. When
the ambient ``Ta(t)`` moves (:mod:`tclbase.weather`), the law tracks them from the TCL's own
thermal model: at every control tick :func:`set_ambient` sets ``Ta`` and re-derives ``(f, d)`` by
:func:`edge_agent.law.thermal.natural_cycle` — the duty the DA law's ON arc holds (eq. (11)), the
frequency consensus averages (eq. (10)) and the flexibility regulation offers all follow.

Saturation. A TCL cycles only while ``Tmax < Ta < Tmin + P R``; near either end its duty tends to 0
or 1 and its natural period to infinity. The law's model therefore uses the ambient clipped to
the range where the natural duty stays within ``[D_LO, D_HI]`` (:func:`cycling_range`); the room
itself sees the true ambient. A unit beyond that range is *saturated*: the law asks for the clipped
duty, the room drifts towards the deadband edge and the comfort guard takes over (counted as
guard overrides) — as a real air conditioner that cannot keep up. :func:`saturated` says which.

Consensus follows the moving mean by *dynamic average consensus*: each node adds the change of
its own natural frequency to its consensus state (``f_i += Δf_nat,i``), which keeps
``Σ f_i = Σ f_nat,i(t)`` invariant under eq. (10)'s symmetric exchange, so the fleet agrees on the
current mean (Zhu & Martínez 2010). The networked agent injects the same change into its running
sums (:meth:`edge_agent.gossip.RatioConsensus.set_value`).

References
----------
.. [1] K. Singh, P. Bajaria, "Thermostatic control for demand response using distributed
   averaging and deep neural networks", eq. (1), (10), (11).
.. [2] M. Zhu, S. Martínez, "Discrete-time dynamic average consensus", Automatica 46(2) (2010).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .state import TCLParams
from .switching import TWO_PI, duty_bias
from .thermal import deadband, equilibrium_temperature, natural_cycle

D_LO, D_HI = 0.05, 0.95      # the natural duties the law's model is held within (module docstring)


def natural_duty(R: ArrayLike, C: ArrayLike, P: ArrayLike, Ta: ArrayLike, Ts: ArrayLike,
                 delta: ArrayLike) -> NDArray[np.float64]:
    """Natural duty of eq. (1) at ambient ``Ta`` (°C); 0 below ``Tmax``, 1 above ``Tmin + P R``."""
    R, C, P, Ta, Ts, delta = (np.array(a, dtype=float) for a in np.broadcast_arrays(R, C, P, Ta, Ts, delta))
    Tmin, Tmax = deadband(Ts, delta)
    ok = (Ta > Tmax) & (Ta - P * R < Tmin)
    d = np.where(Ta <= Tmax, 0.0, 1.0)
    if ok.any():
        d[ok] = natural_cycle(R[ok], C[ok], P[ok], Ta[ok], Ts[ok], delta[ok])[1]
    return d


def cycling_range(R: ArrayLike, C: ArrayLike, P: ArrayLike, Ts: ArrayLike, delta: ArrayLike,
                  d_lo: float = D_LO, d_hi: float = D_HI, iters: int = 60) -> tuple[NDArray, NDArray]:
    """The ambients (°C) at which each TCL's natural duty is ``d_lo`` and ``d_hi``.

    The natural duty rises monotonically with the ambient (the OFF run shortens, the ON run
    lengthens), from 0 at ``Tmax`` to 1 at ``Tmin + P R``; both ends are found by bisection
    (``iters`` halvings of that interval: 60 reach the last bit)."""
    R, C, P, Ts, delta = (np.array(a, dtype=float) for a in np.broadcast_arrays(R, C, P, Ts, delta))
    Tmin, Tmax = deadband(Ts, delta)
    PR = P * R
    out = []
    for target in (d_lo, d_hi):
        lo, hi = Tmax.copy(), Tmin + PR
        for _ in range(iters):
            mid = 0.5 * (lo + hi)
            up = natural_duty(R, C, P, mid, Ts, delta) < target
            lo, hi = np.where(up, mid, lo), np.where(up, hi, mid)
        out.append(0.5 * (lo + hi))
    return out[0], out[1]


def ambient_cycle(R: ArrayLike, C: ArrayLike, P: ArrayLike, Ta: ArrayLike, Ts: ArrayLike, delta: ArrayLike,
                  Ta_lo: ArrayLike, Ta_hi: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``(f, d)`` of eq. (1) at the ambient clipped into ``[Ta_lo, Ta_hi]`` (Hz, dimensionless)."""
    return natural_cycle(R, C, P, np.clip(np.asarray(Ta, dtype=float), Ta_lo, Ta_hi), Ts, delta)


def saturated(Ta: ArrayLike, Ta_lo: ArrayLike, Ta_hi: ArrayLike) -> NDArray[np.bool_]:
    """TCLs whose ambient lies outside their cycling range (they cannot hold their natural cycle)."""
    Ta = np.asarray(Ta, dtype=float)
    return (Ta < np.asarray(Ta_lo)) | (Ta > np.asarray(Ta_hi))


def set_ambient(p: TCLParams, Ta: ArrayLike, Ta_lo: ArrayLike, Ta_hi: ArrayLike) -> NDArray[np.float64]:
    """Move the TCLs ``p`` to ambient ``Ta`` (°C): ``Ta``, the ON equilibrium, ``(f, d)`` from
    :func:`ambient_cycle` and the duty's bias and arc (as :class:`TCLParams` derives them).

    Returns the change of each natural frequency (Hz), for the dynamic consensus (module docstring).
    The arrays are rebound, not written in place: a caller holding the old ones keeps them."""
    f, d = ambient_cycle(p.R, p.C, p.P, Ta, p.Ts, p.delta, Ta_lo, Ta_hi)
    df = f - p.f_nat
    p.Ta = np.ascontiguousarray(np.broadcast_to(np.asarray(Ta, dtype=float), p.P.shape), dtype=float)
    p.Teq_on = equilibrium_temperature(1, p.Ta, p.P, p.R)
    p.d, p.f_nat = d, f
    p.s0 = duty_bias(d)
    p.arc = TWO_PI * d
    return df


__all__ = ["D_LO", "D_HI", "ambient_cycle", "cycling_range", "natural_duty", "saturated", "set_ambient"]
