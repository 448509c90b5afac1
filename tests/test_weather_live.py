"""The weather reaches the live agents (issue 28): each agent's natural cycle follows its ambient,
the consensus follows the moving mean (dynamic average consensus through ``set_value``), and the
coordinator signs a baseline the fleet estimates itself that tracks Σ P d. Unit tests of
``set_value``'s mass conservation and of the integrated phase clock through ``tick_many``; one
small live fleet on real Zenoh over loopback."""

from __future__ import annotations

import math
import threading

import numpy as np
import pytest

from edge_agent.gossip import LaplaceConsensus, RatioConsensus
from edge_agent.law import rc_from_cycle
from edge_agent.lawpath import LawRunner, tick_many
from tclbase.schema.law import LawConfig
from tclbase.weather import WeatherSeries


# ---------------------------------------------------------------- set_value: mass conservation
def _ring_round(nodes: list[RatioConsensus], rng: np.random.Generator, drop: float) -> None:
    """One synchronous round of ratio consensus on a ring (each node hears i±1), frames lost at ``drop``."""
    n = len(nodes)
    frames = []
    for i, c in enumerate(nodes):
        seq, s, t = c.step(2)
        frames.append((f"n{i}", c.round, seq, s, t, list(c.sw)))
    for i, c in enumerate(nodes):
        for j in ((i - 1) % n, (i + 1) % n):
            if rng.random() >= drop:
                src, r, q, s, t, w = frames[j]
                c.receive(src, r, q, s, t, w or None)


@pytest.mark.parametrize("drop", [0.0, 0.3])
def test_ratio_set_value_tracks_the_mean_of_the_current_values(drop):
    rng = np.random.default_rng(1)
    vals = rng.uniform(0.0029, 0.0033, 12)
    nodes = [RatioConsensus(v, extra=[0.0, 1.0]) for v in vals]
    for _ in range(300):
        _ring_round(nodes, rng, drop)
    for k in range(5):                      # the values move while the fleet gossips
        new = vals * (1.0 + 0.05 * (k + 1)) + rng.normal(0, 1e-5, vals.size)
        for c, v in zip(nodes, new):
            c.set_value(v)
        vals = new
        for _ in range(20):
            _ring_round(nodes, rng, drop)
    for _ in range(400):
        _ring_round(nodes, rng, drop)
    est = np.array([c.estimate for c in nodes])
    assert np.allclose(est, vals.mean(), rtol=1e-9), (est, vals.mean())
    # a restart starts from the current value, not the initial one
    nodes[0].restart(nodes[0].round + 1)
    assert nodes[0].y == pytest.approx(vals[0]) and nodes[0].estimate == pytest.approx(vals[0])


def test_ratio_set_value_changes_own_mass_only_by_the_change():
    c = RatioConsensus(0.003)
    c.step(2)
    y = c.y
    c.set_value(0.0031)
    assert c.y == pytest.approx(y + 0.0001) and c.value == 0.0031
    c.set_value(0.0031)                      # no change, no mass
    assert c.y == pytest.approx(y + 0.0001)


def test_ratio_set_value_under_defences_joins_over_rounds_and_conserves_mass():
    from edge_agent.defences import Screen
    from tclbase.schema.configs import DefencesTable

    rng = np.random.default_rng(2)
    vals = rng.uniform(0.0029, 0.0033, 10)
    nodes = [RatioConsensus(v) for v in vals]
    for c in nodes:
        c.screen = Screen(DefencesTable(), 0.05)
    for _ in range(200):
        _ring_round(nodes, rng, 0.0)
    new = vals * 1.02                       # a 2 % jump: joins over several rounds, 0.1 % a round
    for c, v in zip(nodes, new):
        c.set_value(v)
    assert all(c.pending > 0 for c in nodes)
    _ring_round(nodes, rng, 0.0)
    assert all(c.pending > 0 for c in nodes)        # not all of it in one round
    for _ in range(600):
        _ring_round(nodes, rng, 0.0)
    assert all(c.pending == 0 for c in nodes)
    assert np.allclose([c.estimate for c in nodes], new.mean(), rtol=1e-9)


