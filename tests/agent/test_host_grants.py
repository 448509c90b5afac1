"""Authenticated membership on the host transport (``edge_agent.grants``, ``edge_agent.host_transport``):
one of three workers is compromised and speaks, over a real Zenoh router, in the names of agents
of the other two hosts (batch entries for them, its roster claiming them). With grants verified
against the fleet key, not one such frame reaches an agent and the agents of a host that dies
leave within one lease although the compromised roster still lists them; without grants (the
transport as it was) both attacks work — which is what the defence buys.
"""

from __future__ import annotations

import time

import pytest
from agent_helpers import fleet_configs, max_rel_err, wait_for
from helpers.zenoh_net import client_factory

import edge_agent.host_transport as host_transport
from edge_agent.byzantine import Hostile
from edge_agent.fleetkeys import generate_key, make_keyring
from edge_agent.grants import GrantError, sign_grant, verify_grant
from edge_agent.worker import Worker
from tclbase import keyexpr

FLEET = "hg"
LEASE_S = 10.0      # zenoh's default lease: a dead host's token is gone within it


class RecordingLink(host_transport.HostLink):
    """The real link, recording which (sending host, sender id) pairs it delivered to an agent."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.delivered: set[tuple[str, str]] = set()
        self._cur = ""

    def _on_batch(self, msg, t_arr, key):
        self._cur = keyexpr.host_of(key, self.fleet, "gossip") or ""
        super()._on_batch(msg, t_arr, key)

    def _listen(self, li):
        inner = li.handler

        def handler(m, t, li=li):
            self.delivered.add((self._cur, li.src))
            inner(m, t)
        li.handler = handler
        super()._listen(li)


@pytest.fixture
def made():
    ws: list[Worker] = []
    yield ws
    for w in ws:
        w.stop()


def test_a_grant_binds_host_fleet_and_key():
    key = generate_key()
    ring = make_keyring(key.public_only())
    g = sign_grant(key, FLEET, "hA", ["a2", "a1"])
    assert verify_grant(g, ring, FLEET, "hA") == {"a1", "a2"}
    for fleet, host, reason in ((FLEET, "hB", "host"), ("other", "hA", "fleet")):
        with pytest.raises(GrantError) as e:
            verify_grant(g, ring, fleet, host)
        assert e.value.reason == reason
    forged = sign_grant(generate_key(kid=key.kid), FLEET, "hA", ["a1", "a2", "a3"])
    with pytest.raises(GrantError) as e:
        verify_grant(forged, ring, FLEET, "hA")
    assert e.value.reason == "bad_signature"
    with pytest.raises(GrantError) as e:
        verify_grant(b"\x93\x01", ring, FLEET, "hA")
    assert e.value.reason == "malformed"
    with pytest.raises(ValueError, match="public-only"):
        sign_grant(key.public_only(), FLEET, "hA", ["a1"])


@pytest.mark.slow
@pytest.mark.timeout(240)
@pytest.mark.parametrize("granted", [True, False], ids=["grants", "no-grants"])
def test_a_compromised_worker_cannot_speak_for_or_keep_alive_another_hosts_agents(router, made, monkeypatch,
                                                                                  granted):
    monkeypatch.setattr(host_transport, "HostLink", RecordingLink)
    n = 30
    cfgs, f, _ = fleet_configs(n, kind="ring", fleet=FLEET, gossip_period_s=0.05, initial_mode="free")
    key = generate_key()
    ring = make_keyring(key.public_only())
    hosts = {h: [i for i in range(n) if i % 3 == k] for k, h in enumerate(("hA", "hB", "hC"))}
    workers, agents = {}, {}
    for h, idx in hosts.items():
        grant = sign_grant(key, FLEET, h, [cfgs[i].id for i in idx]) if granted else None
        w = Worker(client_factory(router), session_mode="shared", transport="host", host_name=h,
                   host_grant=grant, grant_keyring=ring if granted else None)
        made.append(w)
        workers[h] = w
        agents[h] = [w.add_agent(cfgs[i]) for i in idx]
    for w in workers.values():
        w.start()
    everyone = [a for ags in agents.values() for a in ags]
    assert wait_for(lambda: max_rel_err(everyone, float(f.mean())) < 1e-6, 60.0), max_rel_err(everyone, float(f.mean()))

    # host A is compromised: every agent it carries gossips in its foreign neighbours' names and
    # its roster claims them
    for a in agents["hA"]:
        a.hostile = Hostile("impersonate")
    own = {h: {a.id for a in ags} for h, ags in agents.items()}
    assert wait_for(lambda: sum(a.counters.get("byz_impersonated", 0) for a in agents["hA"]) > 200, 30.0)
    time.sleep(1.0)
    links = {h: workers[h]._links[next(iter(workers[h]._links))] for h in ("hB", "hC")}
    foreign = {h: {(src_h, src) for src_h, src in links[h].delivered if src_h == "hA" and src not in own["hA"]}
               for h in links}

    # host C dies; its agents must leave B's agents' neighbour sets within a lease
    made.remove(workers["hC"])
    workers["hC"].stop()
    t_stop = time.monotonic()
    gone = own["hC"]
    left = wait_for(lambda: all(not (a.live & gone) for a in agents["hB"]), LEASE_S + 2.0)
    if granted:
        assert foreign == {"hB": set(), "hC": set()}, foreign      # 0 impersonated frames delivered
        st = links["hB"].stats()
        assert st["drop_batch_not_granted"] > 0 and st["roster_claims_refused"] > 0, st
        assert left, [(a.id, a.live & gone) for a in agents["hB"]]
        assert time.monotonic() - t_stop <= LEASE_S + 2.0
    else:
        # the transport as it was: the forged frames are delivered and the dead stay present
        assert foreign["hB"] or foreign["hC"], foreign
        assert not left, "without grants the compromised roster should have kept host C's agents present"
