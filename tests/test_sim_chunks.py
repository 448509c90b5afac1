"""The free thermostat fleet several ticks a pass (tclfleet.sim.hysteresis_events) against the
per-tick event tick it replaces: same switching, same state, same comfort tallies up to rounding."""

from __future__ import annotations

import numpy as np
import pytest

from edge_agent.law import LawConfig, TCLParams, TCLState, hysteresis_tick_events, rc_from_cycle, time_constant
from edge_agent.law.comfort import ComfortAccumulator
from tclfleet.sim import population
from tclfleet.sim.hysteresis_events import FreeThermostatChunks, chunk_ticks
from tclfleet.sim.scenario import parse_scenario


def fleet(n, seed):
    rng = np.random.default_rng(seed)
    fn, dn, P = rng.uniform(0.0026, 0.0036, n), rng.uniform(0.45, 0.55, n), rng.uniform(1.2, 2.0, n)
    R, C = rc_from_cycle(fn, dn, P, 32.0, 24.0, 2.0)
    p = TCLParams(P=P, R=R, C=C, Ta=np.full(n, 32.0), Ts=np.full(n, 24.0), delta=np.full(n, 2.0), d=dn, f_nat=fn)
    return p, rng


def test_chunk_ticks_divides_the_output_rows_and_stays_under_the_shortest_run():
    assert chunk_ticks(60, 10.0, 129.0) == 10          # 100 s < 0.9 x 129 s; 12 ticks would not be
    assert chunk_ticks(6, 100.0, 129.0) == 1           # a tick already spans most of a run
    assert chunk_ticks(7, 10.0, 129.0) == 7
    assert chunk_ticks(7, 20.0, 129.0) == 1            # 7 is prime and 140 s too long
    assert chunk_ticks(600, 1.0, 129.0) == 100


@pytest.mark.parametrize("ticks", [1, 5, 11])
def test_chunks_switch_as_the_event_tick_and_leave_the_same_state(ticks):
    p, rng = fleet(400, seed=11)
    m = 10
    cfg = LawConfig(min_on=0.0, min_off=0.0, dt=1.0, samples_per_tick=m)
    ld = -cfg.dt / time_constant(p.R, p.C)
    dm = np.exp(m * ld)
    # some start beyond their band (they switch as the first tick starts), most inside it
    T0 = rng.uniform(p.Tmin - 0.2, p.Tmax + 0.2)
    st = TCLState(T=T0, s=rng.integers(0, 2, p.n).astype(np.int8), theta=np.zeros(p.n), f=p.f_nat)
    a, b = st.copy(), st.copy()
    ca, cb = ComfortAccumulator(p.n), ComfortAccumulator(p.n)
    chunks = FreeThermostatChunks(p, m, ld)
    pa, pb = [], []
    for _ in range(60):
        Tb = []
        for _ in range(ticks):
            Tb.append(b.T)
            cb.add(b.T, p.Tmin, p.Tmax, 10.0)
            pb.append(hysteresis_tick_events(p, b, cfg, ld, dm))
        power, T_starts = chunks.advance(a, ticks)
        ca.add_many(T_starts, p.Tmin, p.Tmax, 10.0)
        pa.append(power)
        np.testing.assert_allclose(T_starts, np.array(Tb), rtol=0, atol=1e-9)
        assert np.array_equal(a.s, b.s) and np.array_equal(a.held, b.held)
        np.testing.assert_allclose(a.T, b.T, rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.concatenate(pa), np.concatenate(pb), rtol=0, atol=1e-9)
    assert cb.worst.max() > 0                           # the band's edges were crossed: the tallies count
    for k, v in cb.summary().items():
        assert ca.summary()[k] == pytest.approx(v, rel=1e-12, abs=1e-12), k


def test_simulate_runs_a_free_fleet_in_chunks_with_the_per_tick_results(monkeypatch):
    raw = {"name": "ch", "seed": 2,
           "fleet": {"n": 500, "law": "hysteresis", "P": [1.2, 2.0], "Ts": 24.0, "delta": 2.0, "Ta": 32.0,
                     "f": [0.0026, 0.0036], "d": [0.4812, 0.5354]},
           "control": {"lock_gain": 0.005},
           # 2 h 3 min: the last chunk is short; an output row every 7 ticks
           "time": {"duration": 7380.0, "dt": 1.0, "control_step": 10.0, "output_every": 70.0,
                    "steady_after": 0.0, "engine": "events"},
           "output": {"sample_tcls": 9}}
    from tclfleet.sim import kernels
    monkeypatch.setattr(kernels, "AVAILABLE", False)        # the numpy event engine, where chunks apply
    calls = []
    real = population.FreeThermostatChunks.advance
    monkeypatch.setattr(population.FreeThermostatChunks, "advance",
                        lambda self, st, k: calls.append(k) or real(self, st, k))
    a = population.simulate(parse_scenario(raw), progress=False)
    assert calls and max(calls) == 7 and sum(calls) == 738      # chunks of 7 ticks, the last one short
    monkeypatch.setattr(population, "chunk_ticks", lambda *x: 1)
    b = population.simulate(parse_scenario(raw), progress=False)
    assert sum(calls) == 738                                     # the per-tick loop this time
    np.testing.assert_allclose(a.p_agg, b.p_agg, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(a.alpha, b.alpha)
    np.testing.assert_allclose(a.sample_T, b.sample_T, rtol=0, atol=1e-9)
    assert np.array_equal(a.sample_s, b.sample_s) and np.array_equal(a.out_t, b.out_t)
    for k, v in b.comfort.items():
        assert a.comfort[k] == pytest.approx(v, rel=1e-12, abs=1e-12), k
    assert a.metrics["events_kernel"] == b.metrics["events_kernel"] == "numpy"
