"""PJM Manual 12 regulation performance score (accuracy, delay, precision) of a resource's response.

Inputs are the regulation signal ``r`` and the response ``(P_agg − baseline) / capacity`` in the
same normalised units, sampled every ``step`` seconds (10 s). For every 5-min window of the hour
(sliding by one sample) the response is shifted by ``δ = 0 … max_shift`` and the shift maximising
``correlation(δ) + delay(δ)`` is kept, with ``delay(δ) = |δ − max_shift| / max_shift`` (the 2017
combined search). Accuracy and delay are the means over windows of the two terms at the chosen
shift; precision compares the unshifted response with the signal over the hour; the composite is
the mean of the three, and ``composite ≥ 0.75`` passes.

Rules fixed here (Manual 12 leaves them to the implementer):

* **Hour end.** A shifted response window is scored only if it lies inside the response array.
  Callers pass up to ``max_shift`` of response past the hour; with all of it every window
  searches every shift, with less the last windows search only the shifts for which data exist
  (shift 0 always exists, so every window is scored and weighs equally in the means).
* **Low variance.** If the population std of the *signal* window is below ``low_variance_std``
  (default 0.01, i.e. 1 % of capacity), correlation is replaced by
  ``clip(1 − |slope_signal − slope_response|, 0, 1)``, slopes from least-squares lines against
  time in normalised units per window (per-second slope × window seconds).
* **Degenerate windows.** A (numerically) constant response window, or a constant signal window
  with the low-variance rule disabled, has correlation 0. Correlation is otherwise the plain
  Pearson coefficient in [−1, 1] (an anti-phase response is penalised, not floored at 0).

References
----------
.. [1] PJM, "Manual 12: Balancing Operations", section 4.5 "Regulation performance score"
   (revision of 2017 introducing the combined correlation + delay shift search).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
from numpy.typing import ArrayLike, NDArray

# Below this std (normalised units) a window is treated as exactly constant: rounding in the
# window mean leaves ~1e-17 residuals that would otherwise give a random correlation.
_FLAT = 1e-12


def _as_series(x: ArrayLike, name: str) -> NDArray[np.float64]:
    a = np.asarray(x, dtype=float)
    if a.ndim != 1:
        raise ValueError(f"{name} must be 1-D, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite")
    return a


def _check_step(step: float) -> None:
    if not (np.isfinite(step) and step > 0):
        raise ValueError(f"step must be a finite number > 0, got {step}")


def _samples(value: float, step: float, name: str) -> int:
    """``value`` seconds as a positive whole number of ``step`` samples, or ValueError naming ``name``."""
    k = round(value / step) if np.isfinite(value) else 0
    if k < 1 or abs(k * step - value) > 1e-9 * max(1.0, abs(value)):
        raise ValueError(f"{name} must be a positive multiple of step ({step} s), got {value}")
    return k


def resample(t: ArrayLike, x: ArrayLike, t0: float, t1: float, step: float = 10.0) -> NDArray[np.float64]:
    """Mean of an irregular (or regular) series over consecutive intervals of ``step`` seconds.

    Parameters
    ----------
    t : array_like
        Sample times, s, non-decreasing.
    x : array_like
        Sample values (any unit), same length as ``t``.
    t0, t1 : float
        Start and end of the span, s. Interval ``k`` is ``[t0 + k·step, t0 + (k+1)·step)``; there
        are ``floor((t1 − t0) / step)`` of them (a partial interval at the end is dropped).
    step : float, default 10.0
        Interval length, s.

    Returns
    -------
    numpy.ndarray
        Mean of the samples in each interval. An interval without samples holds the last sample
        before it (sample-and-hold).

    Raises
    ------
    ValueError
        On bad input, or if an interval has no sample at or before it.
    """
    t, x = _as_series(t, "t"), _as_series(x, "x")
    if t.size != x.size or t.size == 0:
        raise ValueError(f"t and x must be non-empty and of equal length, got {t.size} and {x.size}")
    if np.any(np.diff(t) < 0):
        raise ValueError("t must be sorted (non-decreasing)")
    _check_step(step)
    n = int(np.floor((t1 - t0) / step + 1e-9))  # tolerance: (t1 - t0) / step = 359.99999... is 360
    if n < 1:
        raise ValueError(f"t1 must exceed t0 by at least one step, got t0={t0}, t1={t1}")
    idx = np.searchsorted(t, t0 + step * np.arange(n + 1), side="left")  # first sample ≥ each edge
    counts = np.diff(idx)
    # reduceat over a padded copy: every edge index ≤ len(x) is then valid; empty intervals give junk
    # (reduceat returns the element itself) that is replaced below.
    sums = np.add.reduceat(np.append(x, 0.0), idx)[:n]
    empty = counts == 0
    if np.any(empty & (idx[:-1] == 0)):
        raise ValueError("an interval has no sample at or before it (sample-and-hold undefined)")
    return np.where(empty, x[np.maximum(idx[:-1] - 1, 0)], sums / np.maximum(counts, 1))


@dataclass(frozen=True)
class PerformanceScore:
    """Score of one hour. Scores are dimensionless in [0, 1] (accuracy may dip below 0 for an
    anti-correlated response); shifts in seconds; per-window arrays have ``n_windows`` entries."""

    accuracy: float
    delay: float
    precision: float
    composite: float
    passed: bool
    n_windows: int
    n_low_variance: int
    mean_shift_s: float
    window_accuracy: NDArray[np.float64]
    window_delay: NDArray[np.float64]
    window_shift_s: NDArray[np.float64]

    def as_dict(self) -> dict[str, float | int | bool]:
        """Scalar fields as plain Python numbers (JSON-able, no arrays), e.g. for metrics.json."""
        return {
            "accuracy": float(self.accuracy), "delay": float(self.delay), "precision": float(self.precision),
            "composite": float(self.composite), "passed": bool(self.passed), "n_windows": int(self.n_windows),
            "n_low_variance": int(self.n_low_variance), "mean_shift_s": float(self.mean_shift_s),
        }


def _slopes(win: NDArray[np.float64]) -> NDArray[np.float64]:
    """Least-squares slope of each row against sample index, times the row length (change per window)."""
    w = win.shape[-1]
    j = np.arange(w) - (w - 1) / 2.0
    # per-second slope = Σ j x / (step Σ j²); × window seconds (w · step) → the step cancels
    return w * (win @ j) / max(float(j @ j), 1.0)  # w = 1: j = 0, slope 0


def performance_score(
    signal: ArrayLike, response: ArrayLike, step: float = 10.0, window: float = 300.0, max_shift: float = 300.0,
    low_variance_std: float = 0.01, pass_threshold: float = 0.75,
) -> PerformanceScore:
    """PJM Manual 12 performance score of one hour (see the module docstring for the rules).

    Parameters
    ----------
    signal : array_like
        Regulation signal over the scored hour, normalised (e.g. [−1, 1]), ``n`` samples.
    response : array_like
        Response in the same units, ``n + extra`` samples (``extra ≥ 0``); sample ``j`` is at the
        time of ``signal[j]``. Samples past ``n`` are used only by shifted windows near the hour's
        end; up to ``max_shift / step`` of them are useful.
    step : float, default 10.0
        Sample period, s.
    window : float, default 300.0
        Correlation window, s, a multiple of ``step``; windows start at every sample.
    max_shift : float, default 300.0
        Largest response delay searched, s, a positive multiple of ``step``.
    low_variance_std : float, default 0.01
        Signal-window population std (normalised units) below which the slope rule replaces
        correlation.
    pass_threshold : float, default 0.75
        Composite score needed to pass.

    Returns
    -------
    PerformanceScore
        ``precision = clip(1 − mean|response − signal| / mean|signal|, 0, 1)`` over the hour with
        the response **not** shifted (the conservative reading; ``1 − mean|error|`` if the signal
        is identically 0). ``composite = (accuracy + delay + precision) / 3``.
    """
    s, r = _as_series(signal, "signal"), _as_series(response, "response")
    _check_step(step)
    w, K = _samples(window, step, "window"), _samples(max_shift, step, "max_shift")
    n, m = s.size, r.size
    if n < w:
        raise ValueError(f"signal must hold at least one window ({w} samples), got {n}")
    if m < n:
        raise ValueError(f"response must be at least as long as signal ({n}), got {m}")

    sw = sliding_window_view(s, w)  # (nw, w): signal window i = s[i:i+w]
    rw = sliding_window_view(r, w)  # (m-w+1, w): response window j = r[j:j+w]
    nw = sw.shape[0]
    # response window for (window i, shift k) is j = i + k; it exists iff j ≤ m − w (hour-end rule)
    j = np.arange(nw)[:, None] + np.arange(K + 1)[None, :]
    valid = j <= m - w
    j = np.minimum(j, m - w)

    sc = sw - sw.mean(axis=1, keepdims=True)
    rc = rw - rw.mean(axis=1, keepdims=True)
    s_var, r_var = np.mean(sc * sc, axis=1), np.mean(rc * rc, axis=1)  # population variances
    s_std, r_std = np.sqrt(s_var), np.sqrt(r_var)
    # centred products per window instead of running sums: no cancellation on long offset series.
    # One pass per shift keeps memory at O(nw · w) rather than O(nw · K · w).
    cov = np.zeros((nw, K + 1))
    for k in range(min(K, m - w) + 1):
        nv = min(nw, m - w - k + 1)  # windows whose shift-k response window exists
        cov[:nv, k] = np.einsum("iw,iw->i", sc[:nv], rc[k:k + nv]) / w
    ok = (s_std[:, None] > _FLAT) & (r_std[j] > _FLAT)
    denom = np.sqrt(np.where(ok, s_var[:, None] * r_var[j], 1.0))  # one sqrt: identical windows give exactly 1
    corr = np.clip(np.where(ok, cov / denom, 0.0), -1.0, 1.0)

    low = s_std < low_variance_std
    if np.any(low):
        slope_term = np.clip(1.0 - np.abs(_slopes(sw)[:, None] - _slopes(rw)[j]), 0.0, 1.0)
        corr = np.where(low[:, None], slope_term, corr)

    delay_k = np.abs(np.arange(K + 1) * step - K * step) / (K * step)
    total = np.where(valid, corr + delay_k[None, :], -np.inf)
    best = np.argmax(total, axis=1)  # first maximum: ties go to the smallest shift
    acc_w = corr[np.arange(nw), best]
    del_w = delay_k[best]

    mean_abs = float(np.mean(np.abs(s)))
    err = float(np.mean(np.abs(r[:n] - s)))
    precision = float(np.clip(1.0 - (err / mean_abs if mean_abs > 0 else err), 0.0, 1.0))
    accuracy, delay = float(acc_w.mean()), float(del_w.mean())
    composite = (accuracy + delay + precision) / 3.0
    return PerformanceScore(
        accuracy=accuracy, delay=delay, precision=precision, composite=composite,
        passed=bool(composite >= pass_threshold), n_windows=int(nw), n_low_variance=int(low.sum()),
        mean_shift_s=float(best.mean() * step), window_accuracy=acc_w, window_delay=del_w,
        window_shift_s=best * step,
    )


def hourly_scores(
    signal: ArrayLike, response: ArrayLike, step: float = 10.0, hour: float = 3600.0, **kw: float,
) -> list[PerformanceScore]:
    """Score each whole hour of ``signal`` with :func:`performance_score`.

    Parameters
    ----------
    signal, response : array_like
        Normalised signal and response on the same 10-s grid; ``len(response) ≥`` the whole hours
        of ``signal``. A trailing partial hour of ``signal`` is not scored.
    step, hour : float
        Sample period and scoring period, s (``hour`` a multiple of ``step``).
    **kw
        Passed to :func:`performance_score` (``max_shift`` also sets how much response past each
        hour is handed over: up to ``max_shift``, as far as ``response`` reaches).

    Returns
    -------
    list of PerformanceScore
        One per whole hour, in order.
    """
    s, r = _as_series(signal, "signal"), _as_series(response, "response")
    _check_step(step)
    h, K = _samples(hour, step, "hour"), _samples(kw.get("max_shift", 300.0), step, "max_shift")
    n_hours = s.size // h
    if n_hours < 1:
        raise ValueError(f"signal must hold at least one whole hour ({h} samples), got {s.size}")
    if r.size < n_hours * h:
        raise ValueError(f"response must cover the scored hours ({n_hours * h} samples), got {r.size}")
    return [
        performance_score(s[a:a + h], r[a:min(a + h + K, r.size)], step=step, **kw)
        for a in range(0, n_hours * h, h)
    ]
