"""Regulation: a desynchronised fleet follows a grid signal in **mean** power — pure functions.

α (eq. (11)) only reshapes the ripple; the mean of a fleet is ``Σ P_i d_i`` whatever α is. To
follow a regulation signal ``r(t) ∈ [−1, 1]`` (PJM RegD) around its baseline, every TCL widens or
narrows its ON arc: the duty channel ``d_i' = clip(d_i + Δd_i, d_min, d_max)`` enters eq. (11)
through ``s_i0 = cos(π d_i')``. With the phases spread evenly (α = 2π/N, equal frequencies) the
fraction of TCLs ON changes at once, ``P_agg ≈ Σ P_i (d_i + Δd_i)``, with no synchronisation and no
rebound.

The pieces, each a small function over numpy arrays (one TCL or N):

* :func:`base_orbit` — the periodic temperature orbit of eq. (1) when the switch runs duty ``d`` at
  frequency ``f`` (closed form); its extremes are where comfort binds.
* :func:`orbit_deviation` — the **state of charge**: how far the temperature is from that orbit at
  the same point of the cycle (°C; > 0 warmer, i.e. less energy stored in the cold room).
* :func:`duty_limits` — the duties the compressor protection allows (every ON and OFF run at
  least ``min_on`` / ``min_off`` long at frequency ``f``).
* :func:`flexibility` — how much duty a TCL can add (up) or shed (down) *now* and hold for
  ``hold`` seconds without its orbit leaving the comfort envelope, from its state of charge. At
  the envelope the bound becomes the static one that holds the orbit there, so a TCL that keeps
  obeying it never leaves deadband + margin (the comfort guard stays the last resort).
* :func:`signed_fill_level` — the common duty offset λ that meets a signed request from every
  TCL's interval of offsets (water filling; the lock-out's clip included), exactly or from
  fleet sums on a grid (:func:`signed_fill_level_grid`, what the agents gossip).
* :func:`allocate` — the fleet's request ``r · capacity`` shared in proportion to each TCL's
  flexibility in the requested direction; only fleet *totals* are needed (from consensus).
* :func:`arc_offset_step` — where the ON arc moves when its width changes (see below).

Which edge moves (a choice tclfleet makes; ``arc_edges``)
---------------------------------------------------------
Widening an arc "around its centre" moves both edges; the TCLs just past the trailing edge
switched OFF seconds ago and would have to come straight back ON — exactly what a compressor's
minimum OFF time forbids. ``arc_edges = "retreat"`` (the default) moves only the edge that can
move safely: a wider arc starts earlier (the TCLs it captures have been OFF a whole OFF time), a
narrower arc ends earlier (those it releases have been ON a whole ON time). Both edges only ever
move backwards in phase, so the arc's centre drifts back by ``π |Δd'|`` on every change —
identically for every TCL that gets the same Δd, so the even spread of the fleet is kept.
``"centred"`` widens around the centre as the plain reading of eq. (11) (counted lock-outs).

References
----------
.. [1] K. Singh, P. Bajaria, "Thermostatic control for demand response using distributed
   averaging and deep neural networks", eq. (1), (2), (11).
.. [2] D. S. Callaway, "Tapping the energy storage potential in electric loads to deliver load
   following and regulation", Energy Conversion and Management 50 (2009).
.. [3] PJM Manual 12: Balancing Operations, section 4.5 (regulation signals RegA/RegD).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tclbase.schema.law import ARC_EDGES  # noqa: F401 - the duty channel's arc policies, declared with [law]

from .thermal import time_constant

LOCKOUT_SLACK = 1.1   # duty limits keep every run 10 % longer than the lock-out asks


def base_orbit(d: ArrayLike, f: ArrayLike, P: ArrayLike, R: ArrayLike, C: ArrayLike,
               Ta: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Extremes of the periodic orbit of eq. (1) under a switch of duty ``d`` at frequency ``f``.

    The switch is ON for ``d/f`` s (relaxing towards ``E = Ta − P R``) then OFF for
    ``(1 − d)/f`` s (towards ``Ta``). With ``a = exp(−d/(f τ))`` and ``b = exp(−(1 − d)/(f τ))``
    the fixed point of one cycle is

    ``T_hi = (Ta (1 − b) + E b (1 − a)) / (1 − a b)``,  ``T_lo = E + (T_hi − E) a``.

    Parameters
    ----------
    d : array_like
        Duty cycle, in (0, 1).
    f : array_like
        Switching frequency, Hz.
    P, R, C, Ta : array_like
        kW, °C/kW, kWh/°C, °C (as in eq. (1)).

    Returns
    -------
    T_hi, T_lo : numpy.ndarray
        Temperature when the switch turns ON (the warmest point) and OFF (the coldest), °C.
    """
    tau = time_constant(R, C)
    d = np.asarray(d, dtype=float)
    f = np.asarray(f, dtype=float)
    Ta = np.asarray(Ta, dtype=float)
    E = Ta - np.asarray(P, dtype=float) * np.asarray(R, dtype=float)
    a = np.exp(-d / (f * tau))
    b = np.exp(-(1.0 - d) / (f * tau))
    T_hi = (Ta * (1.0 - b) + E * b * (1.0 - a)) / (1.0 - a * b)
    return T_hi, E + (T_hi - E) * a


