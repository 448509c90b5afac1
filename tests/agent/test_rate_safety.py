"""Rate safety: a device never switches faster than its minimum ON / OFF times or its maximum
cycles per hour, whatever the modes, consensus frequencies, phases or duty offsets it is given;
gossip that would pull the consensus frequency out of the plausible band is dropped and counted.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from agent_helpers import wait_for
from helpers.zenoh_net import client_factory
from hypothesis import given, settings
from hypothesis import strategies as st

from edge_agent import wire
from edge_agent.config import AgentConfig
from edge_agent.gossip import RatioConsensus
from edge_agent.law import LawConfig
from edge_agent.law.thermal import rc_from_cycle
from edge_agent.lawpath import LawRunner
from tclbase import keyexpr
from tclbase.errors import ConfigError
from tclbase.modes import MODES
from tclbase.zsession import open_session

MIN_ON, MIN_OFF, MAX_CPH = 30.0, 20.0, 40.0        # 40 cycles/h: switch-ONs >= 90 s apart


def runs(s: np.ndarray) -> list[tuple[int, int, int]]:
    """(state, start, length) of every run of ``s`` bounded by switches on both sides."""
    edges = np.flatnonzero(np.diff(s)) + 1
    return [(int(s[a]), int(a), int(b - a)) for a, b in zip(edges[:-1], edges[1:])]


tick = st.tuples(st.sampled_from(MODES), st.floats(1e-5, 2.0),          # mode, consensus frequency (Hz)
                 st.floats(0, 2 * math.pi), st.integers(0, 50),            # alpha, slot
                 st.floats(-1.0, 1.0), st.integers(1, 6))                  # duty offset, ticks held


@settings(max_examples=60, deadline=None)
@given(st.lists(tick, min_size=5, max_size=40), st.floats(24.0, 30.0), st.floats(0, 2 * math.pi))
def test_no_command_or_gossip_drives_the_switch_past_its_protection(plan, T0, theta0):
    cfg = LawConfig(dt=1.0, samples_per_tick=2, min_on=MIN_ON, min_off=MIN_OFF, max_cycles_per_hour=MAX_CPH,
                    guard=True, guard_margin=0.5, lock_gain=0.05, max_rate_dev=0.5)
    f, d, P = 0.0031, 0.45, 1.66
    R, C = rc_from_cycle(f, d, P, 32.0, 27.0, 3.0)
    r = LawRunner(P, float(R), float(C), 32.0, 27.0, 3.0, d, f, T0, theta0, cfg)
    out, t = [], 0.0
    for mode, fc, alpha, slot, dd, hold in plan:
        for _ in range(hold * 10):
            out.append(r.tick(mode, t, fc, alpha, slot, lambda up, down, dd=dd: dd))
            t += cfg.h
    s = np.concatenate(out)
    on_min, off_min = cfg.lockout_samples()
    assert off_min == 90 - 30                           # the cycle limit lengthened the OFF lock-out
    for state, _, n in runs(s):
        assert n >= (on_min if state == 1 else off_min), (state, n)
    starts = np.flatnonzero(np.diff(s) == 1) + 1
    assert np.all(np.diff(starts) >= 3600.0 / MAX_CPH)  # never more than 40 switch-ONs in any hour


def test_thermostat_taking_over_keeps_the_lockout():
    """A command expires while the compressor has just started: the thermostat may not stop it."""
    cfg = LawConfig(dt=1.0, samples_per_tick=2, min_on=60.0, min_off=60.0)
    f, d, P = 0.0031, 0.45, 1.66
    R, C = rc_from_cycle(f, d, P, 32.0, 27.0, 3.0)
    r = LawRunner(P, float(R), float(C), 32.0, 27.0, 3.0, d, f, 25.4, 0.0, cfg)   # cold: the thermostat wants OFF
    r.st.s[0], r.st.held[0] = 1, 4                     # switched ON 4 s ago by the law
    s = np.concatenate([r.tick("thermostat", 2.0 * k, f, 0.0, 0) for k in range(40)])
    assert s[:56].all() and not s[56:].any()            # held ON to 60 s, then OFF
    assert r.lockouts == 28                             # every tick the protection bound, counted


def test_ratio_consensus_drops_mass_outside_the_band():
    c = RatioConsensus(0.003)
    c.band = (0.0015, 0.006)
    assert c.receive("n", 0, 1, 0.001, 0.3) is None               # 0.0033 Hz: plausible
    assert c.receive("n", 0, 2, 0.001 + 5.0, 0.6) == "implausible"  # +5 Hz·weight: a hostile pull
    assert c.receive("n", 0, 2, 0.0015, 0.3 + 1e-9) == "implausible"  # y mass without z mass
    assert c.receive("n", 7, 1, 100.0, 1.0) == "implausible" and c.round == 0   # cannot even restart
    assert c.receive("n", 0, 3, 0.0015, 0.45) is None             # 0.0033 Hz again
    c.step(1)
    assert 0.0015 <= c.estimate <= 0.006


def test_f_band_is_validated():
    with pytest.raises(ConfigError, match="f_band"):
        AgentConfig(id="x", f_band=(1.5, 2.0))
    with pytest.raises(ConfigError, match="f_band"):
        AgentConfig(id="x", f_band=(0.5,))
    with pytest.raises(ValueError, match="max_cycles_per_hour"):
        LawConfig(max_cycles_per_hour=-1).validate()


@pytest.mark.timeout(60)
def test_hostile_neighbour_cannot_pull_the_consensus_frequency(router, worker_factory):
    fleet = "band"
    w = worker_factory(router, "shared")
    a = w.add_agent(AgentConfig(id="me", fleet=fleet, neighbours=["evil"], f=0.0031, speedup=50.0,
                                gossip_period_s=0.05))
    zs = open_session(client_factory(router))
    try:
        tok = zs.liveliness().declare_token(keyexpr.alive(fleet, "evil"))
        assert wait_for(lambda: "evil" in a.live, 10.0)
        pub = zs.declare_publisher(keyexpr.gossip(fleet, "evil"))
        rnd = a.cons.round
        for q in range(1, 41):       # running sums that add mass at 10 Hz: 3,000x the fleet's frequency
            pub.put(wire.encode_gossip("evil", rnd, q, 0, 10.0 * 0.5 * q, 0.5 * q, time.time()))
            time.sleep(0.01)
        # every one is refused as implausible and none absorbed (not a violation: a frame outside
        # the band never moves the estimate, and honest catch-ups produce a few)
        assert wait_for(lambda: a.counters.get("drop_implausible", 0) >= 35, 10.0), dict(a.counters)
        assert not a.counters.get("nbr_quarantined")
        time.sleep(0.3)
        assert abs(a.cons.estimate - 0.0031) < 1e-9 and a.law_frequency() == a.cons.estimate
        assert not a.counters.get("gossip_accepted")
        tok.undeclare()
    finally:
        zs.close()
