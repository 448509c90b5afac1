"""Delay calculator: exact arc-sweep RMS vs the sampled law, structure, inverse."""

from __future__ import annotations

import math

import numpy as np
import pytest

from coordinator import delay_calculator as dcm
from coordinator.delay_calculator import DelayCalculator, Unreachable
from tclfleet.metrics import p_norm_pct, rms, steady_state_aggregate


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_exact_rms_matches_sampled_law(seed):
    """The arc sweep equals tclfleet.metrics.steady_state_aggregate (the law itself) on a fine grid."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(3, 60))
    P, d, k = rng.uniform(0.5, 3, n), rng.uniform(0.1, 0.9, n), rng.permutation(n)
    theta = np.linspace(0, 2 * np.pi, 100_000, endpoint=False)
    for a in [0.0, 0.3 * 2 * np.pi / n, 2 * np.pi / n, rng.uniform(0, 2 * np.pi)]:
        s = steady_state_aggregate(theta, d, P, k, a)
        exact = dcm.rms_power(P, d, k, a)[0]
        # sampling error of a step function on M points: O(N · max P / M) relative
        assert exact == pytest.approx(rms(s), rel=5e-4)
        lo, hi = dcm.peak_power(P, d, k, a)
        # the sweep sees every segment; the grid can miss one narrower than its step (2π/1e5)
        assert lo[0] <= s.min() + 1e-9 and hi[0] >= s.max() - 1e-9
        w, lv = dcm.arc_levels(P, d, k, a)
        wide = w[0] > 3 * 2 * np.pi / theta.size
        assert lv[0][wide].min() >= s.min() - 1e-9 and lv[0][wide].max() <= s.max() + 1e-9
    pn = dcm.p_norm(P, d, k, [0.5 * 2 * np.pi / n])[0]
    s0 = rms(steady_state_aggregate(theta, d, P, k, 0.0))
    sa = rms(steady_state_aggregate(theta, d, P, k, 0.5 * 2 * np.pi / n))
    assert pn == pytest.approx(float(p_norm_pct(s0, sa)), abs=0.05)


def test_mean_independent_of_alpha_and_rms_bound():
    rng = np.random.default_rng(5)
    n = 40
    P, d = rng.uniform(1, 2, n), rng.uniform(0.3, 0.6, n)
    k = np.arange(n)
    alphas = np.linspace(0, 2 * np.pi, 57)
    w, lv = dcm.arc_levels(P, d, k, alphas)
    np.testing.assert_allclose((w * lv).sum(axis=1) / (2 * np.pi), P @ d, rtol=1e-12)
    np.testing.assert_allclose(w.sum(axis=1), 2 * np.pi, rtol=1e-12)
    assert np.all(dcm.rms_power(P, d, k, alphas) >= P @ d - 1e-9)
    # α = 0: all arcs concentric, P_rms(0)² = Σ_ij P_i P_j min(d_i, d_j)
    rms0 = math.sqrt(float(P @ np.minimum.outer(d, d) @ P))
    assert dcm.rms_power(P, d, k, 0.0)[0] == pytest.approx(rms0, rel=1e-12)


@pytest.mark.parametrize("d", [0.2, 0.35, 0.5, 0.65])
def test_homogeneous_closed_form_and_scaling_in_x(d):
    x = np.linspace(0, 1, 41)
    lim = dcm.homogeneous_limit(x, d)
    cf = dcm.homogeneous_closed_form(x, d)
    ok = ~np.isnan(cf)
    assert ok.sum() >= 10
    np.testing.assert_allclose(lim[ok], cf[ok], atol=2e-3)
    # P_norm depends on x = αN/2π, not on N: finite N converges to the limit as O(1/N)
    devs = []
    for n in (20, 200, 2000):
        dc = DelayCalculator(np.full(n, 1.7), np.full(n, d))
        devs.append(np.max(np.abs(dc.p_norm(x * dc.alpha_max) - lim)))
    assert devs[0] > devs[1] > devs[2] and devs[2] < 0.01
    # at α = 2π/N the ripple is gone (up to the ±P of a non-integer d·N): bound 1 − √d
    dc = DelayCalculator(np.full(2000, 1.7), np.full(2000, d))
    assert dc.p_norm(dc.alpha_max)[0] == pytest.approx((1 - math.sqrt(d)) * 100, abs=0.01)
    assert dc.monotone()


def test_not_monotone_beyond_2pi_over_n():
    n = 100
    dc = DelayCalculator(np.ones(n), np.full(n, 0.5))
    a = np.linspace(dc.alpha_max, 3 * dc.alpha_max, 201)
    pn = dc.p_norm(a)
    assert np.any(np.diff(pn) > 1e-3) and np.any(np.diff(pn) < -1e-3)
    # any α = 2π m/N with gcd(m, N) = 1 spreads the slots evenly again: same P_norm as 2π/N
    assert dc.p_norm(3 * dc.alpha_max)[0] == pytest.approx(dc.p_norm(dc.alpha_max)[0], abs=1e-9)


@pytest.mark.parametrize("seed", [0, 3])
def test_inverse_round_trip(seed):
    rng = np.random.default_rng(seed)
    n = 137
    dc = DelayCalculator(rng.uniform(1, 2, n), rng.uniform(0.45, 0.55, n), k=rng.permutation(n))
    lo, hi = dc.reachable()
    assert lo == pytest.approx(0.0, abs=1e-9) and 25 < hi < 30
    for target in np.linspace(0.01, hi - 1e-6, 25):
        a = dc.alpha_for(target, tol=1e-12)
        assert 0 <= a <= dc.alpha_max
        assert dc.p_norm(a)[0] == pytest.approx(target, abs=1e-6)
        # smallest α: just below it the target is not yet reached
        assert dc.p_norm(max(a - 1e-9, 0))[0] < target + 1e-9
    assert dc.alpha_for(0.0) == 0.0
    with pytest.raises(Unreachable) as ei:
        dc.alpha_for(hi + 0.5)
    assert ei.value.hi == pytest.approx(hi)
    with pytest.raises(Unreachable):
        dc.alpha_for(-1.0)
    a = dc.alpha_for(hi + 0.5, clip=True)
    assert dc.p_norm(a)[0] == pytest.approx(hi)
    assert dc.alpha_for(-1.0, clip=True) == 0.0


def test_from_slots_and_validation():
    slots = {"b": 1, "a": 0, "c": 2}
    dc = DelayCalculator.from_slots(slots, {"a": 1.0, "b": 2.0, "c": 3.0}, {"a": 0.5, "b": 0.4, "c": 0.6})
    np.testing.assert_array_equal(dc.k, [0, 1, 2])
    np.testing.assert_array_equal(dc.P, [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="no P/d"):
        DelayCalculator.from_slots(slots, {"a": 1.0}, {"a": 0.5})
    for bad in [dict(P=[1.0], d=[1.0]), dict(P=[1.0], d=[0.0]), dict(P=[-1.0], d=[0.5]), dict(P=[1.0, 2], d=[0.5])]:
        with pytest.raises(ValueError):
            DelayCalculator(**bad)


def test_cli_delay():
    import os
    import subprocess
    import sys

    code = "import sys; from tclfleet.cli import main; sys.exit(main())"
    env = {**os.environ, "PYTHONPATH": os.getcwd()}
    r = subprocess.run([sys.executable, "-c", code, "delay", "--n", "100", "--power", "14", "--p-norm", "15",
                        "--alpha", "0"], capture_output=True, text=True, env=env)
    assert r.returncode == 0, r.stderr
    line = [x for x in r.stdout.splitlines() if x.startswith("P_norm 15")][0]
    a = float(line.split("alpha = ")[1].split()[0])
    dc = DelayCalculator(np.full(100, 14.0), np.full(100, 0.5083))
    assert dc.p_norm(a)[0] == pytest.approx(15.0, abs=1e-6)
    r = subprocess.run([sys.executable, "-c", code, "delay", "--n", "100", "--p-norm", "40"], capture_output=True,
                       text=True, env=env)
    assert r.returncode == 2 and "reachable" in r.stderr


def _pairwise_rms(P, d, k, alpha):
    """Independent exact RMS: P_rms² = (1/2π) Σ_ij P_i P_j |arc_i ∩ arc_j| (circular arc overlaps)."""
    c = np.mod(-alpha * np.asarray(k, dtype=float), 2 * np.pi)      # arc centres up to a common shift
    h = np.pi * np.asarray(d, dtype=float)                           # half widths
    delta = np.abs(c[:, None] - c[None, :])
    a, b = h[:, None], h[None, :]
    ov = np.zeros_like(delta)
    for shift in (-2 * np.pi, 0.0, 2 * np.pi):                       # images of arc j on the line
        x = delta + shift
        ov += np.clip(np.minimum(a, x + b) - np.maximum(-a, x - b), 0.0, None)
    return math.sqrt(float(P @ ov @ P) / (2 * np.pi))


@pytest.mark.parametrize("seed", range(6))
def test_sweep_equals_pairwise_overlaps(seed):
    rng = np.random.default_rng(100 + seed)
    n = int(rng.integers(1, 80))
    P, d, k = rng.uniform(0.1, 5, n), rng.uniform(0.01, 0.99, n), rng.permutation(n)
    alphas = np.concatenate([[0.0, 2 * np.pi / n], rng.uniform(0, 2 * np.pi, 5)])
    got = dcm.rms_power(P, d, k, alphas)
    want = [_pairwise_rms(P, d, k, a) for a in alphas]
    np.testing.assert_allclose(got, want, rtol=1e-10)