def test_laplace_set_value_keeps_the_sum():
    vals = np.array([0.0029, 0.0030, 0.0032, 0.0033])
    nodes = [LaplaceConsensus(v, 0.2) for v in vals]
    for c, dv in zip(nodes, [1e-4, -2e-4, 0.0, 3e-4]):
        c.set_value(c.value + dv)
    new = np.array([c.value for c in nodes])
    assert sum(c.f for c in nodes) == pytest.approx(new.sum())
    for _ in range(400):                     # lossless complete exchange: the mean of the new values
        fs = [c.f for c in nodes]
        for i, c in enumerate(nodes):
            for j, fj in enumerate(fs):
                if j != i:
                    c.receive(f"n{j}", 0, c.seq + 1 + j, fj, 1.0)
            c.step(len(nodes) - 1)
    assert np.allclose([c.f for c in nodes], new.mean(), rtol=1e-9)


# ---------------------------------------------------------------- the integrated clock in tick_many
def test_tick_many_carries_the_integrated_phase_clock_bit_for_bit():
    cfg = LawConfig(dt=1.0, samples_per_tick=2, lock_gain=0.05, phase_clock="integrated").resolved(0.45, 0.003)

    def runner(i):
        P, Ta, Ts, delta, f, d = 1.66, 32.0, 27.0, 3.0, 0.0029 + 1e-4 * i, 0.43 + 0.02 * i
        R, C = rc_from_cycle(f, d, P, Ta, Ts, delta)
        return LawRunner(P, float(R), float(C), Ta, Ts, delta, d, f, 26.0 + 0.5 * i, 0.3 * i, cfg)

    alone = [runner(i) for i in range(3)]
    grouped = [runner(i) for i in range(3)]
    cache: dict = {}
    t = 1000.0
    for k in range(200):
        f = [0.0031 * (1 + 1e-3 * math.sin(k / 20))] * 3       # a consensus frequency that moves
        for i, r in enumerate(alone):
            r.tick("desync", t, f[i], 2 * math.pi / 3, i)
        tick_many(grouped, "desync", t, f, 2 * math.pi / 3, [0, 1, 2], cache, tuple(map(id, grouped)))
        t += cfg.h
    for a, b in zip(alone, grouped):
        assert a.st.clock is not None and b.st.clock is not None
        assert a.st.clock[0] == b.st.clock[0] and a.theta == b.theta and a.T == b.T and a.s == b.s


def test_tick_many_rebuilds_its_cache_when_a_runner_moves():
    from edge_agent.law.ambient import cycling_range, set_ambient

    cfg = LawConfig(dt=1.0, samples_per_tick=2).resolved(0.45, 0.003)
    R, C = rc_from_cycle(0.003, 0.45, 1.66, 32.0, 27.0, 3.0)
    rs = [LawRunner(1.66, float(R), float(C), 32.0, 27.0, 3.0, 0.45, 0.003, 26.0, 0.1 * i, cfg) for i in range(2)]
    cache: dict = {}
    key = tuple(map(id, rs))
    tick_many(rs, "thermostat", 0.0, [0.003] * 2, 0.0, [0, 1], cache, key)
    lo, hi = cycling_range(rs[0].p.R, rs[0].p.C, rs[0].p.P, rs[0].p.Ts, rs[0].p.delta)
    set_ambient(rs[0].p, np.array([35.0]), lo, hi)
    rs[0].version += 1
    tick_many(rs, "thermostat", 2.0, [0.003] * 2, 0.0, [0, 1], cache, key)
    assert float(cache[key][0].Ta[0]) == 35.0


# ---------------------------------------------------------------- a live fleet under weather
N = 24
SPEEDUP = 50.0


def _series() -> WeatherSeries:
    """A hot afternoon's climb at three times its pace: 1.5 °C in 1,800 fleet s (36 wall s)."""
    t = np.array([0.0, 300.0, 2100.0, 4000.0])
    return WeatherSeries(t, np.array([30.0, 30.0, 31.5, 31.5]), np.zeros(4), "ramp")


