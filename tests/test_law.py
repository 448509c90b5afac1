"""The law core: eq. (1) exact integration, (f, d) <-> (R, C), eq. (11) duty mapping, eq. (10)
stability, the comfort guard, and the event engine against the reference tick."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from edge_agent.law import (
    ImplicitConsensus,
    LawConfig,
    TCLParams,
    TCLState,
    complete_graph_step,
    da_tick,
    da_tick_events,
    duty_bias,
    guard_update,
    hysteresis_tick,
    hysteresis_tick_events,
    kuramoto_rate,
    laplacian,
    natural_cycle,
    phase_switch,
    rc_from_cycle,
    step_decay,
    temperature_step,
    time_constant,
)
from tclbase import topology

GOLDEN = Path(__file__).parent / "golden"


def fleet(n=200, seed=0, f=(0.0029, 0.0033), d=(0.422, 0.482), Ts=27.0, delta=3.0, Ta=32.0, P=1.66):
    rng = np.random.default_rng(seed)
    fn, dn = rng.uniform(*f, n), rng.uniform(*d, n)
    R, C = rc_from_cycle(fn, dn, P, Ta, Ts, delta)
    return TCLParams(P=np.full(n, P), R=R, C=C, Ta=np.full(n, Ta), Ts=np.full(n, Ts), delta=np.full(n, delta),
                     d=dn, f_nat=fn), rng


def test_exact_temperature_update_matches_analytic_and_is_step_independent():
    R, C, P, Ta = 2.0, 10.0, 14.0, 32.0
    tau = time_constant(R, C)
    T0 = 20.0
    for s in (0, 1):
        Teq = Ta - s * P * R
        exact = Teq + (T0 - Teq) * np.exp(-3600.0 / tau)
        one = temperature_step(T0, s, Ta, P, R, step_decay(3600.0, R, C))
        T = T0
        d = step_decay(1.0, R, C)
        for _ in range(3600):
            T = temperature_step(T, s, Ta, P, R, d)
        assert one == pytest.approx(exact, rel=1e-14)
        assert T == pytest.approx(exact, rel=1e-11)


def test_rc_from_cycle_inverts_natural_cycle():
    rng = np.random.default_rng(3)
    f = rng.uniform(0.002, 0.004, 500)
    d = rng.uniform(0.2, 0.8, 500)
    R, C = rc_from_cycle(f, d, 1.66, 32.0, 24.0, 2.0)
    f2, d2 = natural_cycle(R, C, 1.66, 32.0, 24.0, 2.0)
    np.testing.assert_allclose(f2, f, rtol=1e-12)
    np.testing.assert_allclose(d2, d, rtol=1e-12)


def test_paper_case_study_rc_is_inconsistent_with_its_f_and_d():
    # R = 9.8 °C/kW, C = 0.0746 give f ≈ 0.43 mHz and d ≈ 0.30, not 3.1 mHz / 0.452 (Table III)
    f, d = natural_cycle(9.8, 0.0746, 1.66, 32.0, 27.0, 3.0)
    assert f < 0.001 and abs(d - 0.452) > 0.1


def test_hysteresis_thermostat_cycles_at_its_natural_frequency():
    p, rng = fleet(n=50, seed=1)
    st = TCLState(T=np.full(50, 27.0), s=np.zeros(50), theta=np.zeros(50), f=p.f_nat)
    cfg = LawConfig(min_on=0.0, min_off=0.0, dt=0.5, samples_per_tick=20)
    s = np.concatenate([hysteresis_tick(p, st, cfg) for _ in range(7200)])  # 20 h
    s = s[len(s) // 4:]
    duty = s.mean(axis=0)
    rises = (np.diff(s.astype(int), axis=0) == 1).sum(axis=0)
    freq = rises / (len(s) * cfg.dt)
    np.testing.assert_allclose(duty, p.d, atol=0.01)
    np.testing.assert_allclose(freq, p.f_nat, rtol=0.01)


def test_duty_bias_gives_exact_on_fraction():
    d = np.array([0.1, 0.25, 0.452, 0.5, 0.9])
    theta = np.linspace(0, 2 * np.pi, 2_000_001)[:-1]
    on = phase_switch(theta[:, None], duty_bias(d)[None, :]).mean(axis=0)
    np.testing.assert_allclose(on, d, atol=2e-6)


def test_complete_graph_consensus_is_exact_and_stable_for_stiff_steps():
    rng = np.random.default_rng(0)
    f = rng.uniform(0.0026, 0.0036, 10_000)
    g = f.copy()
    for _ in range(50):
        g = complete_graph_step(g, W=0.06, h=10.0)  # W N h = 6000: Euler would explode
    assert np.all(np.isfinite(g))
    assert g.mean() == pytest.approx(f.mean(), rel=1e-14)
    assert np.ptp(g) < 1e-15
    # half-life check against the closed form e^{-W N t}
    h = complete_graph_step(f, W=1e-6, h=100.0)
    np.testing.assert_allclose(h - f.mean(), (f - f.mean()) * np.exp(-1e-6 * 1e4 * 100), rtol=1e-9, atol=1e-18)


def test_implicit_sparse_consensus_preserves_mean_and_converges():
    n = 300
    L = laplacian(n, topology.ring_chords(n, 1, seed=2))
    rng = np.random.default_rng(1)
    f = rng.uniform(0.0026, 0.0036, n)
    cons = ImplicitConsensus(L, W=5.0, h=100.0)  # huge W h: still stable
    g = f.copy()
    for _ in range(200):
        g = cons.step(g)
    assert g.mean() == pytest.approx(f.mean(), rel=1e-12)
    assert np.ptp(g) / f.mean() < 1e-9


def test_kuramoto_rate_counts_mismatches_excluding_self():
    phi = np.array([0.5, 2.0, 4.0, 5.0])  # sin>=0 for the first two
    rate = kuramoto_rate(phi, 0.0, K=1.0, alpha=0.0)
    # each oscillator is mismatched with the two of the other half
    np.testing.assert_array_equal(rate, [2, 2, 2, 2])
    brute = [sum(abs(int(np.sin(phi[j]) >= 0) - int(np.sin(phi[i] + 0.3) >= 0)) for j in range(4) if j != i)
             for i in range(4)]
    np.testing.assert_array_equal(kuramoto_rate(phi, 0.0, 1.0, 0.3), brute)


def test_guard_engages_outside_margin_and_releases_inside_band():
    g, eng = guard_update(np.array([29.2, 28.9, 24.7, 27.0]), np.zeros(4, np.int8), 25.5, 28.5, 0.5)
    np.testing.assert_array_equal(g, [1, 0, -1, 0])
    np.testing.assert_array_equal(eng, [True, False, True, False])
    g2, eng2 = guard_update(np.array([28.4, 28.9, 25.0, 27.0]), g, 25.5, 28.5, 0.5)
    np.testing.assert_array_equal(g2, [0, 0, -1, 0])
    assert not eng2.any()


@pytest.mark.parametrize("phase_mode", ["locked", "absolute"])
def test_event_tick_equals_reference_tick(phase_mode):
    p, rng = fleet(n=400, seed=5)
    n = p.n
    cfg = LawConfig(min_on=0.0, min_off=0.0, dt=1.0, samples_per_tick=10, phase_mode=phase_mode)
    st = TCLState(T=rng.uniform(p.Tmin - 1, p.Tmax + 1), s=np.zeros(n), theta=rng.uniform(0, 2 * np.pi, n),
                  f=p.f_nat)
    a, b = st.copy(), st.copy()
    k = rng.permutation(n)
    dec = step_decay(1.0, p.R, p.C)
    ld = -1.0 / time_constant(p.R, p.C)
    dm = np.exp(10 * ld)
    for i in range(1500):
        t = i * cfg.h
        alpha = 2 * np.pi / n if i < 800 else 0.3
        a.f = complete_graph_step(a.f, 2e-6, cfg.h)
        b.f = a.f.copy()
        pa = da_tick(p, a, t, k, alpha, cfg, dec).astype(float) @ p.P
        pb = da_tick_events(p, b, t, k, alpha, cfg, ld, dm)
        np.testing.assert_allclose(pb, pa, atol=1e-9)
        np.testing.assert_array_equal(a.s, b.s)
        np.testing.assert_array_equal(a.guard, b.guard)
    np.testing.assert_allclose(a.T, b.T, atol=1e-10)
    assert a.overrides.sum() == b.overrides.sum() > 0


def test_hysteresis_event_tick_agrees_with_reference():
    p, rng = fleet(n=300, seed=7)
    cfg = LawConfig(min_on=0.0, min_off=0.0, dt=1.0, samples_per_tick=10)
    st = TCLState(T=rng.uniform(p.Tmin, p.Tmax), s=rng.integers(0, 2, p.n), theta=np.zeros(p.n), f=p.f_nat)
    a, b = st.copy(), st.copy()
    dec = step_decay(1.0, p.R, p.C)
    ld = -1.0 / time_constant(p.R, p.C)
    dm = np.exp(10 * ld)
    pa = np.concatenate([hysteresis_tick(p, a, cfg, dec).astype(float) @ p.P for _ in range(1000)])
    pb = np.concatenate([hysteresis_tick_events(p, b, cfg, ld, dm) for _ in range(1000)])
    # a rounding can shift one crossing by one sample; never more than one TCL's power at a time
    assert np.max(np.abs(pa - pb)) <= p.P.max() + 1e-9
    assert np.mean(np.abs(pa - pb) > 1e-9) < 0.01


def test_desynchronised_steady_state_is_flat_and_synchronised_is_not():
    p, rng = fleet(n=500, seed=2, d=(0.45, 0.45))
    cfg = LawConfig(min_on=0.0, min_off=0.0, dt=1.0, samples_per_tick=10, guard=False)
    res = {}
    for alpha in (0.0, 2 * np.pi / p.n):
        st = TCLState(T=rng.uniform(p.Tmin, p.Tmax), s=np.zeros(p.n), theta=rng.uniform(0, 2 * np.pi, p.n),
                      f=p.f_nat)
        k = np.arange(p.n)
        out = []
        for i in range(2000):
            st.f = complete_graph_step(st.f, 1e-5, cfg.h)
            out.append(da_tick(p, st, i * cfg.h, k, alpha, cfg).astype(float) @ p.P)
        res[alpha] = np.concatenate(out[1000:])
    flat = res[2 * np.pi / p.n]
    sync = res[0.0]
    assert 0.5 * np.ptp(flat) / flat.mean() < 0.01
    assert sync.max() == pytest.approx(p.P.sum()) and sync.min() == 0.0


@pytest.mark.parametrize("name", ["da_hardware4", "da_case1_small"])
def test_golden_vectors_are_reproduced_by_the_reference_tick(name):
    g = json.loads((GOLDEN / f"{name}.json").read_text())
    c = g["config"]
    cfg = LawConfig(min_on=0.0, min_off=0.0, dt=c["dt"], samples_per_tick=c["samples_per_tick"], phase_mode=c["phase_mode"],
                    lock_gain=c["lock_gain"], max_rate_dev=c["max_rate_dev"], guard=c["guard"],
                    guard_margin=c["guard_margin"])
    tc = g["tcls"]
    p = TCLParams(**{k: np.array([x[k] for x in tc]) for k in ("P", "R", "C", "Ta", "Ts", "delta", "d", "f_nat")})
    st = TCLState(T=np.array([x["T0"] for x in tc]), s=np.zeros(len(tc)), theta=np.array([x["theta0"] for x in tc]),
                  f=p.f_nat)
    k = np.array([x["k"] for x in tc])
    for tick, exp in zip(g["ticks"], g["expected"]["s"]):
        st.f = np.array(tick["f"])
        s = da_tick(p, st, tick["t"], k, tick["alpha"], cfg)
        np.testing.assert_array_equal(s.T, np.array(exp))
    np.testing.assert_allclose(st.T, g["expected"]["T_end"], rtol=0, atol=1e-9)
    np.testing.assert_array_equal(st.overrides, g["expected"]["overrides"])