def orbit_deviation(T: ArrayLike, s: ArrayLike, since: ArrayLike, T_hi: ArrayLike, T_lo: ArrayLike,
                    P: ArrayLike, R: ArrayLike, C: ArrayLike, Ta: ArrayLike) -> NDArray[np.float64]:
    """State of charge: temperature minus the base orbit's at the same time since the last switch.

    On the base orbit a TCL that switched ON ``since`` seconds ago is at
    ``E + (T_hi − E) e^{−since/τ}``; one that switched OFF at ``Ta + (T_lo − Ta) e^{−since/τ}``.
    The difference is 0 on the orbit, whatever the point of the cycle, so it carries no cycle
    ripple; a sustained extra duty Δd moves it towards ``−P R Δd``.

    Parameters
    ----------
    T : array_like
        Temperature, °C.
    s : array_like
        Switch state (0/1).
    since : array_like
        Time the switch has held its state, s.
    T_hi, T_lo : array_like
        Base orbit extremes from :func:`base_orbit`, °C.
    P, R, C, Ta : array_like
        As in eq. (1).

    Returns
    -------
    numpy.ndarray
        Deviation, °C (> 0: warmer than the orbit).
    """
    tau = time_constant(R, C)
    Ta = np.asarray(Ta, dtype=float)
    E = Ta - np.asarray(P, dtype=float) * np.asarray(R, dtype=float)
    g = np.exp(-np.asarray(since, dtype=float) / tau)
    on = np.asarray(s) == 1
    ref = np.where(on, E + (np.asarray(T_hi) - E) * g, Ta + (np.asarray(T_lo) - Ta) * g)
    return np.asarray(T, dtype=float) - ref


