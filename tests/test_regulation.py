"""Regulation: the duty channel, compressor lock-out and flexibility of the law, and the simulator host.

The law is checked on full per-sample histories (the lock-out is never broken, the event engine
equals the sample-by-sample reference under duty changes); the host on a real PJM hour against
the issue's targets and against the two baselines on the same fleet and hour.
"""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest

from edge_agent.law import (
    LawConfig,
    TCLParams,
    TCLState,
    base_orbit,
    da_tick,
    flexibility,
    natural_cycle,
    rc_from_cycle,
    regulation_state,
    set_duty,
    step_decay,
    time_constant,
)
from edge_agent.law.regulation import allocate, signed_fill_level, signed_fill_level_grid
from edge_agent.law.state import start_anchored_arcs
from edge_agent.law.tick import da_tick_events
from tclfleet.cli import main as cli
from tclfleet.sim.population import balanced_slots
from tclfleet.sim.regulate import Signal, SignalError, load_raw, parse_signal, read_signal_csv, regulate

SCENARIO = "tclfleet/scenarios/regulation_case1.toml"


def fleet(n: int, seed: int = 3) -> TCLParams:
    rng = np.random.default_rng(seed)
    f, d, P = rng.uniform(0.0029, 0.0033, n), rng.uniform(0.422, 0.482, n), np.full(n, 1.66)
    R, C = rc_from_cycle(f, d, P, 32.0, 27.0, 3.0)
    return TCLParams(P=P, R=R, C=C, Ta=np.full(n, 32.0), Ts=np.full(n, 27.0), delta=np.full(n, 3.0), d=d, f_nat=f)


def test_base_orbit_is_the_natural_cycle_at_own_duty_and_frequency():
    p = fleet(50)
    T_hi, T_lo = base_orbit(p.d, p.f_nat, p.P, p.R, p.C, p.Ta)
    np.testing.assert_allclose(T_hi, p.Tmax, atol=1e-9)
    np.testing.assert_allclose(T_lo, p.Tmin, atol=1e-9)
    f, d = natural_cycle(p.R, p.C, p.P, p.Ta, p.Ts, p.delta)
    np.testing.assert_allclose(d, p.d, rtol=1e-9)
    # more duty: a colder orbit; a faster cycle: a smaller swing around the same place
    hi2, lo2 = base_orbit(p.d + 0.02, p.f_nat, p.P, p.R, p.C, p.Ta)
    assert np.all(hi2 < T_hi) and np.all(lo2 < T_lo)
    hi3, lo3 = base_orbit(p.d, 1.25 * p.f_nat, p.P, p.R, p.C, p.Ta)
    assert np.all(hi3 - lo3 < T_hi - T_lo)


def test_flexibility_at_the_envelope_is_the_duty_that_holds_the_orbit_there():
    p = fleet(20)
    T_hi, T_lo = base_orbit(p.d, p.f_nat, p.P, p.R, p.C, p.Ta)
    tau = time_constant(p.R, p.C)
    floor, ceil = p.Tmin - 0.4, p.Tmax + 0.4
    x_floor = floor - T_lo                    # the orbit's coldest point sits on the floor
    up, down = flexibility(p.d, x_floor, T_hi, T_lo, p.P, p.R, tau, ceil, floor, 600.0, 0.05, 0.95)
    np.testing.assert_allclose(up, (T_lo - floor) / (p.P * p.R), rtol=1e-9)   # the static bound
    hi_at, lo_at = base_orbit(p.d + up, p.f_nat, p.P, p.R, p.C, p.Ta)
    assert np.all(np.abs(lo_at - floor) < 0.05)   # steady orbit at that duty stays ~on the envelope
    up0, _ = flexibility(p.d, 0.0, T_hi, T_lo, p.P, p.R, tau, ceil, floor, 600.0, 0.05, 0.95)
    assert np.all(up0 > up)       # from the base orbit a finite hold allows more than forever
    up_c, _ = flexibility(p.d, 0.0, T_hi, T_lo, p.P, p.R, tau, ceil, floor, 600.0, 0.05, p.d + 0.01)
    assert np.all(up_c <= 0.01 + 1e-12)   # lock-out limits bind


