"""The α DNN's dataset (Section VII-A): P_norm computed exactly for random heterogeneous fleets.

For every fleet size ``N = n_min … n_max`` one heterogeneous fleet is drawn — per fleet a duty
centre ``d_c ~ U[duty]``, a duty half-spread ``w_d ~ U[0, duty_spread]``, a rated power
``P_0 ~ U[power]`` kW and a power half-spread ``w_P ~ U[0, power_spread]``; per TCL
``d ~ U[d_c ± w_d]``, ``P ~ P_0 · U[1 ± w_P]``; random slots — and P_norm is computed **exactly**
(:mod:`coordinator.delay_calculator`) at ``n_alpha`` equally spaced α in ``[0, 2π/N]``. With the
defaults (N = 10…500, 100 α) that is 491 × 100 = 49,100 rows; the paper states 49,490 = 490 × 101,
i.e. probably ``range(10, 500)`` with 101 α values — the same construction.

Columns: ``N, p_norm (%), d_mean, d_std, p_cv`` (features) and ``alpha`` (rad, target), plus
``x = α N / 2π`` (the normalised separation).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .delay_calculator import DelayCalculator


@dataclass
class DatasetSpec:
    """How a dataset is drawn (all ranges inclusive)."""

    n_min: int = 10
    n_max: int = 500
    n_step: int = 1
    n_alpha: int = 100
    duty: tuple[float, float] = (0.42, 0.54)
    duty_spread: float = 0.06
    power: tuple[float, float] = (1.4, 1.9)
    power_spread: float = 0.3
    seed: int = 0

    def validate(self) -> None:
        if not (2 <= self.n_min <= self.n_max) or self.n_step < 1:
            raise ValueError("need 2 <= n_min <= n_max and n_step >= 1")
        if self.n_alpha < 2:
            raise ValueError("n_alpha must be >= 2")
        lo, hi = self.duty
        if not (0 < lo - self.duty_spread and hi + self.duty_spread < 1 and lo <= hi):
            raise ValueError("duty range ± duty_spread must stay inside (0, 1)")
        if not (0 < self.power[0] <= self.power[1]):
            raise ValueError("power range must be positive")
        if not (0 <= self.duty_spread and 0 <= self.power_spread < 1):
            raise ValueError("need duty_spread >= 0 and 0 <= power_spread < 1")

    def draw_fleet(self, rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
        """One random fleet of ``n`` TCLs: ``(P kW, d)`` (see the module docstring)."""
        dc, wd = rng.uniform(*self.duty), rng.uniform(0, self.duty_spread)
        p0, wp = rng.uniform(*self.power), rng.uniform(0, self.power_spread)
        d = rng.uniform(dc - wd, dc + wd, n)
        P = p0 * rng.uniform(1 - wp, 1 + wp, n)
        return P, d


def fleet_features(P: np.ndarray, d: np.ndarray) -> dict[str, float]:
    """Summary features of a fleet the DNN sees: ``N``, mean/std of duty, coefficient of variation of P."""
    P, d = np.asarray(P, dtype=float), np.asarray(d, dtype=float)
    return {"N": float(P.size), "d_mean": float(d.mean()), "d_std": float(d.std()),
            "p_cv": float(P.std() / P.mean()) if P.mean() > 0 else 0.0}


def make_dataset(spec: DatasetSpec | None = None, progress: bool = False) -> dict[str, np.ndarray]:
    """Generate the Section VII dataset with the exact delay calculator (see module docstring)."""
    spec = spec or DatasetSpec()
    spec.validate()
    rng = np.random.default_rng(spec.seed)
    cols: dict[str, list[np.ndarray]] = {k: [] for k in ("N", "p_norm", "d_mean", "d_std", "p_cv", "alpha", "x")}
    ns = range(spec.n_min, spec.n_max + 1, spec.n_step)
    it = ns
    if progress:
        from tqdm import tqdm
        it = tqdm(ns, desc="dataset", unit="fleet", leave=False, disable=None)
    for n in it:
        P, d = spec.draw_fleet(rng, n)
        calc = DelayCalculator(P, d, k=rng.permutation(n), grid=8)
        alphas = np.linspace(0.0, calc.alpha_max, spec.n_alpha)
        pn = calc.p_norm(alphas)
        ff = fleet_features(P, d)
        m = alphas.size
        cols["N"].append(np.full(m, float(n)))
        cols["p_norm"].append(pn)
        for k in ("d_mean", "d_std", "p_cv"):
            cols[k].append(np.full(m, ff[k]))
        cols["alpha"].append(alphas)
        cols["x"].append(alphas * n / (2 * math.pi))
    return {k: np.concatenate(v) for k, v in cols.items()}


def split(n_rows: int, test_fraction: float = 0.3, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Random 7:3 train/test split of row indices (Section VII-B)."""
    idx = np.random.default_rng(seed).permutation(n_rows)
    n_test = int(round(test_fraction * n_rows))
    return np.sort(idx[n_test:]), np.sort(idx[:n_test])
