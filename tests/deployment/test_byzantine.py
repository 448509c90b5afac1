"""A Byzantine agent (authenticated: the ACL lets it gossip on its own key) against honest agents.

Pure part: W-MSR trimming and its hull guarantee on the consensus classes. Networked part: six
real honest agents (laplace gossip) and an attacker gossiping extreme/oscillating values through
the TLS router — captured without W-MSR, kept inside the honest range with it."""

from __future__ import annotations

import itertools
import threading
import time

import numpy as np
import pytest
import zenoh

from edge_agent import wire
from edge_agent.config import AgentConfig
from edge_agent.gossip import LaplaceConsensus
from edge_agent.resilient import ResilientConsensus, wmsr_keep, wmsr_step
from tclbase import keyexpr

from .conftest import FLEET, HONEST

# ----------------------------------------------------------------------------------------- pure

def test_wmsr_keep_trims_f_each_side_of_own_value():
    assert sorted(wmsr_keep(5.0, [1, 2, 5, 8, 9, 10], F=1)) == [2, 5, 8, 9]
    assert sorted(wmsr_keep(5.0, [1, 2, 5, 8, 9, 10], F=2)) == [5, 8]
    # fewer than F on a side: all of that side goes
    assert sorted(wmsr_keep(5.0, [4.0, 6.0, 7.0], F=2)) == []
    assert sorted(wmsr_keep(5.0, [4.0, 6.0, 7.0], F=0)) == [4.0, 6.0, 7.0]
    assert wmsr_keep(5.0, [float("nan"), float("inf"), 6.0], F=0) == [6.0]
    with pytest.raises(ValueError):
        wmsr_keep(1.0, [], F=-1)


def test_wmsr_step_is_a_convex_combination():
    assert wmsr_step(1.0, [0.0, 2.0, 3.0, 100.0], F=1) == pytest.approx((1.0 + 2.0 + 3.0) / 3)
    assert wmsr_step(1.0, [], F=1) == 1.0
    with pytest.raises(ValueError):
        wmsr_step(1.0, [2.0, 3.0], F=0, eps=0.5)


def _simulate(make, n_honest: int, attack, rounds: int, seed: int = 1):
    """Complete graph: n_honest honest nodes + 1 Byzantine node sending ``attack(r, receiver)``."""
    rng = np.random.default_rng(seed)
    f0 = rng.uniform(0.0029, 0.0033, n_honest)
    nodes = [make(float(v)) for v in f0]
    for r in range(1, rounds + 1):
        vals = [c.estimate for c in nodes]
        for i, c in enumerate(nodes):
            for j in range(n_honest):
                if j != i:
                    c.receive(f"h{j}", 0, r, vals[j], 1.0)
            c.receive("x", 0, r, attack(r, i), 1.0)
        for c in nodes:
            c.step(n_honest)
    return f0, np.array([c.estimate for c in nodes])


ATTACKS = {
    "extreme": lambda r, i: 1.0,                                    # 300x the honest values
    "oscillating": lambda r, i: 1.0 if r % 2 else 1e-6,
    "two-faced": lambda r, i: 1.0 if i % 2 else 1e-6,                # different value per receiver
}


@pytest.mark.parametrize("attack", ATTACKS)
def test_wmsr_stays_in_honest_hull_laplace_does_not(attack):
    a = ATTACKS[attack]
    f0, lap = _simulate(lambda v: LaplaceConsensus(v, step=0.1), 6, a, 200)
    lo, hi = f0.min(), f0.max()
    assert ((lap < lo - 1e-9) | (lap > hi + 1e-9)).any(), "the attack should pull plain averaging out"
    f0, res = _simulate(lambda v: ResilientConsensus(v, F=1), 6, a, 200)
    assert (res >= lo - 1e-12).all() and (res <= hi + 1e-12).all()
    assert res.max() - res.min() < 1e-3 * (hi - lo)        # and the honest nodes agree
    # W-MSR does not preserve the exact average (documented): only the hull is guaranteed
    assert abs(res.mean() - f0.mean()) < hi - lo


# ------------------------------------------------------------------------------------ networked

class Attacker:
    """Authenticated agent ``x``: holds its liveliness token and gossips laplace frames on its
    own key (the only key the ACL lets it use), in the round the honest agents are in."""

    def __init__(self, session, values) -> None:
        self.s = session
        self.values = values
        self.round = 0
        self.sent = 0
        self.stop = threading.Event()
        self.token = session.liveliness().declare_token(keyexpr.alive(FLEET, "x"))
        self.sub = session.declare_subscriber(keyexpr.gossip(FLEET, "*"),
                                              zenoh.handlers.Callback(self._cb, indirect=False))
        self.pub = session.declare_publisher(keyexpr.gossip(FLEET, "x"))
        self.t = threading.Thread(target=self._run, daemon=True)
        self.t.start()

    def _cb(self, sample) -> None:
        try:
            src, r, *_ = wire.decode_gossip(sample.payload.to_bytes())
        except wire.Drop:
            return
        if src != "x":
            self.round = max(self.round, r)

    def _run(self) -> None:
        for seq in itertools.count(1):
            if self.stop.wait(0.02):
                return
            y = self.values(seq)
            self.pub.put(wire.encode_gossip("x", self.round, seq, wire.GOSSIP_LAPLACE, y, 1.0, time.time()))
            self.sent += 1

    def close(self) -> None:
        self.stop.set()
        self.t.join(2)
        for o in (self.sub, self.pub, self.token):
            o.undeclare()


