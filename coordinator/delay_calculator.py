"""Delay calculator: phase separation α ↦ normalised power P_norm, and its inverse (Section V-B).

In the steady state of eq. (11) all TCLs run at the consensus frequency, so the fleet is a
function of one common phase θ: TCL ``i`` is ON exactly while

    sin(θ + α k_i) ≥ s_i0 = cos(π d_i)   ⇔   θ ∈ [π/2 − α k_i − π d_i,  π/2 − α k_i + π d_i]  (mod 2π),

an arc of width ``2π d_i``. ``P_agg(θ) = Σ_i P_i s_i(θ)`` is therefore piecewise constant with
at most ``2N`` steps per cycle, and its RMS over one cycle is computed **exactly** here by
sorting the arc end points (O(N log N) per α, vectorised over many α at once) — no sampling
error, unlike :func:`tclfleet.metrics.steady_state_aggregate` on a phase grid (which the tests
use as an independent cross-check). Then

    P_norm(α) = (P_rms(0) − P_rms(α)) / P_rms(0) × 100                                   (Section V-B)

Structure (measured, see :func:`structure_report` and ``tests/coordinator_offline/test_delay_calculator.py``)
--------------------------------------------------------------------------------------------
* The mean ``Σ P_i d_i`` does not depend on α; only the ripple does. ``P_rms(0) = sqrt(Σ_ij P_i P_j
  min(d_i, d_j))`` (all arcs concentric) and ``P_rms ≥ Σ P d`` always, so
  ``P_norm ≤ 1 − Σ P d / P_rms(0)``; for a homogeneous fleet that bound is ``(1 − √d) × 100``
  (29.3 % at d = 0.5), reached at α = 2π/N (evenly spread slots).
* For large N, P_norm is a function of ``x = α N / 2π`` and the duty distribution only, not of
  N: the slots fill an arc of ``2π x`` and ``P_agg(θ)`` is the circular convolution of that
  window with the ON arc (:func:`homogeneous_limit`). For a homogeneous fleet the convolution is
  a trapezoid and the mean square is closed-form (:func:`homogeneous_closed_form`):

      x ≤ min(d, 1 − d):   P_rms² / (N P)² = d − x/3          →  P_norm = (1 − √(1 − x/(3d))) × 100
      d ≤ x ≤ 1 − d:       P_rms² / (N P)² = d² (x − d/3)/x²  →  P_norm = (1 − √(d (x − d/3)) / x) × 100

  so near α = 0 P_norm grows linearly, ≈ 100 x/(6d) %, i.e. with slope ``100 N/(12π d)`` %/rad
  — a fleet with small duty cycles reaches a given P_norm with a smaller α. Finite N deviates from
  the limit by O(1/N) (≤ 0.4 percentage points at N = 10, d = 0.5).
* On [0, 2π/N] the map is increasing up to discreteness ripples of order 1/N; beyond 2π/N it is
  *not* monotone (it is 2π-periodic in α k, and every α = 2π m/N with gcd(m, N) = 1 spreads the
  slots evenly again). The inverse therefore works on [0, 2π/N] only, taking the **smallest** α
  that reaches the target.

References
----------
.. [1] K. Singh, P. Bajaria, eq. (11) and P_norm (Section V-B); Bajaria & Singh (2019) for the
   delay calculator.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

TWO_PI = 2.0 * math.pi


class Unreachable(ValueError):
    """The requested P_norm lies outside what α ∈ [0, 2π/N] can reach; ``lo``/``hi`` give the range."""

    def __init__(self, target: float, lo: float, hi: float) -> None:
        self.target, self.lo, self.hi = target, lo, hi
        super().__init__(f"P_norm = {target:.4g} % is outside the reachable range [{lo:.4g}, {hi:.4g}] % "
                         f"(α ∈ [0, 2π/N]); α only reshapes the ripple, it cannot change the mean Σ P d")


def arc_levels(P: ArrayLike, d: ArrayLike, k: ArrayLike, alpha: ArrayLike
               ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Exact piecewise-constant steady-state aggregate of eq. (11) over one cycle of θ.

    Parameters
    ----------
    P : array_like, shape (N,)
        Rated power of each TCL, kW.
    d : array_like, shape (N,)
        Duty cycle of each TCL, in (0, 1).
    k : array_like, shape (N,)
        Phase slot of each TCL (integers; any real offsets work).
    alpha : array_like, shape (A,) or scalar
        Phase separation α, rad.

    Returns
    -------
    widths : ndarray, shape (A, 2N)
        Length of each constant segment, rad (segments cover [0, 2π) from θ = 0).
    levels : ndarray, shape (A, 2N)
        Aggregate power on each segment, kW.
    """
    P = np.asarray(P, dtype=float).ravel()
    d = np.asarray(d, dtype=float).ravel()
    k = np.asarray(k, dtype=float).ravel()
    a = np.atleast_1d(np.asarray(alpha, dtype=float))
    if not (P.size == d.size == k.size) or P.size == 0:
        raise ValueError(f"P, d and k must have the same non-zero length (got {P.size}, {d.size}, {k.size})")
    if np.any((d <= 0) | (d >= 1)) or not np.all(np.isfinite(d)):
        raise ValueError("duty cycles must lie in (0, 1)")
    if np.any(P < 0) or not np.all(np.isfinite(P)):
        raise ValueError("powers must be finite and >= 0 kW")
    if not np.all(np.isfinite(a)):
        raise ValueError("alpha must be finite")
    w = TWO_PI * d                                              # arc width, rad
    start = np.mod(0.5 * np.pi - np.pi * d[None, :] - a[:, None] * k[None, :], TWO_PI)   # (A, N)
    end = start + w[None, :]
    wrapped = end >= TWO_PI                                     # arc covers θ = 0
    level0 = wrapped.astype(float) @ P                          # (A,)
    end = np.where(wrapped, end - TWO_PI, end)
    pos = np.concatenate([start, end], axis=1)                  # (A, 2N)
    jump = np.concatenate([np.broadcast_to(P, start.shape), np.broadcast_to(-P, start.shape)], axis=1)
    order = np.argsort(pos, axis=1, kind="stable")
    pos = np.take_along_axis(pos, order, axis=1)
    jump = np.take_along_axis(jump, order, axis=1)
    levels = level0[:, None] + np.cumsum(jump, axis=1)          # level after each event
    nxt = np.concatenate([pos[:, 1:], np.full((a.size, 1), TWO_PI)], axis=1)
    widths = nxt - pos
    # the segment [0, first event) carries level0; fold it into the last segment (same level, cyclic)
    widths[:, -1] += pos[:, 0]
    return widths, levels