def duty_limits(f: ArrayLike, min_on: float, min_off: float,
                slack: float = LOCKOUT_SLACK) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Duties whose ON and OFF runs at frequency ``f`` respect the compressor lock-out.

    ``d_min = slack · f · min_on``, ``d_max = 1 − slack · f · min_off`` (dimensionless).
    """
    f = np.asarray(f, dtype=float)
    return slack * f * float(min_on), 1.0 - slack * f * float(min_off)


def flexibility(d: ArrayLike, x: ArrayLike, T_hi: ArrayLike, T_lo: ArrayLike, P: ArrayLike, R: ArrayLike,
                tau: ArrayLike, ceiling: ArrayLike, floor: ArrayLike, hold: float, d_min: ArrayLike,
                d_max: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Extra duty a TCL can take (up) or shed (down) now and hold for ``hold`` s within comfort.

    First order: held at Δd, the deviation moves ``x → −P R Δd`` with time constant τ, so after
    ``hold`` seconds it is ``−P R Δd (1 − e) + x e`` with ``e = exp(−hold/τ)``. Keeping the
    orbit's coldest point ``T_lo + x`` above ``floor`` and its warmest ``T_hi + x`` below
    ``ceiling``:

    ``up = (T_lo − floor + x e) / (P R (1 − e))``,  ``down = (ceiling − T_hi − x e) / (P R (1 − e))``,

    both ≥ 0 and clipped to ``d_max − d`` and ``d − d_min``. On the envelope the bound is the
    duty that holds the orbit there, so obeying it never leaves the envelope.

    The offsets a TCL can run are the interval ``[−down, up]``, which always holds the offset the
    lock-out imposes at Δd = 0: ``clip(d, d_min, d_max) − d``. A TCL whose own duty lies above
    ``d_max`` (a hot afternoon under a fast consensus cycle) has ``up < 0``: it draws less than its
    baseline even unregulated, and the fleet's regulation must make that up elsewhere
    (:func:`signed_fill_level`); below ``d_min``, ``down < 0``.

    Parameters
    ----------
    d : array_like
        Own duty cycle (the baseline), dimensionless.
    x : array_like
        State of charge from :func:`orbit_deviation`, °C.
    T_hi, T_lo : array_like
        Base orbit extremes, °C.
    P, R, tau : array_like
        kW, °C/kW, s.
    ceiling, floor : array_like
        Comfort envelope, °C (deadband ± usable margin).
    hold : float
        Holding time the flexibility is promised for, s (``inf``: indefinitely).
    d_min, d_max : array_like
        Duty limits from :func:`duty_limits`.

    Returns
    -------
    up, down : numpy.ndarray
        Duty that can be added / shed relative to ``d`` (negative where the lock-out's clip
        already shifts the TCL the other way); ``−down ≤ up``.
    """
    e = np.exp(-float(hold) / np.asarray(tau, dtype=float)) if np.isfinite(hold) else 0.0
    x = np.asarray(x, dtype=float)
    PR = np.asarray(P, dtype=float) * np.asarray(R, dtype=float) * (1.0 - e)
    d = np.asarray(d, dtype=float)
    up = np.clip((np.asarray(T_lo) - floor + x * e) / PR, 0.0, None)
    down = np.clip((ceiling - np.asarray(T_hi) - x * e) / PR, 0.0, None)
    d_min, d_max = np.asarray(d_min, dtype=float), np.asarray(d_max, dtype=float)
    # the duty the lock-out lets the TCL run at Δd = 0 (set_duty clips to it): a TCL whose own d lies
    # outside [d_min, d_max] is already shifted by the clip, and its interval of offsets keeps that
    # shift (up < 0 above d_max, down < 0 below d_min) so the fleet totals count it
    held = np.minimum(np.maximum(d, d_min), d_max)
    hi = np.maximum(np.minimum(d_max, d + up), held)
    lo = np.minimum(np.maximum(d_min, d - down), held)
    return hi - d, d - lo


def allocate(request_kW: float, total_up_kW: float, total_down_kW: float, up: ArrayLike,
             down: ArrayLike) -> tuple[NDArray[np.float64], float]:
    """Each TCL's share of a fleet request, in proportion to its flexibility — no dispatcher.

    ``ρ = min(1, |request| / F)`` with ``F`` the fleet's total flexibility in the requested
    direction (kW); TCL i adds ``ρ · up_i`` (request > 0) or sheds ``ρ · down_i`` duty. Every
    agent computes the same ρ from the same totals (consensus), so the shares add up to the
    request, or to all the fleet has.

    Parameters
    ----------
    request_kW : float
        ``r · capacity``, kW (> 0: draw more).
    total_up_kW, total_down_kW : float
        ``Σ P_i up_i`` and ``Σ P_i down_i``, kW.
    up, down : array_like
        This TCL's (or each TCL's) flexibility in duty, from :func:`flexibility`.

    Returns
    -------
    dd : numpy.ndarray
        Duty offset Δd_i.
    rho : float
        The share of its flexibility every TCL gives (1: the request exceeds the fleet's).
    """
    if request_kW >= 0:
        rho = min(1.0, request_kW / total_up_kW) if total_up_kW > 0 else (0.0 if request_kW == 0 else 1.0)
        return rho * np.asarray(up, dtype=float), rho
    rho = min(1.0, -request_kW / total_down_kW) if total_down_kW > 0 else 1.0
    return -rho * np.asarray(down, dtype=float), rho