def _run_fleet(fleet, resilient: bool, values, seconds: float = 4.0):
    from edge_agent.worker import Worker

    f = np.linspace(0.0029, 0.0033, len(HONEST))
    w = Worker(lambda: fleet.zconfig("worker-w1"), session_mode="per_agent").start()
    xs = fleet.open("agent-x")
    atk = None
    try:
        ags = []
        for i, aid in enumerate(HONEST):
            cfg = AgentConfig(id=aid, fleet=FLEET, neighbours=[j for j in HONEST if j != aid] + ["x"], f=float(f[i]),
                              d=0.45, algorithm="laplace", laplace_step=0.1, gossip_period_s=0.05)
            # the integration point: the consensus is injected (Laplace-mode frames either way)
            ags.append(w.add_agent(cfg, consensus=ResilientConsensus(cfg.f, F=1) if resilient else None))
        atk = Attacker(xs, values)
        time.sleep(seconds)
        est = np.array([a.estimate for a in ags])
        live_x = [("x" in a.live) for a in ags]
        rx = [a.counters.get("gossip_accepted", 0) for a in ags]
        trimmed = [getattr(a.cons, "trimmed", 0) for a in ags]
        implausible = [a.counters.get("drop_implausible", 0) for a in ags]
        return f, est, live_x, rx, trimmed, atk.sent, implausible
    finally:
        if atk is not None:
            atk.close()
        w.stop()
        xs.close()


# Values inside every honest agent's plausible band ([consensus] f_band, 0.5-2x its own frequency,
# so 0.00165-0.0058 Hz for all of them) but outside the honest range: what the band cannot stop
@pytest.mark.parametrize("name, values", [("extreme", lambda s: 0.0057),
                                          ("oscillating", lambda s: 0.0057 if s % 2 else 0.0017)])
def test_byzantine_agent_networked(fleet, name, values):
    f, est, live_x, rx, _, sent, _ = _run_fleet(fleet, resilient=False, values=values)
    assert all(live_x) and sent > 50 and min(rx) > 50
    lo, hi = f.min(), f.max()
    print(f"{name} without W-MSR: honest f in [{lo:.5f}, {hi:.5f}] Hz, estimates {np.round(est, 5)}")
    assert ((est < lo) | (est > hi)).any(), "the attack should pull plain averaging outside the honest range"
    f, est, live_x, rx, trimmed, sent, _ = _run_fleet(fleet, resilient=True, values=values)
    assert all(live_x) and sent > 50 and min(rx) > 50 and min(trimmed) > 0
    print(f"{name} with W-MSR F=1: estimates {np.round(est, 6)}, spread {est.max() - est.min():.2e} Hz")
    assert (est >= lo - 1e-12).all() and (est <= hi + 1e-12).all()
    assert est.max() - est.min() < 0.05 * (hi - lo)


def test_implausible_values_are_dropped_even_without_wmsr(fleet):
    """1 Hz, 300x the fleet's frequency: outside every agent's plausible band, so each frame is
    dropped and counted (drop_implausible) and plain averaging stays in the honest range."""
    f, est, live_x, rx, _, sent, implausible = _run_fleet(fleet, resilient=False, values=lambda s: 1.0)
    assert sent > 50 and min(implausible) > 50 and min(rx) > 50
    assert (est >= f.min() - 1e-12).all() and (est <= f.max() + 1e-12).all()


def test_round_bumps_do_not_stall_wmsr():
    """A Byzantine node announcing a higher round in every frame: LaplaceConsensus restarts every
    round (no convergence); ResilientConsensus ignores round authority and still converges."""
    def run(make):
        rng = np.random.default_rng(3)
        f0 = rng.uniform(0.0029, 0.0033, 6)
        nodes = [make(float(v)) for v in f0]
        for r in range(1, 201):
            vals = [c.estimate for c in nodes]
            top = max(c.round for c in nodes)
            for i, c in enumerate(nodes):
                for j in range(6):
                    if j != i:
                        c.receive(f"h{j}", nodes[j].round, r, vals[j], 1.0)
                c.receive("x", top + 1, r, 1.0 if r % 2 else 1e-6, 1.0)
            for c in nodes:
                c.step(6)
        est = np.array([c.estimate for c in nodes])
        return f0, est
    f0, lap = run(lambda v: LaplaceConsensus(v, step=0.1))
    assert lap.max() - lap.min() > 0.1 * (f0.max() - f0.min())          # kept from converging
    f0, res = run(lambda v: ResilientConsensus(v, F=1))
    assert (res >= f0.min()).all() and (res <= f0.max()).all()
    assert res.max() - res.min() < 1e-3 * (f0.max() - f0.min())


def test_restart_keeps_value_and_sequence_order():
    c = ResilientConsensus(1.0, F=0)
    c.receive("a", 0, 1, 3.0, 1.0)
    c.step(1)
    assert c.estimate == pytest.approx(2.0)
    c.restart(c.round + 1)                      # membership change: value kept
    assert c.estimate == pytest.approx(2.0) and c.round == 1
    assert c.receive("a", 0, 5, 9.0, 1.0) is None      # a sender still in round 0 is heard
    assert c.receive("a", 0, 5, 9.0, 1.0) == "stale_seq"
    assert c.receive("a", 1, 1, 9.0, 1.0) is None      # its own restart: (1, 1) > (0, 5)
    assert c.receive("a", 0, 9, 9.0, 1.0) == "stale_seq"
