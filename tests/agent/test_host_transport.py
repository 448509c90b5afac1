"""The host transport (``edge_agent.host_transport``): agents of shared-session workers gossip in
per-host batches and learn membership from host tokens and rosters, over a real Zenoh router.

What it must keep from the agent transport: exact ratio consensus across hosts; a neighbour on a
host that leaves is seen to leave (and the rest re-converge to their own mean); the same agents
back on a new host are seen to return; ctl frames reach the agent their key names and no other;
bad batches and rosters are counted and dropped without touching any agent. What it changes: a
worker's Zenoh declarations no longer grow with the agents it hosts.
"""

from __future__ import annotations

import time

import msgpack
import pytest
from agent_helpers import fleet_configs, max_rel_err, wait_for
from helpers.zenoh_net import client_factory

from edge_agent import wire
from edge_agent.worker import Worker
from tclbase import keyexpr
from tclbase.zsession import open_session

FLEET = "ht"


def host_worker(router: str, name: str, made: list) -> Worker:
    w = Worker(client_factory(router), session_mode="shared", transport="host", host_name=name)
    made.append(w)
    return w


def component_means(agents, f) -> dict[str, float]:
    """The mean frequency of each agent's connected component among ``agents`` (what exact
    consensus on the remaining graph converges to)."""
    ids = {a.id: a for a in agents}
    out: dict[str, float] = {}
    for a in agents:
        if a.id in out:
            continue
        comp, todo = {a.id}, [a.id]
        while todo:
            for nb in ids[todo.pop()].neighbours:
                if nb in ids and nb not in comp:
                    comp.add(nb)
                    todo.append(nb)
        m = float(sum(f[int(c[1:])] for c in comp) / len(comp))
        out.update(dict.fromkeys(comp, m))
    return out


@pytest.fixture
def made():
    ws: list[Worker] = []
    yield ws
    for w in ws:
        w.stop()


@pytest.mark.timeout(180)
def test_two_hosts_exact_consensus_departure_and_return(router, made):
    n = 30
    cfgs, f, _ = fleet_configs(n, fleet=FLEET, gossip_period_s=0.05, initial_mode="free")
    a_idx, b_idx = list(range(0, n, 2)), list(range(1, n, 2))   # every ring edge crosses the hosts
    wa, wb = host_worker(router, "hA", made), host_worker(router, "hB", made)
    agents_a = [wa.add_agent(cfgs[i]) for i in a_idx]
    agents_b = [wb.add_agent(cfgs[i]) for i in b_idx]
    # the declarations of a host do not grow with its agents: batches, rosters, the ctl wildcard,
    # the fleet ctl, cmd/state and cmd/signal
    assert wa.zenoh_subscribers == wb.zenoh_subscribers == 6
    wa.start(), wb.start()
    everyone = agents_a + agents_b
    truth = float(f.mean())
    assert wait_for(lambda: max_rel_err(everyone, truth) < 1e-9, 60.0), max_rel_err(everyone, truth)
    for a in everyone:
        assert a.degree == len(a.neighbours), (a.id, a.live, a.neighbours)
        # frames of a round left behind while neighbours joined are the only drops
        assert {k for k in a.counters if k.startswith("drop_")} <= {"drop_stale_round"}, a.counters
    st = wa.host_stats()[FLEET]
    assert st["hosts_live"] == 2 and st["members"] == len(a_idx)
    assert st["tx_batch_frames"] > st["tx_batches"] > 0   # frames really share puts

    # host B leaves (its session closes: its token vanishes): A's agents see their B neighbours
    # leave and re-converge, exactly, to the mean of what is left of their component
    made.remove(wb)
    wb.stop()
    gone = {c.id for c in agents_b}
    means = component_means(agents_a, f)
    assert wait_for(lambda: all(not (a.live & gone) for a in agents_a), 30.0)
    assert wait_for(lambda: all(a.degree == 0 or max_rel_err([a], means[a.id]) < 1e-9 for a in agents_a), 60.0)
    assert any(a.degree > 0 for a in agents_a)
    assert all(a.counters.get("nbr_left", 0) >= 1 for a in agents_a)
    assert wa.host_stats()[FLEET]["host_leaves"] == 1

    # the same agents come back on a new host: they are seen to return, consensus is whole again
    wc = host_worker(router, "hC", made)
    agents_c = [wc.add_agent(cfgs[i]) for i in b_idx]
    wc.start()
    everyone = agents_a + agents_c
    assert wait_for(lambda: max_rel_err(everyone, truth) < 1e-9, 60.0), max_rel_err(everyone, truth)
    assert all(a.degree == len(a.neighbours) for a in agents_a)
    assert all(a.counters.get("nbr_joined", 0) >= 2 for a in agents_a)

    # one agent leaves a live host (its roster drops it; the host's token stays): its neighbours
    # see it leave, and only them
    leaver = agents_c[0]
    nbrs = {a.id for a in agents_a if leaver.id in a.neighbours}
    left_before = {a.id: a.counters.get("nbr_left", 0) for a in agents_a}
    wc.remove_agent(leaver.id)
    assert wait_for(lambda: all(leaver.id not in a.live for a in agents_a), 20.0)
    time.sleep(0.3)
    for a in agents_a:
        assert a.counters.get("nbr_left", 0) - left_before[a.id] == (1 if a.id in nbrs else 0), a.id
    assert wa.host_stats()[FLEET]["hosts_live"] == 2