@pytest.mark.timeout(120)
def test_live_fleet_follows_the_weather_and_signs_its_own_baseline(fresh_router):
    from helpers.zenoh_net import client_factory

    from coordinator.regsignal import parse_signal
    from coordinator.regulate import LiveRegulator
    from coordinator.service import Coordinator
    from coordinator.service_config import CoordinatorConfig
    from edge_agent.config import AgentConfig
    from edge_agent.fleetkeys import generate_key
    from edge_agent.worker import Worker
    from tclfleet.fleet.procs import wait_until

    client = client_factory(fresh_router)
    key = generate_key("hmac-sha256", kid="wx")
    fleet = "wxlive"
    series = _series()
    rng = np.random.default_rng(4)
    offset, scale = rng.uniform(2.5, 3.5, N), rng.uniform(0.9, 1.1, N)
    signals: list[dict] = []
    lock = threading.Lock()

    def sink(kind, rec):
        if kind == "signal":
            with lock:
                signals.append(dict(rec))

    law = LawConfig(dt=1.0, samples_per_tick=2, lock_gain=0.05, max_rate_dev=0.5, guard=True, guard_margin=0.5,
                    arc_edges="centred", phase_clock="integrated")
    w = Worker(client, session_mode="shared").start()
    coord = None
    try:
        coord = Coordinator(CoordinatorConfig(fleet=fleet, key=key, speedup=SPEEDUP, mode="sync", ttl_s=20.0,
                                              resign_every_s=0.5, baseline="fleet"), client, sink=sink,
                            regulator=LiveRegulator(parse_signal("pjm"), capacity_frac=0.1)).start()
        agents = []
        for i in range(N):
            nb = [f"a{(i + k) % N}" for k in (-2, -1, 1, 2)]
            f, d = 0.0029 + 0.0004 * i / N, 0.422 + 0.06 * ((7 * i) % N) / N
            cfg = AgentConfig(id=f"a{i}", fleet=fleet, neighbours=nb, f=f, d=d, speedup=SPEEDUP, totals=True,
                              command_key=key.secret, command_kid=key.kid, telemetry_hz=4.0, law=law,
                              weather={"series": series, "Ta_mean": 31.0, "offset": float(offset[i]),
                                       "scale": float(scale[i]), "solar": 0.0, "step_s": 10.0})
            agents.append(w.add_agent(cfg))
        assert wait_until(lambda: len(coord.view.live) == N and len(coord.view.latest) == N, 30)
        coord.set_mode("desync")
        assert wait_until(lambda: all(a.mode == "desync" for a in agents), 10)
        coord.set_mode("regulate")
        assert wait_until(lambda: all(a.mode == "regulate" for a in agents) and len(signals) > 5, 10)
        assert all(a.counters["phase_clock_integrated"] == 1 for a in agents)

        def snapshot():
            done = threading.Event()
            out = {}

            def take():   # on the scheduler thread: the agents' state is consistent there
                out["fnat"] = np.array([a.f_nat for a in agents])
                out["est"] = np.array([a.cons.estimate for a in agents])
                out["base"] = float(sum(a.cfg.P * a.d_nat for a in agents))
                out["Ta"] = np.array([a.Ta_now for a in agents])
                done.set()
            w.post(take)
            assert done.wait(5)
            return out

        anchored0 = sum(a.counters.get("f_anchored", 0) for a in agents)
        ticks0 = sum(a.counters["ticks"] for a in agents)
        rows = []
        for _ in range(12):                # 24 wall s = 1,200 fleet s of a climbing afternoon
            threading.Event().wait(2.0)
            s = snapshot()
            with lock:
                s["signed"] = signals[-1]["base"]
                s["gossip"] = signals[-1].get("base_gossip")
            rows.append(s)
        Ta0, Ta1 = rows[0]["Ta"].mean(), rows[-1]["Ta"].mean()
        assert Ta1 - Ta0 > 0.6, (Ta0, Ta1)                       # the weather really moved the fleet
        f0, f1 = rows[0]["fnat"].mean(), rows[-1]["fnat"].mean()
        assert abs(f1 / f0 - 1) > 0.01, (f0, f1)                 # and its mean natural frequency
        assert rows[-1]["base"] / rows[0]["base"] - 1 > 0.03      # and its baseline
        for s in rows:
            # consensus follows the moving mean (a weather step every 0.2 wall s, gossip every 0.05 s)
            assert np.all(np.abs(s["est"] / s["fnat"].mean() - 1) < 0.01), (s["est"], s["fnat"].mean())
            # the signed baseline tracks Σ P d now (the coordinator hears telemetry 4 times a second)
            assert abs(s["signed"] / s["base"] - 1) < 0.03, (s["signed"], s["base"])
            if s["gossip"] is not None:
                assert abs(s["gossip"] / s["base"] - 1) < 0.05, (s["gossip"], s["base"])
        assert all(a.counters["weather_steps"] > 50 for a in agents)
        quarantined = sum(a.counters.get("nbr_quarantined", 0) for a in agents)
        assert quarantined == 0, {a.id: dict(a.counters) for a in agents if a.counters.get("nbr_quarantined")}
        # the gossiped totals agree with the signed base (a few fallbacks at the start, as without weather)
        fallback, ticks = (sum(a.counters.get(k, 0) for a in agents) for k in ("reg_fallback", "reg_ticks"))
        assert fallback < 0.03 * ticks, (fallback, ticks)
        assert signals[-1]["base_src"] == "fleet"
        # the signed anchor follows the moving mean: the law is seldom held to it (at three times
        # an afternoon's pace the mean moves 0.2 % between two re-signed anchors; 0.4 % is the tolerance)
        anchored = sum(a.counters.get("f_anchored", 0) for a in agents) - anchored0
        assert anchored < 0.03 * (sum(a.counters["ticks"] for a in agents) - ticks0), anchored
    finally:
        if coord is not None:
            coord.stop()
        w.stop()