def test_allocation_water_filling_and_proportional():
    P = np.array([1.0, 1.0, 2.0])
    cap = np.array([0.01, 0.05, 0.05])
    lam = signed_fill_level(0.1, P, -cap, cap)
    assert np.isclose(P @ np.minimum(lam, cap), 0.1)
    assert np.isclose(lam, 0.03)
    assert signed_fill_level(10.0, P, -cap, cap) == 0.05 and abs(signed_fill_level(0.0, P, -cap, cap)) < 1e-15
    assert np.isclose(signed_fill_level(-0.1, P, -cap, cap), -0.03)
    levels = np.concatenate((-np.linspace(0.05, 0.005, 10), np.linspace(0.005, 0.05, 10)))
    sums = [P @ np.clip(g, -cap, cap) for g in levels]
    lam_g = signed_fill_level_grid(0.1, levels, sums)
    assert P @ np.minimum(lam_g, cap) <= 0.1 + 1e-12 and abs(lam_g - lam) < 0.005
    dd, rho = allocate(-0.05, 1.0, 0.2, cap, cap)
    assert rho == 0.25 and np.allclose(dd, -0.25 * cap)


def _S(lam, P, lo, hi):
    return float(P @ np.clip(lam, lo, hi))


def test_signed_fill_meets_a_request_the_lockout_clip_already_shifts():
    """TCLs whose own duty lies above d_max run below their baseline at Δd = 0 (up < 0): the signed
    level makes that up with the others, at r = 0 and on both sides, and equals plain water
    filling when nobody is clipped."""
    rng = np.random.default_rng(11)
    n = 300
    P = rng.uniform(1.0, 3.0, n)
    d = rng.uniform(0.4, 0.8, n)
    d_max, d_min = np.full(n, 0.7), np.full(n, 0.2)
    up_c, down_c = rng.uniform(0.0, 0.08, n), rng.uniform(0.0, 0.08, n)
    T = np.zeros(n)   # flexibility from its pieces: comfort bounds given as the static ones
    up, down = flexibility(d, T, T - down_c * P, T + up_c * P, P, np.ones(n), np.ones(n), 0.0, 0.0, np.inf,
                           d_min, d_max)
    clipped = d > d_max
    assert np.all(up[clipped] < 0) and np.allclose(up[clipped], (d_max - d)[clipped])
    assert np.all(-down <= up + 1e-15)
    np.testing.assert_allclose(np.clip(0.0, -down, up), np.clip(d, d_min, d_max) - d, atol=1e-15)
    assert _S(0.0, P, -down, up) < 0                     # the fleet's shift at λ = 0
    for req in (0.0, 3.0, -3.0, 0.5 * _S(0.0, P, -down, up)):
        lam = signed_fill_level(req, P, -down, up)
        assert abs(_S(lam, P, -down, up) - req) < 1e-9, req
    assert signed_fill_level(1e6, P, -down, up) == up.max()
    assert signed_fill_level(-1e6, P, -down, up) == -down.max()
    # nobody clipped: the one-sided water filling Σ P min(λ, up) = request
    ok = ~clipped & (d > d_min)
    lam = signed_fill_level(2.0, P[ok], -down[ok], up[ok])
    assert abs(P[ok] @ np.minimum(lam, up[ok]) - 2.0) < 1e-9
    # the gossiped grid lands within one grid step of the exact level, at every request
    from edge_agent.agent_regulation import SIGNED_GRID
    sums = [_S(g, P, -down, up) for g in SIGNED_GRID]
    for req in np.linspace(sums[0] - 1, sums[-1] + 1, 41):
        lam_g = signed_fill_level_grid(float(req), SIGNED_GRID, sums)
        lam = signed_fill_level(float(req), P, -down, up)
        k = np.searchsorted(SIGNED_GRID, lam)
        step = SIGNED_GRID[min(k, len(SIGNED_GRID) - 1)] - SIGNED_GRID[max(k - 1, 0)]
        assert abs(lam_g - np.clip(lam, SIGNED_GRID[0], SIGNED_GRID[-1])) <= step + 1e-12


@pytest.mark.parametrize("edges", ["retreat", "centred"])
def test_event_engine_equals_reference_under_duty_changes_and_lockout(edges):
    n = 200
    p = fleet(n, seed=5)
    rng = np.random.default_rng(8)
    cfg = LawConfig(dt=1.0, samples_per_tick=10, min_on=60.0, min_off=60.0, arc_edges=edges, cycle_factor=1.25)
    a = TCLState(T=rng.uniform(p.Tmin, p.Tmax), s=np.zeros(n), theta=rng.uniform(0, 2 * np.pi, n), f=p.f_nat.copy(),
                 duty=p.d.copy(), arc=start_anchored_arcs(p.d))
    b = a.copy()
    ld = -cfg.dt / time_constant(p.R, p.C)
    dm, dec = np.exp(cfg.samples_per_tick * ld), step_decay(cfg.dt, p.R, p.C)
    k = balanced_slots(p.d)
    for i in range(1500):
        fm = np.full(n, p.f_nat.mean())
        a.f, b.f = fm.copy(), fm.copy()
        dd = 0.04 * np.sin(i / 9.0) * rng.uniform(0.5, 1.0, n)
        set_duty(p, a, dd, cfg)
        set_duty(p, b, dd, cfg)
        pa = da_tick(p, a, i * 10.0, k, 2 * np.pi / n, cfg, dec).astype(float) @ p.P
        pb = da_tick_events(p, b, i * 10.0, k, 2 * np.pi / n, cfg, ld, dm)
        assert np.array_equal(a.s, b.s) and np.array_equal(a.held, b.held), i
        assert np.array_equal(a.lockouts, b.lockouts), i
        np.testing.assert_allclose(pa, pb)
        np.testing.assert_allclose(a.T, b.T, atol=1e-9)


