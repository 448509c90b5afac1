"""The deploy ACL of workers on the host transport (``edge_agent.host_transport``), against a real
secured router: two such workers reach exact consensus through it (batches, rosters, the roster
queryable and host tokens all pass), and every put, token or query on another host's keys — by
the other host, an agent or an agent-transport worker — is dropped."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
import zenoh

from edge_agent import wire
from edge_agent.config import AgentConfig
from edge_agent.law import LawConfig
from edge_agent.worker import Worker
from tclbase import keyexpr

from .conftest import FLEET, HOSTED, wait_for

F = FLEET


def test_install_writes_a_host_transport_worker_spec(fleet):
    spec = json.loads((fleet.etc / "worker-hw.json").read_text())
    assert spec["transport"] == "host" and spec["host_name"] == "hw"
    assert [a["id"] for a in spec["agents"]] == HOSTED["hw"]
    assert json.loads((fleet.etc / "worker-w1.json").read_text())["transport"] == "agent"


@pytest.mark.timeout(120)
def test_host_workers_converge_through_the_acl_and_forgeries_are_dropped(fleet):
    ids = HOSTED["hw"] + HOSTED["hv"]
    n = len(ids)
    rng = np.random.default_rng(5)
    f = np.round(rng.uniform(0.0029, 0.0033, n), 7)
    law = LawConfig(dt=1.0, samples_per_tick=10, lock_gain=0.01, max_rate_dev=0.2)
    # a ring hw0 - hv0 - hw1 - hv1 - ...: every edge crosses the two workers
    order = [x for pair in zip(HOSTED["hw"], HOSTED["hv"]) for x in pair]
    cfg = {a: AgentConfig(id=a, fleet=F, neighbours=[order[(k - 1) % n], order[(k + 1) % n]], seed=1,
                          f=float(f[ids.index(a)]), d=0.45, gossip_period_s=0.05, speedup=100.0,
                          telemetry_hz=2.0, law=law, initial_mode="free") for k, a in enumerate(order)}
    ws = []
    try:
        for h in HOSTED:
            w = Worker(lambda h=h: fleet.zconfig(f"worker-{h}"), session_mode="shared", transport="host", host_name=h)
            ws.append(w)
            for a in HOSTED[h]:
                w.add_agent(cfg[a])
            w.start()
        agents = [a for w in ws for a in w.agents.values()]
        truth = float(f.mean())
        assert wait_for(lambda: max(abs(a.estimate - truth) / truth for a in agents) < 1e-9, 60.0), \
            [a.estimate for a in agents]
        assert all(a.degree == 2 for a in agents)
        for w in ws:
            st = w.host_stats()[F]
            assert st["hosts_live"] == 2 and st["rx_rosters"] >= 1, st

        # forgeries on hw's keys, by hv (another host), an agent and an agent-transport worker
        hv, x, w1 = fleet.open("worker-hv"), fleet.open("agent-x"), fleet.open("worker-w1")
        try:
            got = []
            sub = ws[1].session().declare_subscriber(keyexpr.host_gossip(F, "hw"),
                                                   zenoh.handlers.Callback(lambda s: got.append(s.payload.to_bytes()),
                                                                           indirect=False))
            time.sleep(0.5)
            forged = {b"hv-as-hw": hv, b"x-as-hw": x, b"w1-as-hw": w1}
            for payload, s in forged.items():
                s.put(keyexpr.host_gossip(F, "hw"), payload)
                s.put(keyexpr.host_roster(F, "hw"), payload)
            t_bad = x.liveliness().declare_token(keyexpr.host_alive(F, "hz"))
            time.sleep(1.0)
            assert not (set(got) & set(forged)), "the ACL let a forged batch through"
            assert got, "no batch of hw's own arrived (positive control)"
            # the forged token is not seen; x may not ask a host for its roster
            seen = [str(r.ok.key_expr) for r in hv.liveliness().get(keyexpr.host_alive(F, "*"), timeout=2.0) if r.ok]
            assert sorted(seen) == sorted(keyexpr.host_alive(F, h) for h in HOSTED)
            assert not [r for r in x.get(keyexpr.host_roster(F, "hw"), timeout=2.0) if r.ok]
            ok = [r.ok.payload.to_bytes() for r in hv.get(keyexpr.host_roster(F, "hw"), timeout=2.0) if r.ok]
            assert [wire.decode_roster(p)[1] for p in ok] == [HOSTED["hw"]]
            for w in ws:   # no forged roster or batch reached the hosts either
                st = w.host_stats()[F]
                assert st.get("drop_batch", 0) == 0 and st.get("drop_roster", 0) == 0, st
            t_bad.undeclare()
            sub.undeclare()
        finally:
            for s in (hv, x, w1):
                s.close()
    finally:
        for w in ws:
            w.stop()