# ---------------------------------------------------------------- the coordinator's estimates
def test_fleet_reference_is_the_mean_of_current_frequencies_without_outliers():
    from coordinator.baseline import fleet_power, reference_frequency
    from coordinator.fleet_view import FleetView

    rng = np.random.default_rng(3)
    fn = 0.0022 + 0.0008 * rng.beta(5, 1.5, 200)            # skewed, as under weather
    v = FleetView(live={f"a{i}" for i in range(201)})
    for i, f in enumerate(fn):
        v.info[f"a{i}"] = {"P": 1.66, "d": 0.45, "fnat": 0.0031}       # the hellos: the design point
        v.latest[f"a{i}"] = {"fnat": float(f), "dnat": 0.5 + 0.001 * i, "Prated": 1.66, "base": 200.0}
    v.info["a200"] = {"P": 1.66, "d": 0.45, "fnat": 0.0031}
    v.latest["a200"] = {"fnat": 0.03, "dnat": 0.5, "Prated": 1.66}         # one liar announcing 10x
    assert reference_frequency(v, "fleet") == pytest.approx(fn.mean(), rel=1e-12)
    assert abs(reference_frequency(v, "hellos") - 0.0031) < 1e-12
    base, rated = fleet_power(v, "fleet")
    assert base == pytest.approx(1.66 * (sum(0.5 + 0.001 * i for i in range(200)) + 0.5))
    assert rated == pytest.approx(1.66 * 201)
    assert fleet_power(v, "gossip")[0] == pytest.approx(200.0)
    assert fleet_power(v, "hellos")[0] == pytest.approx(1.66 * 0.45 * 201)


def test_the_shipped_live_afternoon_is_2000_agents_on_4_hosts_under_loss_and_a_partition():
    """``fleet_weather_hosts.toml`` (issue 28's live target, run at full size by
    ``benchmarks/bench_scenarios.py``): the faults lie inside the scored hour, and its settings keep
    the far side of the cut on its slots and phases through the cut (commands outlive it, the
    coordinator holds its slots)."""
    from pathlib import Path

    from tclfleet.fleet.scenario import load_fleet_scenario

    sc = load_fleet_scenario(Path(__file__).resolve().parents[1] / "tclfleet" / "scenarios" / "fleet_weather_hosts.toml")
    assert sc.n == 2000 and sc.hosts.count == 4 and sc.transport == "host" and sc.hosting == "shared"
    assert sc.weather is not None and sc.regulation is not None
    assert sc.checkers.regulation_min_composite == pytest.approx(0.93)
    assert {"regulation", "comfort", "command_safety", "liveness", "accounting"} <= set(sc.checkers.enabled)
    faults = {f.fault: f for f in sc.nemesis}
    assert set(faults) == {"net_loss", "net_partition"}
    reg = next(p.t_s for p in sc.phases if p.mode == "regulate")
    assert all(reg < f.t_s and f.t_s + f.duration_s < sc.duration_s for f in sc.nemesis)   # inside the scored hour
    cut = faults["net_partition"].duration_s
    assert sc.ttl_s > cut and sc.slot_hold_s > cut * sc.speedup      # wall s / fleet s
    assert sc.law.max_rate_dev == pytest.approx(0.2) and sc.law.cycle_factor == pytest.approx(1.25)