def test_lockout_is_never_broken_on_a_full_history_and_binds_when_asked():
    """Sample-level history: every completed ON and OFF run lasts at least min_on / min_off, even
    under a hostile duty command that flips every tick; the lock-out is counted when it binds."""
    n = 60
    p = fleet(n, seed=9)
    rng = np.random.default_rng(1)
    cfg = LawConfig(dt=1.0, samples_per_tick=10, min_on=60.0, min_off=45.0)
    st = TCLState(T=rng.uniform(p.Tmin, p.Tmax), s=np.zeros(n), theta=rng.uniform(0, 2 * np.pi, n), f=p.f_nat.copy())
    hist = []
    for i in range(2000):
        set_duty(p, st, np.full(n, 0.3 if i % 2 else -0.3), cfg)   # chatter on purpose
        hist.append(da_tick(p, st, i * 10.0, np.arange(n), 2 * np.pi / n, cfg))
    s = np.concatenate(hist)            # (samples, n)
    for i in range(n):
        edges = np.nonzero(np.diff(s[:, i]))[0] + 1
        runs = np.diff(edges)
        states = s[edges[:-1], i]
        assert runs.size > 5
        assert np.all(runs[states == 1] >= 60) and np.all(runs[states == 0] >= 45)
    assert st.lockouts.sum() > 0


def test_unregulated_law_is_unchanged_by_the_duty_channel():
    """With no duty command and no lock-out the tick is the paper's (golden vectors pin it too)."""
    n = 30
    p = fleet(n, seed=2)
    cfg = LawConfig(min_on=0.0, min_off=0.0)
    a = TCLState(T=np.full(n, 27.0), s=np.zeros(n), theta=np.linspace(0, 6, n), f=p.f_nat.copy())
    b = a.copy()
    b.duty = p.d.copy()
    for i in range(100):
        sa = da_tick(p, a, i * 10.0, np.arange(n), 0.1, cfg)
        sb = da_tick(p, b, i * 10.0, np.arange(n), 0.1, cfg)
        assert np.array_equal(sa, sb)


def test_regulation_state_reports_room_from_state_of_charge():
    p = fleet(40, seed=4)
    cfg = LawConfig(min_on=60.0, min_off=60.0)
    st = TCLState(T=np.full(40, 27.0), s=np.ones(40), theta=np.zeros(40), f=p.f_nat.copy(), held=np.full(40, 30))
    up_warm, down_warm, x_warm = regulation_state(p, TCLState(T=np.full(40, 28.4), s=np.ones(40), theta=np.zeros(40),
                                                              f=p.f_nat.copy(), held=np.full(40, 30)), cfg)
    up, down, x = regulation_state(p, st, cfg)
    assert np.all(x_warm > x)
    assert np.all(up_warm >= up) and np.all(down_warm <= down)   # warmer: more room to cool, less to shed


def test_balanced_slots_spread_both_arc_edges():
    rng = np.random.default_rng(0)
    d = rng.uniform(0.422, 0.482, 1000)
    k = balanced_slots(d)
    assert sorted(k) == list(range(1000))
    n = d.size

    def worst_swing(k):
        # arcs start at slot phase (start = −k), end d·N later; ON count over one cycle
        start = (-k) % n
        grid = np.arange(0, n, 0.25)
        on = ((grid[None, :] - start[:, None]) % n) < n * d[:, None]
        c = on.sum(0)
        return c.max() - c.min(), c.std()

    swing, std = worst_swing(k)
    swing_r, std_r = worst_swing(rng.permutation(n))
    assert swing <= 8 and std < 1.5          # measured: 7 devices, std 1.1 (random slots: 20, 3.5)
    assert std_r > 2.5 * std and swing_r > 2 * swing
    assert worst_swing(np.argsort(np.argsort(d)))[1] > 10 * std   # slots in duty order: the worst


