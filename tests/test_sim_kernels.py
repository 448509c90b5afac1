"""The simulator's compiled event ticks (tclfleet.sim.kernels) against the reference tick of the law,
sample by sample: switch states, aggregate power, temperatures, guard, hold and lock-out counters.

Without numba (the [sim] extra) the kernel tests skip and the simulator test checks the numpy
event engine instead."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from coordinator.slots import balanced_slots
from edge_agent.law import (
    LawConfig,
    TCLParams,
    TCLState,
    complete_graph_step,
    da_tick,
    hysteresis_tick,
    hysteresis_tick_events,
    rc_from_cycle,
    set_duty,
    step_decay,
    time_constant,
)
from edge_agent.law.state import start_anchored_arcs
from tclfleet.sim import kernels
from tclfleet.sim.population import simulate
from tclfleet.sim.scenario import parse_scenario

GOLDEN = Path(__file__).parent / "golden"
compiled = pytest.mark.skipif(not kernels.AVAILABLE, reason="numba not installed (the [sim] extra)")


def fleet(n, seed, f=(0.0029, 0.0033), d=(0.422, 0.482), Ts=27.0, delta=3.0, Ta=32.0):
    rng = np.random.default_rng(seed)
    fn, dn, P = rng.uniform(*f, n), rng.uniform(*d, n), rng.uniform(1.2, 2.0, n)   # unequal P: weights count
    R, C = rc_from_cycle(fn, dn, P, Ta, Ts, delta)
    p = TCLParams(P=P, R=R, C=C, Ta=np.full(n, Ta), Ts=np.full(n, Ts),
                  delta=np.full(n, delta), d=dn, f_nat=fn)
    return p, rng


def consts(p, cfg):
    ld = -cfg.dt / time_constant(p.R, p.C)
    return ld, np.exp(cfg.samples_per_tick * ld), step_decay(cfg.dt, p.R, p.C)


def assert_same(a, b, i):
    assert np.array_equal(a.s, b.s), i
    assert np.array_equal(a.guard, b.guard) and np.array_equal(a.overrides, b.overrides), i
    assert np.array_equal(a.held, b.held) and np.array_equal(a.lockouts, b.lockouts), i
    np.testing.assert_allclose(a.T, b.T, rtol=0, atol=1e-9)
    np.testing.assert_allclose(a.theta, b.theta, rtol=0, atol=1e-12)


@compiled
@pytest.mark.parametrize("phase_mode, lockout", [("locked", False), ("absolute", False), ("locked", True)])
def test_da_kernel_equals_reference_tick_sample_by_sample(phase_mode, lockout):
    p, rng = fleet(400, seed=5)
    n = p.n
    lock = {"min_on": 60.0, "min_off": 60.0} if lockout else {"min_on": 0.0, "min_off": 0.0}
    cfg = LawConfig(dt=1.0, samples_per_tick=10, phase_mode=phase_mode, **lock)
    a = TCLState(T=rng.uniform(p.Tmin - 1, p.Tmax + 1), s=np.zeros(n), theta=rng.uniform(0, 2 * np.pi, n), f=p.f_nat)
    b = a.copy()
    k = rng.permutation(n)
    ld, dm, dec = consts(p, cfg)
    kern = kernels.EventKernels(p, cfg, k, ld, dm)
    for i in range(1500):
        t = i * cfg.h
        alpha = 2 * np.pi / n if i < 800 else 0.3
        a.f = complete_graph_step(a.f, 2e-6, cfg.h)
        b.f = a.f.copy()
        s = da_tick(p, a, t, k, alpha, cfg, dec)
        pb = kern.da(b, t, alpha)
        np.testing.assert_allclose(pb, s.astype(float) @ p.P, rtol=0, atol=1e-9)
        assert_same(a, b, i)
    assert a.overrides.sum() > 0 and (a.lockouts.sum() > 0) == lockout


@compiled
@pytest.mark.parametrize("edges", ["retreat", "centred"])
def test_da_kernel_equals_reference_under_duty_changes_and_lockout(edges):
    p, rng = fleet(200, seed=8)
    n = p.n
    cfg = LawConfig(dt=1.0, samples_per_tick=10, min_on=60.0, min_off=60.0, arc_edges=edges, cycle_factor=1.25)
    a = TCLState(T=rng.uniform(p.Tmin, p.Tmax), s=np.zeros(n), theta=rng.uniform(0, 2 * np.pi, n), f=p.f_nat.copy(),
                 duty=p.d.copy(), arc=start_anchored_arcs(p.d))
    b = a.copy()
    ld, dm, dec = consts(p, cfg)
    k = balanced_slots(p.d)
    kern = kernels.EventKernels(p, cfg, k, ld, dm)
    for i in range(1500):
        fm = np.full(n, p.f_nat.mean())
        a.f, b.f = fm.copy(), fm.copy()
        dd = 0.04 * np.sin(i / 9.0) * rng.uniform(0.5, 1.0, n)
        set_duty(p, a, dd, cfg)
        set_duty(p, b, dd, cfg)
        s = da_tick(p, a, i * 10.0, k, 2 * np.pi / n, cfg, dec)
        pb = kern.da(b, i * 10.0, 2 * np.pi / n)
        np.testing.assert_allclose(pb, s.astype(float) @ p.P, rtol=0, atol=1e-9)
        assert_same(a, b, i)


@compiled
@pytest.mark.parametrize("name", ["da_hardware4", "da_case1_small"])
def test_da_kernel_reproduces_the_golden_vectors(name):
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
    ld, dm, _ = consts(p, cfg)
    kern = kernels.EventKernels(p, cfg, k, ld, dm)
    for tick, exp in zip(g["ticks"], g["expected"]["s"]):
        st.f = np.array(tick["f"])
        e = np.array(exp)          # (n, m): the switch of every TCL at every sample
        pw = kern.da(st, tick["t"], tick["alpha"])
        np.testing.assert_allclose(pw, p.P @ e, rtol=0, atol=1e-9)
        np.testing.assert_array_equal(st.s, e[:, -1])
    np.testing.assert_allclose(st.T, g["expected"]["T_end"], rtol=0, atol=1e-9)
    np.testing.assert_array_equal(st.overrides, g["expected"]["overrides"])


@compiled
def test_hysteresis_kernel_equals_the_numpy_event_tick_and_agrees_with_the_reference():
    p, rng = fleet(300, seed=7)
    cfg = LawConfig(min_on=0.0, min_off=0.0, dt=1.0, samples_per_tick=10)
    st = TCLState(T=rng.uniform(p.Tmin, p.Tmax), s=rng.integers(0, 2, p.n), theta=np.zeros(p.n), f=p.f_nat)
    a, b, c = st.copy(), st.copy(), st.copy()
    ld, dm, dec = consts(p, cfg)
    kern = kernels.EventKernels(p, cfg, np.arange(p.n), ld, dm)
    pa, pb, pc = [], [], []
    for _ in range(1000):
        pa.append(hysteresis_tick(p, a, cfg, dec).astype(float) @ p.P)
        pb.append(hysteresis_tick_events(p, b, cfg, ld, dm))
        pc.append(kern.hysteresis(c))
        assert np.array_equal(b.s, c.s) and np.array_equal(b.held, c.held)
    pa, pb, pc = map(np.concatenate, (pa, pb, pc))
    np.testing.assert_allclose(pc, pb, rtol=0, atol=1e-9)
    np.testing.assert_allclose(c.T, b.T, rtol=0, atol=1e-9)
    # the event form's documented tolerance against stepping: a rounding may move a crossing one sample
    assert np.max(np.abs(pa - pc)) <= p.P.max() + 1e-9
    assert np.mean(np.abs(pa - pc) > 1e-9) < 0.01


@pytest.mark.parametrize("kernel", ["numba", "numpy"])
@pytest.mark.parametrize("law", ["da", "hysteresis"])
def test_simulate_with_the_kernels_gives_the_stepped_reference_p_agg(law, kernel, monkeypatch):
    """The whole simulator (consensus, schedule, comfort, outputs) at h = 10 s, events vs stepped,
    with the compiled ticks and with the numpy event engine."""
    if kernel == "numba":
        if not kernels.AVAILABLE:
            pytest.skip("numba not installed (the [sim] extra)")
        kernels.load()              # loaded: used whatever the run's length (kernels.worth_it)
    else:
        monkeypatch.setattr(kernels, "AVAILABLE", False)
    def raw(engine):
        return {"name": "k", "seed": 3,
                "fleet": {"n": 300, "law": law, "P": 1.66, "Ts": 24.0, "delta": 2.0, "Ta": 32.0,
                          "f": [0.0026, 0.0036], "d": [0.4812, 0.5354]},
                "control": {"W": 2e-3 / 300, "alpha": "2pi/N"},
                "time": {"duration": 4 * 3600, "dt": 1.0, "control_step": 10.0, "output_every": 600.0,
                         "engine": engine},
                "output": {"sample_tcls": 5}}
    ev = simulate(parse_scenario(raw("events")), progress=False)
    st = simulate(parse_scenario(raw("stepped")), progress=False)
    assert ev.metrics["engine"] == "events" and st.metrics["engine"] == "stepped"
    assert ev.metrics["events_kernel"] == kernel
    diff = np.abs(ev.p_agg - st.p_agg)
    if law == "da":
        assert np.max(diff) < 1e-6          # identical switching on every sample
        np.testing.assert_allclose(ev.sample_T, st.sample_T, rtol=0, atol=1e-9)
    else:                                   # a crossing may move one sample (hysteresis_tick_events)
        assert np.max(diff) <= 1.66 + 1e-9 and np.mean(diff > 1e-6) < 0.01