def rms_power(P: ArrayLike, d: ArrayLike, k: ArrayLike, alpha: ArrayLike, chunk: int = 1 << 22
              ) -> NDArray[np.float64]:
    """Steady-state RMS aggregate power ``P_rms(α)`` of eq. (11) over one cycle, kW (exact).

    Vectorised over ``alpha``; memory is bounded by processing ``chunk / N`` α values at a time.
    """
    a = np.atleast_1d(np.asarray(alpha, dtype=float))
    n = max(np.asarray(P).size, 1)
    step = max(1, chunk // (2 * n))
    out = np.empty(a.size)
    for i in range(0, a.size, step):
        w, lv = arc_levels(P, d, k, a[i:i + step])
        out[i:i + step] = np.sqrt(np.sum(w * lv * lv, axis=1) / TWO_PI)
    return out


def peak_power(P: ArrayLike, d: ArrayLike, k: ArrayLike, alpha: ArrayLike) -> tuple[NDArray, NDArray]:
    """Steady-state (min, max) of ``P_agg`` over one cycle, kW (exact, ignoring segments < 1e-9 rad)."""
    w, lv = arc_levels(P, d, k, alpha)
    lv = np.where(w > 1e-9, lv, np.nan)  # drop measure-zero glitches where two arc ends coincide
    return np.nanmin(lv, axis=1), np.nanmax(lv, axis=1)


def p_norm(P: ArrayLike, d: ArrayLike, k: ArrayLike, alpha: ArrayLike) -> NDArray[np.float64]:
    """``P_norm(α) = (P_rms(0) − P_rms(α)) / P_rms(0) × 100`` %, Section V-B (exact)."""
    a = np.atleast_1d(np.asarray(alpha, dtype=float))
    r = rms_power(P, d, k, np.concatenate([[0.0], a]))
    return (r[0] - r[1:]) / r[0] * 100.0


@dataclass
class DelayCalculator:
    """α ↔ P_norm for one fleet (its powers, duty cycles and slots).

    Parameters
    ----------
    P : array_like
        Rated power per TCL, kW.
    d : array_like
        Duty cycle per TCL, in (0, 1).
    k : array_like, optional
        Slot per TCL (default ``0..N−1``); the coordinator's slot assignment.
    grid : int
        Number of cells of [0, 2π/N] scanned to bracket the inverse.
    """

    P: NDArray[np.float64]
    d: NDArray[np.float64]
    k: NDArray[np.float64] | None = None
    grid: int = 256

    def __post_init__(self) -> None:
        self.P = np.asarray(self.P, dtype=float).ravel()
        self.d = np.asarray(self.d, dtype=float).ravel()
        self.k = np.arange(self.P.size, dtype=float) if self.k is None else np.asarray(self.k, dtype=float).ravel()
        arc_levels(self.P, self.d, self.k, 0.0)  # validates
        self.rms0 = float(rms_power(self.P, self.d, self.k, 0.0)[0])
        self._alphas = np.linspace(0.0, self.alpha_max, self.grid + 1)
        self._pn = self.p_norm(self._alphas)

    @classmethod
    def from_slots(cls, slots: Mapping[str, int], P: Mapping[str, float], d: Mapping[str, float],
                   **kw) -> DelayCalculator:
        """Build from the coordinator's ``{agent_id: slot}`` and per-agent ``P`` (kW) and ``d``."""
        ids = sorted(slots)
        missing = [i for i in ids if i not in P or i not in d]
        if missing:
            raise ValueError(f"no P/d known for agents {missing[:5]}")
        return cls(P=np.array([P[i] for i in ids]), d=np.array([d[i] for i in ids]),
                   k=np.array([slots[i] for i in ids]), **kw)

    @property
    def n(self) -> int:
        return int(self.P.size)

    @property
    def alpha_max(self) -> float:
        """``2π/N``, rad: the separation that spreads the slots evenly (flattest aggregate)."""
        return TWO_PI / self.n

    @property
    def mean_power(self) -> float:
        """``Σ P d``, kW — the mean aggregate for every α."""
        return float(self.P @ self.d)

    def rms(self, alpha: ArrayLike) -> NDArray[np.float64]:
        """Exact steady-state RMS aggregate at ``alpha``, kW."""
        return rms_power(self.P, self.d, self.k, alpha)

    def p_norm(self, alpha: ArrayLike) -> NDArray[np.float64]:
        """P_norm(α), % (Section V-B)."""
        return (self.rms0 - self.rms(alpha)) / self.rms0 * 100.0

    def reachable(self) -> tuple[float, float]:
        """(min, max) P_norm over α ∈ [0, 2π/N], % (min is 0 at α = 0)."""
        return float(self._pn.min()), float(self._pn.max())

    def monotone(self, rtol: float = 1e-9) -> bool:
        """Whether P_norm is non-decreasing on the scan grid of [0, 2π/N]."""
        return bool(np.all(np.diff(self._pn) >= -rtol * max(1.0, abs(self._pn).max())))

    def alpha_for(self, target: float, tol: float = 1e-10, clip: bool = False) -> float:
        """Smallest α in [0, 2π/N] with ``P_norm(α) = target`` (to ``|Δα| ≤ tol`` rad).

        The scan grid brackets the first crossing; bisection then narrows it to ``tol``.

        Raises
        ------
        Unreachable
            If ``target`` lies outside :meth:`reachable` (unless ``clip``: then the α of the
            nearest reachable P_norm is returned).
        """
        target = float(target)
        if not math.isfinite(target):
            raise ValueError("target P_norm must be finite")
        lo_v, hi_v = self.reachable()
        if target <= self._pn[0]:
            if target < lo_v - 1e-9 and not clip:
                raise Unreachable(target, lo_v, hi_v)
            return 0.0
        if target > hi_v:
            if not clip:
                raise Unreachable(target, lo_v, hi_v)
            return float(self._alphas[int(np.argmax(self._pn))])
        i = int(np.argmax(self._pn >= target))       # first grid point at or above the target
        a, b = float(self._alphas[i - 1]), float(self._alphas[i])
        while b - a > tol:
            m = 0.5 * (a + b)
            fm = float(self.p_norm(m)[0]) - target
            if fm >= 0:
                b = m
            else:
                a = m
        return b

    def alpha_for_many(self, targets: ArrayLike, tol: float = 1e-10, clip: bool = False) -> NDArray[np.float64]:
        """:meth:`alpha_for` for each target (rad)."""
        return np.array([self.alpha_for(t, tol=tol, clip=clip) for t in np.atleast_1d(targets)])


def homogeneous_limit(x: ArrayLike, d: float) -> NDArray[np.float64]:
    """Large-N P_norm (%) of a homogeneous fleet at ``x = α N / 2π`` ∈ [0, 1], duty ``d``.

    The slots fill an arc of width ``X = 2π x`` uniformly; ``P_agg(θ)/(N P)`` is the circular
    convolution of that uniform window (density 1/X) with the ON arc of width ``W = 2π d``:
    a trapezoid (or, when ``X + W > 2π``, a wrapped trapezoid). Its mean square is integrated
    exactly on a fine grid here; ``P_rms(0) = N P √d``.

    Returns
    -------
    ndarray
        ``(√d − rms(x)) / √d × 100``.
    """
    x = np.atleast_1d(np.asarray(x, dtype=float))
    theta = np.linspace(0, TWO_PI, 8192, endpoint=False) + TWO_PI / 16384
    out = np.empty(x.size)
    W = TWO_PI * d
    for j, xi in enumerate(x):
        X = TWO_PI * xi
        if X <= 0:
            out[j] = 0.0
            continue
        # fraction of the window [0, X] whose shifted arc covers θ: arc of offset u covers θ iff
        # wrap(θ − (π/2 − u)) ∈ [−W/2, W/2]; integrate the indicator over u in closed form on the line
        c = np.mod(theta - 0.5 * np.pi + W / 2, TWO_PI)         # θ + u ∈ arc  ⇔  (c + u) mod 2π ∈ [0, W]
        tot = np.zeros_like(theta)
        for m in (-1, 0, 1, 2):
            lo = np.maximum(0.0, m * TWO_PI - c)
            hi = np.minimum(X, m * TWO_PI - c + W)
            tot += np.clip(hi - lo, 0.0, None)
        level = tot / X
        out[j] = (math.sqrt(d) - math.sqrt(np.mean(level * level))) / math.sqrt(d) * 100.0
    return out


def homogeneous_closed_form(x: ArrayLike, d: float) -> NDArray[np.float64]:
    """Closed-form large-N P_norm (%) of a homogeneous fleet, valid for ``x ≤ 1 − d`` (else NaN).

    ``x = α N / 2π``; the regimes are those of the module docstring (trapezoid convolution).
    """
    x = np.atleast_1d(np.asarray(x, dtype=float))
    with np.errstate(divide="ignore", invalid="ignore"):
        ms = np.where(x <= d, d - x / 3.0, d * d * (x - d / 3.0) / (x * x))
        out = (1.0 - np.sqrt(ms / d)) * 100.0
    return np.where(x <= 1.0 - d + 1e-12, out, np.nan)


def structure_report(n_values: ArrayLike = (10, 50, 100, 500, 2000), duties: ArrayLike = (0.3, 0.5, 0.7),
                     n_x: int = 21, seed: int = 0) -> dict:
    """Measured structure of P_norm: scaling with ``x = αN/2π`` and ``d``, monotonicity, maximum.

    Homogeneous fleets (P = 1 kW) and one heterogeneous fleet per N (d ∈ 0.5 ± 0.03, P ∈ [1, 2] kW,
    random slots). Returns a JSON-able dict.
    """
    rng = np.random.default_rng(seed)
    xs = np.linspace(0, 1, n_x)
    rows = []
    for d in duties:
        lim = homogeneous_limit(xs, float(d))
        for n in n_values:
            dc = DelayCalculator(np.ones(n), np.full(n, float(d)), grid=512)
            pn = dc.p_norm(xs * dc.alpha_max)
            rows.append({"kind": "homogeneous", "n": int(n), "d": float(d), "x": xs.tolist(), "p_norm": pn.tolist(),
                         "max_dev_from_limit_pct": float(np.max(np.abs(pn - lim))),
                         "p_norm_at_2pi_over_n": float(pn[-1]), "bound_1_minus_sqrt_d": (1 - math.sqrt(d)) * 100,
                         "monotone_on_grid": dc.monotone(),
                         "largest_dip_pct": float(max(0.0, -np.min(np.diff(dc._pn))))})
        rows.append({"kind": "limit", "d": float(d), "x": xs.tolist(), "p_norm": lim.tolist()})
    for n in n_values:
        dc = DelayCalculator(rng.uniform(1, 2, n), rng.uniform(0.47, 0.53, n), k=rng.permutation(n), grid=512)
        pn = dc.p_norm(xs * dc.alpha_max)
        rows.append({"kind": "heterogeneous", "n": int(n), "x": xs.tolist(), "p_norm": pn.tolist(),
                     "monotone_on_grid": dc.monotone(), "largest_dip_pct": float(max(0.0, -np.min(np.diff(dc._pn)))),
                     "p_norm_max": dc.reachable()[1],
                     "bound": (1 - dc.mean_power / dc.rms0) * 100})
    # beyond 2π/N: periodic structure
    n = 100
    dc = DelayCalculator(np.ones(n), np.full(n, 0.5))
    a = np.linspace(0, 4 * dc.alpha_max, 401)
    pn = dc.p_norm(a)
    rows.append({"kind": "beyond_2pi_over_n", "n": n, "d": 0.5, "x": (a / dc.alpha_max).tolist(), "p_norm": pn.tolist()})
    return {"rows": rows}