def signed_fill_level(request: float, P: ArrayLike, lo: ArrayLike, hi: ArrayLike) -> float:
    """The common level λ with ``Σ P_i clip(λ, lo_i, hi_i) = request`` (water filling both ways).

    ``[lo_i, hi_i] = [−down_i, up_i]`` from :func:`flexibility`: the request is signed (kW relative
    to the baseline Σ P d) and so is λ. The fleet's sum ``S(λ)`` is piecewise linear and
    non-decreasing, with ``S(0) = Σ P clip(0, lo, hi)`` the shift the lock-out's clip already
    makes; a request beyond ``S``'s range gets its end (``min lo`` or ``max hi``: saturated). With
    every ``lo_i ≤ 0 ≤ hi_i`` it is plain water filling on the requested side,
    ``Σ P_i min(λ, up_i) = request``.

    Every TCL then takes the *same* Δd = λ unless its own interval caps it: identical arcs keep
    the fleet's evenly spread arc edges evenly spread (:mod:`tclfleet.sim.population`
    ``balanced_slots``), where shares proportional to flexibility would scatter them.

    Parameters
    ----------
    request : float
        kW (> 0: draw more than the baseline).
    P, lo, hi : array_like
        Power (kW) and the interval of duty offsets each TCL can run, ``lo ≤ hi``.
    """
    P, lo, hi = (np.asarray(v, dtype=float).ravel() for v in (P, lo, hi))
    if P.size == 0:
        return 0.0
    # breakpoints: S's slope rises by P_i at lo_i and falls by P_i at hi_i
    x = np.concatenate((lo, hi))
    order = np.argsort(x, kind="stable")
    x = x[order]
    slope = np.cumsum(np.concatenate((P, -P))[order])
    S = float(P @ lo) + np.concatenate(([0.0], np.cumsum(slope[:-1] * np.diff(x))))
    if request <= S[0]:
        return float(x[0])
    if request >= S[-1]:
        return float(x[-1])
    k = int(np.searchsorted(S, request, side="right")) - 1
    return float(x[k] + (request - S[k]) / slope[k])


def signed_fill_level_grid(request: float, levels: ArrayLike, sums: ArrayLike) -> float:
    """λ from the fleet sums ``S(λ_g) = Σ P_i clip(λ_g, −down_i, up_i)`` gossiped at signed grid
    levels ``λ_g`` (increasing, both signs): linear interpolation, the grid's ends when the
    request lies beyond them. ``S`` is non-decreasing and piecewise linear, so interpolating
    between grid points lands within one grid step of the exact :func:`signed_fill_level`. The
    gossiped sums are running means with one denominator, so they keep each agent's monotone
    ``S``; rounding is made monotone before interpolating."""
    # plain lists (this runs once per agent and tick): S made monotone, then a linear search
    sv, top = [], -np.inf
    for x in (np.ravel(sums).tolist() if isinstance(sums, np.ndarray) else sums):
        top = max(top, float(x))
        sv.append(top)
    lv = np.ravel(levels).tolist() if isinstance(levels, np.ndarray) else list(levels)
    if request <= sv[0]:
        return float(lv[0])
    if request >= sv[-1]:
        return float(lv[-1])
    k = next(i for i in range(1, len(sv)) if sv[i] > request)   # sv[k-1] <= request < sv[k]
    return float(lv[k - 1] + (request - sv[k - 1]) * (lv[k] - lv[k - 1]) / (sv[k] - sv[k - 1]))


def arc_offset_step(offset: ArrayLike, d_old: ArrayLike, d_new: ArrayLike, edges: str = "retreat") -> NDArray[np.float64]:
    """New ON-arc centre offset (rad, in [0, 2π)) after the duty changes from ``d_old`` to ``d_new``.

    ``"retreat"``: the centre moves back by ``π |d_new − d_old|`` (a wider arc starts earlier, a
    narrower one ends earlier; see the module docstring). ``"centred"``: unchanged (both edges
    move by half the change: when the weather drifts every TCL's own duty, the ON count's ripple
    grows half as fast as when one edge takes it all).
    """
    offset = np.asarray(offset, dtype=float)
    if edges == "centred":
        return offset
    c = offset - np.pi * np.abs(np.asarray(d_new, dtype=float) - np.asarray(d_old, dtype=float))
    return np.where(c < 0.0, c + 2.0 * np.pi, c)
