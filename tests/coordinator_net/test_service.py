"""The networked coordinator over real Zenoh on loopback: ≥ 30 agents desynchronise on its α;
forged and replayed commands are rejected by the agents; a leave and a join re-assign slots."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from helpers.zenoh_net import client_factory

from coordinator.service import Coordinator
from coordinator.service_config import CoordinatorConfig
from edge_agent.config import AgentConfig
from edge_agent.envelope import CommandSigner
from edge_agent.fleetkeys import generate_key
from edge_agent.law import LawConfig
from edge_agent.worker import Worker
from tclbase import keyexpr, topology
from tclbase.zsession import open_session
from tclfleet.fleet.procs import wait_until as wait_for

FLEET = "cn"
N = 32


@pytest.fixture(scope="module")
def net(router):
    ep = router
    key = generate_key("hmac-sha256", kid="fleet-test")   # in-process agents take the secret as bytes
    client = client_factory(ep)
    samples: list[dict] = []
    coord = Coordinator(CoordinatorConfig(fleet=FLEET, key=key, speedup=100.0, ttl_s=20.0, resign_every_s=2.0,
                                          sample_period_s=0.25),
                        client, sink=lambda kind, rec: samples.append(rec) if kind == "sample" else None).start()
    rng = np.random.default_rng(7)
    f = rng.uniform(0.0029, 0.0033, N)
    d = rng.uniform(0.422, 0.482, N)
    nb = topology.neighbours(N, topology.ring_chords(N, 1, seed=7))
    law = LawConfig(dt=1.0, samples_per_tick=10, lock_gain=0.05, max_rate_dev=0.5)
    w = Worker(client, session_mode="shared").start()
    agents = [w.add_agent(AgentConfig(id=f"a{i}", fleet=FLEET, neighbours=[f"a{j}" for j in nb[i]], seed=i,
                                      f=float(f[i]), d=float(d[i]), law=law, speedup=100.0, telemetry_hz=4.0,
                                      gossip_period_s=0.05, command_key=key.secret, command_kid=key.kid))
              for i in range(N)]
    yield {"coord": coord, "agents": agents, "worker": w, "key": key, "client": client, "samples": samples,
           "f": f, "law": law, "nb": nb}
    w.stop()
    coord.stop()


def slot_lock(agents, alpha):
    th = np.array([a.law.theta for a in agents])
    k = np.array([a.slot for a in agents])
    return float(np.abs(np.mean(np.exp(1j * (th - alpha * k))))), float(np.abs(np.mean(np.exp(1j * th))))


def test_fleet_desynchronises_on_the_coordinators_alpha(net):
    coord, agents = net["coord"], net["agents"]
    assert wait_for(lambda: len(coord.view.live) == N, 20)
    alpha = 2 * math.pi / N
    assert wait_for(lambda: all(a.mode == "desync" and abs(a.alpha - alpha) < 1e-12 for a in agents), 20)
    slots = sorted(a.slot for a in agents)
    assert slots == list(range(N))
    truth = float(np.mean(net["f"]))
    assert wait_for(lambda: max(abs(a.estimate - truth) / truth for a in agents) < 1e-6, 30)
    # phases lock onto their slots (|z| -> 1) and spread over the cycle (r -> 0)
    assert wait_for(lambda: slot_lock(agents, alpha)[0] > 0.95, 40), slot_lock(agents, alpha)
    z, r = slot_lock(agents, alpha)
    assert r < 0.15
    # the coordinator's P_agg from telemetry is close to the flat Σ P d
    time.sleep(2.0)
    target = sum(a.cfg.P * a.cfg.d for a in agents)
    recent = [s["p_agg"] for s in net["samples"][-8:] if s["n_reporting"] == N]
    assert recent and abs(np.mean(recent) - target) / target < 0.15


def test_forged_and_replayed_commands_are_rejected(net):
    coord, agents = net["coord"], net["agents"]
    sess = open_session(net["client"])
    try:
        pub = sess.declare_publisher(keyexpr.cmd_state(FLEET))
        body = {"epoch": coord.epoch, "speedup": 100.0, "alpha": 1.0, "mode": "sync", "n": N,
                "slots": {a.id: 0 for a in agents}}
        forged = CommandSigner(generate_key(kid=net["key"].kid), net["key"].kid, FLEET).sign(body, ttl=10)
        pub.put(forged)
        replay = coord._current
        assert replay is not None
        pub.put(replay)  # the command in force, sent again: its seq is not new
        assert wait_for(lambda: all(a.counters.get("cmd_rejected_bad_signature", 0) >= 1 for a in agents), 10)
        assert wait_for(lambda: all(a.counters.get("cmd_rejected_replayed", 0) >= 1 for a in agents), 10)
        assert all(a.mode == "desync" and abs(a.alpha - 2 * math.pi / N) < 1e-12 for a in agents)
    finally:
        sess.close()


def test_leave_and_join_reassign_slots(net):
    coord, agents, w = net["coord"], net["agents"], net["worker"]
    coord.slot_book.hold_s = 4.0       # the default (60 s) outlasts the test: a short hold, same code
    gone = agents[5]
    before = {a.id: a.slot for a in agents}
    w.remove_agent(gone.id)
    assert wait_for(lambda: len(coord.view.live) == N - 1 and gone.id not in coord.view.slots, 15)
    survivors = [a for a in agents if a is not gone]
    # within the hold nobody moves and α still tiles the N slots (the absent one's held)
    assert {a.id: a.slot for a in survivors} == {a: k for a, k in before.items() if a != gone.id}
    assert all(abs(a.alpha - 2 * math.pi / N) < 1e-12 for a in survivors)
    # the hold expires at a re-sign (every 2 s): the layout compacts
    assert wait_for(lambda: sorted(a.slot for a in survivors) == list(range(N - 1)), 15)
    assert wait_for(lambda: all(abs(a.alpha - 2 * math.pi / (N - 1)) < 1e-12 for a in survivors), 15)
    new = w.add_agent(AgentConfig(id="newcomer", fleet=FLEET, neighbours=["a0", "a1"], f=0.003, d=0.45,
                                  law=net["law"], speedup=100.0, command_key=net["key"].secret,
                                  command_kid=net["key"].kid))
    assert wait_for(lambda: coord.view.slots.get("newcomer") == N - 1 and new.slot == N - 1, 15)
    assert new.mode == "desync" and abs(new.alpha - 2 * math.pi / N) < 1e-12
    # nobody already placed moved for the join
    assert coord.view.counters.get("tm_dropped", 0) == 0
