"""The simulator's compiled event ticks (tclfleet.sim.kernels) against the reference tick of the law,
sample by sample: switch states, aggregate power, temperatures, guard, hold and lock-out counters.

Without numba (the [sim] extra) the kernel tests skip and the simulator test checks the numpy
event engine instead."""

from __future__ import annotations

import json
import re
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
from tclfleet.sim.kernel_run import EventKernels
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
    kern = EventKernels(p, cfg, k, ld, dm)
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
    kern = EventKernels(p, cfg, k, ld, dm)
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
    kern = EventKernels(p, cfg, k, ld, dm)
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
    kern = EventKernels(p, cfg, np.arange(p.n), ld, dm)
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


# ---- threads over blocks: the same bits whatever the number of threads ----

def sim_raw(law, n=1500, hours=2.0, **law_extra):
    return {"name": "thr", "seed": 4,
            "fleet": {"n": n, "law": law, "P": [1.2, 2.0], "Ts": 24.0, "delta": 2.0, "Ta": 32.0,
                      "f": [0.0026, 0.0036], "d": [0.4812, 0.5354]},
            "control": {"W": 2e-3 / n, "alpha": "2pi/N", **law_extra},
            "time": {"duration": hours * 3600, "dt": 1.0, "control_step": 10.0, "output_every": 600.0},
            "output": {"sample_tcls": 7}}


@compiled
@pytest.mark.parametrize("law", ["da", "hysteresis"])
def test_simulate_is_bit_identical_on_1_2_and_3_threads(law, monkeypatch):
    """The whole run (P_agg, comfort, frequencies, order parameter, samples) over 6 blocks of 256 TCLs."""
    kernels.load()
    monkeypatch.setattr(kernels, "BLOCK", 256)
    runs = {}
    try:
        for n_thr in (1, 2, 3):
            kernels.set_threads(n_thr)
            runs[n_thr] = simulate(parse_scenario(sim_raw(law)), progress=False)
    finally:
        kernels.set_threads(None)
    a = runs[1]
    assert a.metrics["events_kernel"] == "numba"
    for b in (runs[2], runs[3]):
        assert np.array_equal(a.p_agg, b.p_agg)
        for name in ("f_stats", "sample_T", "sample_s", "sample_theta", "sample_f"):
            assert np.array_equal(getattr(a, name), getattr(b, name)), name
        assert a.comfort == b.comfort and a.overrides == b.overrides and a.lockouts == b.lockouts


@compiled
@pytest.mark.parametrize("lockout, duty", [(False, False), (True, True)])
def test_da_kernel_state_is_bit_identical_across_threads_and_equals_one_block(lockout, duty, monkeypatch):
    """Final state and P_agg of 1, 2 and 3 threads over 12 blocks (3 runs of blocks a thread,
    taken in turn) are the same bits; one block of the whole fleet switches the same way (its
    P_agg differs only in the order of the sum)."""
    from tclfleet.sim import kernel_run

    monkeypatch.setattr(kernel_run, "PIECE_BLOCKS", 1)
    monkeypatch.setattr(kernel_run, "PIECES", 3)
    p, rng = fleet(3000, seed=11)
    n = p.n
    lock = {"min_on": 60.0, "min_off": 60.0} if lockout else {"min_on": 0.0, "min_off": 0.0}
    cfg = LawConfig(dt=1.0, samples_per_tick=10, **lock)
    st0 = TCLState(T=rng.uniform(p.Tmin - 1, p.Tmax + 1), s=np.zeros(n), theta=rng.uniform(0, 2 * np.pi, n),
                   f=p.f_nat.copy())
    if duty:
        st0.duty, st0.arc = p.d.copy(), start_anchored_arcs(p.d)
    k = rng.permutation(n)
    ld, dm, _ = consts(p, cfg)
    out = {}
    for n_thr, block in ((1, 256), (2, 256), (3, 256), (2, None)):
        kern = EventKernels(p, cfg, k, ld, dm, threads=n_thr, block=block)
        assert kern.n_threads == (1 if block is None else n_thr)
        assert len(kern.chunks) == (1 if block is None else 3 * n_thr)
        st, pw = st0.copy(), []
        for i in range(400):
            st.f = complete_graph_step(st.f, 2e-6, cfg.h)
            if duty:
                set_duty(p, st, 0.03 * np.sin(i / 7.0) * np.ones(n), cfg)
            pw.append(kern.da(st, i * 10.0, 2 * np.pi / n))
        out[(n_thr, block)] = np.concatenate(pw), st
    ref_p, ref = out[(1, 256)]
    for key, (pw, st) in out.items():
        assert_same(ref, st, key)
        assert np.array_equal(ref.T, st.T) and np.array_equal(ref.theta, st.theta), key
        if key[1] == 256:
            assert np.array_equal(ref_p, pw), key
        else:
            np.testing.assert_allclose(pw, ref_p, rtol=0, atol=1e-9)