def test_signal_specs_and_bad_files(tmp_path):
    s = parse_signal("pjm:2017-08-02:21")
    assert s.r.size == 1800 and s.label == "pjm:2017-08-02:21" and np.all(np.abs(s.r) <= 1)
    with pytest.raises(SignalError, match="not shipped"):
        parse_signal("pjm:2017-08-03:17")
    with pytest.raises(SignalError, match="hour 9"):
        parse_signal("pjm:2017-08-01:9")
    bad = tmp_path / "bad.csv"
    bad.write_text("t_s,r\n0,0.5\n2,1.5\n")
    with pytest.raises(SignalError, match="line 3, field 'r'"):
        read_signal_csv(bad)
    bad.write_text("0,0.5\n2,0.1\n1,0.2\n")
    with pytest.raises(SignalError, match="does not increase"):
        read_signal_csv(bad)
    good = tmp_path / "sig.csv"
    good.write_text("t_s,r\n" + "".join(f"{2 * i},{np.sin(i / 30):.4f}\n" for i in range(200)))
    g = read_signal_csv(good)
    assert g.duration == 400.0 and g.at(3.0) == g.r[1]


def test_case1_regulation_hour_meets_the_targets_and_beats_both_baselines():
    """N = 1000 Case 1 fleet, PJM 2017-08-01 17:00, capacity 10 % of Σ P d (issue targets)."""
    raw = load_raw(SCENARIO)
    sig = parse_signal("pjm:2017-08-01:17")
    res = {m: regulate(raw, sig, m) for m in ("tclfleet", "alpha", "setpoint")}
    m = res["tclfleet"].metrics
    assert m["n"] == 1000 and m["capacity_frac"] == pytest.approx(0.1)
    assert m["composite"] >= 0.95, m
    assert m["comfort_violation_tcl_min"] == 0.0
    assert m["switch_ratio"] <= 1.5
    assert m["lockout_violations"] == 0 and m["shortest_on_s"] >= m["min_on_s"] == 60.0
    assert m["shortest_off_s"] >= m["min_off_s"]
    assert res["alpha"].metrics["composite"] < 0.75 and res["setpoint"].metrics["composite"] < 0.75
    # the classic set-point broadcast synchronises: its response swings far beyond the capacity
    assert np.abs(res["setpoint"].response).max() > 2.0 > np.abs(res["tclfleet"].response).max()


def test_regulation_cli_writes_the_run_folder_and_rejects_bad_input(tmp_path, capsys):
    out = tmp_path / "run"
    sc = tmp_path / "small.toml"
    raw = load_raw(SCENARIO)
    text = open(SCENARIO).read().replace("n = 1000", "n = 200").replace("start = 7200", "start = 3600")
    sc.write_text(text)
    assert cli(["regulate", str(sc), "--signal", "pjm:2017-08-01:20", "--method", "tclfleet", "-o", str(out),
                "--no-progress"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert {"composite", "accuracy", "delay", "precision", "methods"} <= set(metrics)
    assert set(metrics["methods"]) == {"tclfleet"}
    for f in ("regulation.png", "temperatures.png", "response.csv", "scores.md"):
        assert (out / f).stat().st_size > 0
    assert cli(["regulate", str(sc), "--signal", "pjm:2017-08-01:20", "-o", str(out)]) == 2   # exists
    assert "exists" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    raw2 = copy.deepcopy(raw)
    bad.write_text(text.replace("capacity = 0.1 ", "capacity = 1.5 "))
    assert cli(["regulate", str(bad), "-o", str(tmp_path / "x")]) == 2
    assert "regulation.capacity" in capsys.readouterr().err
    assert cli(["regulate", str(sc), "--signal", "pjm:bad", "-o", str(tmp_path / "y")]) == 2
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()
    del raw2


def test_signal_outside_range_at_runtime_is_not_accepted():
    with pytest.raises(SignalError):
        Signal(np.array([0.0, 2.0]), np.array([0.0, 2.0]), "x").window(10.0, 5.0)


def test_the_delay_calculator_gets_the_slot_permutation_the_run_simulates(monkeypatch):
    """With ``slots = "random"`` the α method's delay calculator must map α to power for the very
    permutation the simulator lays out (one rule, ``population.initial_state``): it used to draw
    its own from a fresh generator, a different layout (issue 27)."""
    import coordinator.delay_calculator as dc

    seen = {}
    real = dc.DelayCalculator

    def spy(P, d, k=None, **kw):
        seen["k"] = np.array(k)
        return real(P, d, k=k, **kw)

    monkeypatch.setattr(dc, "DelayCalculator", spy)
    raw = load_raw(SCENARIO)
    raw["fleet"]["n"], raw["regulation"]["start"] = 60, 600
    raw.setdefault("control", {})["slots"] = "random"
    r = regulate(raw, parse_signal("pjm:2017-08-01:17"), "alpha")
    assert sorted(seen["k"]) == list(range(60)) and not np.array_equal(seen["k"], np.arange(60))
    np.testing.assert_array_equal(seen["k"], r.sim.slots)
