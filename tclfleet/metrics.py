"""Fleet-level metrics of the paper, as pure functions of sampled aggregate power.

References
----------
.. [1] K. Singh, P. Bajaria, eq. (2), (12), P_norm and P_red (Sections V–VI).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from edge_agent.law.switching import TWO_PI, order_parameter  # noqa: F401  (re-exported)


def fluctuation_pct(p_agg: ArrayLike) -> float:
    """Steady-state fluctuation ``±%``: half the peak-to-peak over the mean, × 100."""
    p = np.asarray(p_agg, dtype=float)
    return float(0.5 * (p.max() - p.min()) / p.mean() * 100.0)


def rms(x: ArrayLike) -> float:
    """Root mean square."""
    x = np.asarray(x, dtype=float)
    return float(np.sqrt(np.mean(x * x)))


def rmse_pct(p_ref: ArrayLike, p_agg: ArrayLike, p_base: float, dt: float | None = None) -> float:
    """Eq. (12): ``sqrt((1/T) ∫ (P_ref − P_agg)² dt / P_base²) × 100`` on uniform samples."""
    e = np.asarray(p_ref, dtype=float) - np.asarray(p_agg, dtype=float)
    return float(np.sqrt(np.mean(e * e)) / p_base * 100.0)


def relative_error_pct(p_ref: ArrayLike, p_agg: ArrayLike) -> float:
    """Largest relative tracking error ``max |P_agg − P_ref| / P_ref × 100``."""
    ref = np.asarray(p_ref, dtype=float)
    return float(np.max(np.abs(np.asarray(p_agg, dtype=float) - ref) / np.abs(ref)) * 100.0)


def p_norm_pct(p_rms_agg: ArrayLike, p_rms_alpha: ArrayLike) -> NDArray[np.float64]:
    """Normalised power ``(P_rms,agg − P_rms,α) / P_rms,agg × 100`` (Section V-B).

    ``P_rms,agg`` is the RMS aggregate of the synchronised fleet (α = 0), ``P_rms,α`` the
    steady-state RMS aggregate at separation α.
    """
    a = np.asarray(p_rms_agg, dtype=float)
    return (a - np.asarray(p_rms_alpha, dtype=float)) / a * 100.0


def p_red_pct(p_random: ArrayLike, p_desync: ArrayLike) -> NDArray[np.float64]:
    """Fluctuation reduction ``(P_random − P_desync) / P_random × 100`` (Section V-C)."""
    r = np.asarray(p_random, dtype=float)
    return (r - np.asarray(p_desync, dtype=float)) / r * 100.0


def steady_state_aggregate(theta: ArrayLike, d: ArrayLike, P: ArrayLike, k: ArrayLike,
                           alpha: float, chunk: int = 1 << 22) -> NDArray[np.float64]:
    """Aggregate power of a frequency-locked fleet in the steady state of eq. (11), kW.

    With all frequencies equal the fleet is a function of one common phase ``θ``:
    ``P_agg(θ) = Σ_i P_i Θ[sin(θ + α k_i) − s_i0]``. Evaluated on the phases ``theta`` (one
    full cycle samples one period), in chunks to bound memory.
    """
    from edge_agent.law.switching import duty_bias, phase_switch

    theta = np.asarray(theta, dtype=float)
    d = np.asarray(d, dtype=float)
    P = np.asarray(P, dtype=float)
    k = np.asarray(k, dtype=float)
    s0 = duty_bias(d)
    out = np.empty(theta.size)
    step = max(1, chunk // max(d.size, 1))
    for a in range(0, theta.size, step):
        th = theta[a:a + step, None] + alpha * k[None, :]
        out[a:a + step] = phase_switch(th, s0).astype(float) @ P
    return out