@compiled
def test_hysteresis_kernel_is_bit_identical_across_threads():
    p, rng = fleet(2500, seed=12)
    cfg = LawConfig(min_on=0.0, min_off=0.0, dt=1.0, samples_per_tick=10)
    st0 = TCLState(T=rng.uniform(p.Tmin, p.Tmax), s=rng.integers(0, 2, p.n), theta=np.zeros(p.n), f=p.f_nat)
    ld, dm, _ = consts(p, cfg)
    res = []
    for n_thr in (1, 2, 3):
        kern = EventKernels(p, cfg, np.arange(p.n), ld, dm, threads=n_thr, block=300)
        st = st0.copy()
        res.append((np.concatenate([kern.hysteresis(st) for _ in range(500)]), st))
    for pw, st in res[1:]:
        assert np.array_equal(pw, res[0][0])
        assert np.array_equal(st.T, res[0][1].T) and np.array_equal(st.s, res[0][1].s)
        assert np.array_equal(st.held, res[0][1].held)


@compiled
def test_the_per_tick_helpers_give_numpys_bits():
    """Comfort tally, consensus step and order parameter over threaded blocks = their numpy forms."""
    from edge_agent.law import ComfortAccumulator, order_parameter

    p, rng = fleet(5000, seed=13)
    cfg = LawConfig(min_on=0.0, min_off=0.0, dt=1.0, samples_per_tick=10)
    ld, dm, _ = consts(p, cfg)
    kern = EventKernels(p, cfg, np.arange(p.n), ld, dm, threads=2, block=700)
    a, b = ComfortAccumulator(p.n), ComfortAccumulator(p.n)
    f = rng.uniform(0.0026, 0.0036, p.n)
    g = f.copy()
    for i in range(30):
        T = rng.uniform(p.Tmin - 2, p.Tmax + 2)
        T[i] = np.nan if i == 3 else p.Tmax[i]
        a.add(T, p.Tmin, p.Tmax, 10.0)
        kern.comfort(b, T, p.Tmin, p.Tmax, 10.0)
        f = complete_graph_step(f, 3e-7, 10.0)
        g = kern.consensus(g, 3e-7, 10.0)
        assert np.array_equal(f, g)
        th = rng.uniform(0, 2 * np.pi, p.n)
        assert kern.order_parameter(th) == order_parameter(th)
    for name in ("time_outside", "degree_minutes", "worst"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert a.duration == b.duration


@compiled
def test_the_arc_edges_decide_as_the_sine_does():
    """The switch decided from the ON arc's edges (no sine away from them) is the sine's, on phases
    drawn at and around the edges of every duty, over [0, 2π) and beyond it."""
    import math

    from edge_agent.law.switching import duty_bias

    rng = np.random.default_rng(3)
    d = np.concatenate([rng.uniform(0, 1, 20000), [0.0, 1.0, 0.5, 1e-9, 1 - 1e-9, 0.0005, 0.9995, 0.02, 0.98]])
    s0 = duty_bias(d)
    lo, hi = kernels.arc_edges(s0)
    assert np.isnan(lo[-5:-2]).all() and not np.isnan(lo[-2:]).any()
    kernels.load()
    idx = rng.integers(0, d.size, 100000)
    edge = np.where(rng.random(idx.size) < 0.5, lo[idx], np.where(rng.random(idx.size) < 0.5, hi[idx],
                                                                   lo[idx] + 2 * np.pi))
    edge = np.where(np.isnan(edge), rng.uniform(0, 2 * np.pi, idx.size), edge)
    th = np.concatenate([edge + rng.normal(0, 1, idx.size) * rng.choice([1e-9, 1e-6, 3e-6], idx.size),
                         rng.uniform(-1, 7, idx.size), [0.0, 2 * np.pi, np.pi, np.nextafter(2 * np.pi, 0)]])
    j = np.concatenate([idx, idx, [d.size - 7] * 4])
    got = [kernels._on_arc(t, s0[i], lo[i], hi[i], kernels.ARC_EDGE) for t, i in zip(th, j)]
    want = [1 if math.sin(t) - s0[i] >= 0 else 0 for t, i in zip(th, j)]
    assert got == want


@compiled
def test_the_kernels_follow_rebound_set_points_ambient_and_duty():
    """The constants are held as rows: a set point, ambient or duty the fleet rebinds mid-run
    (set-point controller, weather, set_duty) reaches the next tick as it reaches the numpy engine."""
    from edge_agent.law import da_tick_events
    from edge_agent.law.ambient import set_ambient

    p, rng = fleet(700, seed=21)
    q = TCLParams(**{k: getattr(p, k).copy() for k in ("P", "R", "C", "Ta", "Ts", "delta", "d", "f_nat")})
    cfg = LawConfig(min_on=0.0, min_off=0.0, dt=1.0, samples_per_tick=10)
    ld, dm, _ = consts(p, cfg)
    st = TCLState(T=rng.uniform(p.Tmin, p.Tmax), s=rng.integers(0, 2, p.n), theta=rng.uniform(0, 6, p.n),
                  f=p.f_nat.copy())
    a, b = st.copy(), st.copy()
    k = rng.permutation(p.n)
    kh, kd = EventKernels(p, cfg, np.arange(p.n), ld, dm, threads=2, block=128), EventKernels(q, cfg, k, ld, dm)
    c, d = st.copy(), st.copy()
    for i in range(300):
        if i == 100:
            for x in (p, q):
                x.Tmin, x.Tmax = x.Tmin + 0.4, x.Tmax + 0.4
        if i == 150:
            for x in (p, q):
                set_ambient(x, x.Ta + 1.5, np.full(x.n, 20.0), np.full(x.n, 45.0))
        if i >= 200:
            dd = 0.03 * np.sin(i / 5.0) * np.ones(p.n)
            set_duty(q, c, dd, cfg)
            set_duty(q, d, dd, cfg)
        pa = hysteresis_tick_events(p, a, cfg, ld, dm)
        pb = kh.hysteresis(b)
        np.testing.assert_allclose(pb, pa, rtol=0, atol=1e-9)
        assert np.array_equal(a.s, b.s) and np.array_equal(a.held, b.held), i
        pc = da_tick_events(q, c, i * 10.0, k, 2 * np.pi / p.n, cfg, ld, dm)
        pd = kd.da(d, i * 10.0, 2 * np.pi / p.n)
        np.testing.assert_allclose(pd, pc, rtol=0, atol=1e-9)
        assert_same(c, d, i)


@compiled
def test_the_fused_modulo_is_pythons():
    """``kernels._mod_2pi`` (one fused multiply-add, fmod as fallback) = ``x % 2π`` bit for bit."""
    kernels.load()
    rng = np.random.default_rng(9)
    two_pi = 2 * np.pi
    q = rng.integers(0, 160000, 50000).astype(float)
    xs = np.concatenate([rng.uniform(0, 1e6, 50000), rng.uniform(-20, 20, 20000), rng.uniform(0, 4 * np.pi, 20000),
                         q * two_pi, np.nextafter(q * two_pi, 0), np.nextafter(q * two_pi, np.inf),
                         [0.0, -0.0, two_pi, 1e6, 1e6 - 1e-9, 3e9, -two_pi, np.inf, np.nan]])
    got = np.array([kernels._mod_2pi(float(x)) for x in xs])
    want = np.array([float(x) % two_pi for x in xs])
    assert np.array_equal(got, want, equal_nan=True) and np.array_equal(np.signbit(got), np.signbit(want))


def test_the_thread_setting_rule(monkeypatch):
    import os

    monkeypatch.delenv("TCLFLEET_THREADS", raising=False)
    assert kernels.threads_setting() == len(os.sched_getaffinity(0))
    monkeypatch.setenv("TCLFLEET_THREADS", " 3 ")
    assert kernels.threads_setting() == 3
    monkeypatch.setenv("TCLFLEET_THREADS", "")
    assert kernels.threads_setting() == len(os.sched_getaffinity(0))
    for bad in ("0", "-1", "two", "1.5", "2x"):
        monkeypatch.setenv("TCLFLEET_THREADS", bad)
        with pytest.raises(ValueError, match=rf"TCLFLEET_THREADS='{re.escape(bad)}'.*integer >= 1"):
            kernels.threads_setting()
    with pytest.raises(ValueError, match=r"--threads=0: .*integer >= 1"):
        kernels.set_threads(0)
    assert kernels.threads_setting(2, "--threads") == 2


@pytest.mark.parametrize("cmd", ["simulate", "regulate"])
def test_bad_threads_on_the_command_line_exit_2_naming_the_setting(cmd, capsys, tmp_path):
    import os
    import subprocess
    import sys

    from tclfleet.cli import main

    root = Path(__file__).resolve().parents[1]
    scen, out = str(root / "tclfleet" / "scenarios" / "case1.toml"), ["-o", str(tmp_path / "run")]
    for bad in ("0", "two"):
        with pytest.raises(SystemExit) as e:
            main([cmd, scen, "--threads", bad, *out])
        assert e.value.code == 2
        assert f"argument --threads: {bad!r}: the number of simulator threads must be an integer >= 1" \
            in capsys.readouterr().err
    r = subprocess.run([sys.executable, "-m", "tclfleet.cli", cmd, scen, *out], capture_output=True, text=True,
                       cwd=root, env={**os.environ, "TCLFLEET_THREADS": "many"}, timeout=120)
    assert r.returncode == 2 and "environment variable TCLFLEET_THREADS='many'" in r.stderr, r.stderr
    assert not (tmp_path / "run").exists()


@compiled
def test_a_forked_child_runs_threaded_ticks_on_its_own_pool():
    """tclfleet regulate forks its counterfactual: the parent's pool threads are not in the child."""
    import concurrent.futures as cf
    import multiprocessing as mp

    p, rng = fleet(2000, seed=2)
    cfg = LawConfig(min_on=0.0, min_off=0.0, dt=1.0, samples_per_tick=10)
    ld, dm, _ = consts(p, cfg)
    st = TCLState(T=rng.uniform(p.Tmin, p.Tmax), s=np.zeros(p.n), theta=rng.uniform(0, 6, p.n), f=p.f_nat.copy())
    want = EventKernels(p, cfg, np.arange(p.n), ld, dm, threads=2, block=256).da(st.copy(), 0.0, 0.01)
    with cf.ProcessPoolExecutor(1, mp_context=mp.get_context("fork")) as pool:
        got = pool.submit(_child_tick, p, cfg, ld, dm, st).result(timeout=60)
    assert np.array_equal(got, want)


def _child_tick(p, cfg, ld, dm, st):
    return EventKernels(p, cfg, np.arange(p.n), ld, dm, threads=2, block=256).da(st.copy(), 0.0, 0.01)