@pytest.mark.timeout(120)
def test_ctl_reaches_its_agent_and_bad_frames_are_counted(router, made):
    n = 6
    cfgs, f, _ = fleet_configs(n, kind="ring", fleet=FLEET + "2", gossip_period_s=0.05, initial_mode="free",
                               harness_control="open")
    fl = FLEET + "2"
    w = host_worker(router, "hX", made)
    agents = [w.add_agent(c) for c in cfgs]
    w.start()
    truth = float(f.mean())
    assert wait_for(lambda: max_rel_err(agents, truth) < 1e-9, 30.0)
    zs = open_session(client_factory(router))
    try:
        before = {a.id: dict(a.counters) for a in agents}
        est = [a.estimate for a in agents]
        good = wire.encode_gossip("a1", 10**9, 1, wire.GOSSIP_RATIO, 1e6, 1.0, time.time())
        bad_frames = {
            "junk": b"\xc1not msgpack",
            "host_mismatch": wire.encode_batch("hOther", [("a1", good)]),   # put on host/hY/gossip
            "schema": msgpack.packb({"k": "gb", "v": 1, "host": "hY", "f": [["a/1", good]]}),
            "size": wire.encode_batch("hY", [("a1", good + b"x" * 900)]),
        }
        for raw in bad_frames.values():
            zs.put(keyexpr.host_gossip(fl, "hY"), raw)
        # a well-formed batch whose frame claims another sender: the listening agents drop it
        zs.put(keyexpr.host_gossip(fl, "hY"), wire.encode_batch("hY", [("a1", wire.encode_gossip(
            "a5", 10**9, 1, wire.GOSSIP_RATIO, 1e6, 1.0, time.time()))]))
        # a roster of an unknown host naming a1, and a junk roster
        zs.put(keyexpr.host_roster(fl, "hY"), b"\x00")
        zs.put(keyexpr.host_roster(fl, "hY"), wire.encode_roster("hZ", ["a1"], 1))
        st = lambda: w.host_stats()[fl]   # noqa: E731
        assert wait_for(lambda: st().get("drop_batch", 0) == 4 and st().get("drop_roster", 0) == 2, 10.0), st()
        assert st()["drop_roster_host_mismatch"] == 1
        assert st()["drop_batch_host_mismatch"] == 1
        assert wait_for(lambda: sum(a.counters.get("drop_src_mismatch", 0) for a in agents) >= 1, 10.0)
        time.sleep(0.5)
        for a, e in zip(agents, est):
            # nothing of the bad frames reached any agent's consensus
            assert a.counters.get("gossip_accepted", 0) >= before[a.id].get("gossip_accepted", 0)
            assert a.estimate == pytest.approx(e, rel=1e-6)

        # a ctl frame on agent/a2/ctl reaches a2 only (through the host's one ctl wildcard)
        zs.put(keyexpr.agent_ctl(fl, "a2"), wire.encode_ctl("neighbours", time.time_ns(), nbrs=["a1", "a3", "a4"]))
        assert wait_for(lambda: agents[2].counters.get("nbr_list_changes", 0) == 1, 10.0)
        time.sleep(0.3)
        assert [a.counters.get("nbr_list_changes", 0) for a in agents] == [0, 0, 1, 0, 0, 0]
    finally:
        zs.close()
