"""A shared-session worker declares one Zenoh subscriber per key and authenticates a command once.

Twenty agents on one session: the fleet-wide keys (``ctl``, ``cmd/state``) and the gossip key of
a neighbour several of them listen to are each one subscriber, every agent still receives every
frame, and a command whose body lists all slots is checked cryptographically once for the worker
while every agent judges its time window and replays on its own.
"""

from __future__ import annotations

import math
import time

import pytest
import zenoh
from agent_helpers import fleet_configs, max_rel_err, wait_for
from helpers.zenoh_net import client_factory

from edge_agent.envelope import CommandSigner
from tclbase import keyexpr
from tclbase.zsession import open_session

FLEET = "fan"
KEY = bytes(range(7, 39))


@pytest.mark.timeout(120)
def test_shared_worker_one_subscriber_per_key_and_one_authentication(router, worker_factory):
    n = 20
    cfgs, f, _ = fleet_configs(n, fleet=FLEET, gossip_period_s=0.05, command_key=KEY, command_kid="k1",
                               initial_mode="free")
    zs = open_session(client_factory(router))
    signer = CommandSigner(KEY, "k1", FLEET)
    body = {"epoch": time.time(), "speedup": 100.0, "alpha": math.pi / 5, "mode": "desync", "n": n,
            "slots": {c.id: i for i, c in enumerate(cfgs)}}
    current = signer.sign(body, ttl=60.0)
    queries = []

    def serve(query):
        queries.append(1)
        query.reply(keyexpr.cmd_current(FLEET), current)
    qbl = zs.declare_queryable(keyexpr.cmd_current(FLEET), zenoh.handlers.Callback(serve, indirect=False))
    try:
        w = worker_factory(router, "shared")
        agents = [w.add_agent(c) for c in cfgs]
        distinct = {nb for c in cfgs for nb in c.neighbours}
        listened = sum(len(c.neighbours) for c in cfgs)
        # gossip keys once each, one ctl per agent, the fleet ctl, cmd/state and cmd/signal once for all
        assert w.zenoh_subscribers == len(distinct) + n + 3
        assert listened > len(distinct)
        assert wait_for(lambda: all(a.counters.get("cmd_applied", 0) == 1 for a in agents), 20.0)
        assert [a.slot for a in agents] == list(range(n))
        assert 1 <= len(queries) <= n
        cache = w.auth_cache(agents[0]._verifier.profile)
        assert cache.misses == 1 and cache.hits == n - 1    # one authentication for twenty agents

        # every agent still gets every frame of every neighbour, and consensus is exact
        truth = float(f.mean())
        assert wait_for(lambda: max_rel_err(agents, truth) < 1e-9, 60.0), max_rel_err(agents, truth)
        assert all(a.counters["rx_gossip"] > 0 for a in agents)

        # a forgery and a replay: rejected by every agent, the forgery authenticated (and failed) once
        forged = CommandSigner(bytes(32), "k1", FLEET).sign({**body, "alpha": 1.0}, ttl=60.0)
        for raw in (forged, current):
            zs.put(keyexpr.cmd_state(FLEET), raw)
        assert wait_for(lambda: all(a.counters.get("cmd_rx", 0) >= 3 for a in agents), 10.0)
        for a in agents:
            assert a.counters.get("cmd_rejected_bad_signature") == 1, a.counters
            assert a.counters.get("cmd_rejected_replayed") == 1, a.counters
            assert a.alpha == pytest.approx(math.pi / 5)
        assert cache.misses == 2 and cache.hits == n - 1 + 2 * n - 1

        # an agent leaving undeclares only what nobody else listens to
        before = w.zenoh_subscribers
        w.remove_agent(agents[0].id)
        still = {nb for c in cfgs[1:] for nb in c.neighbours}
        assert w.zenoh_subscribers == before - 1 - len(set(cfgs[0].neighbours) - still)
    finally:
        qbl.undeclare()
        zs.close()
