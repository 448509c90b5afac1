"""Peer mode without a router, faults changed at run time: a partition heals into the exact mean.

Six agents each open their own *peer* session (agent 0 listens, the others connect to it and
discover the rest through Zenoh's gossip scouting). A ``ctl`` frame on ``tclfleet/<fleet>/ctl``
installs, at run time, a partition cutting three agents off for two seconds plus a clock fault
on one agent. Running sums keep the mass that could not cross the cut, so once it heals every
agent reaches the exact mean of all six without any restart.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
import zenoh
from agent_helpers import fleet_configs, max_rel_err, wait_for
from helpers.zenoh_net import free_port

from edge_agent import wire
from edge_agent.worker import Worker
from tclbase import keyexpr
from tclbase.zsession import open_session, zenoh_config

pytestmark = pytest.mark.net


@pytest.mark.timeout(90)
def test_peer_mode_runtime_partition_and_clock_fault():
    n = 6
    cfgs, f, _ = fleet_configs(n, kind="ring", prefix="p", fleet="peer", gossip_period_s=0.03,
                              harness_control="open")
    ports = [free_port() for _ in range(n)]
    ep0 = f"tcp/127.0.0.1:{ports[0]}"
    workers = []
    ctl = None
    try:
        agents = []
        for i, c in enumerate(cfgs):
            def fac(i=i):
                return zenoh_config(mode="peer", listen=[f"tcp/127.0.0.1:{ports[i]}"], connect=[ep0] if i else None)
            w = Worker(fac, session_mode="per_agent").start()
            workers.append(w)
            agents.append(w.add_agent(c))
        truth = float(np.mean(f))
        assert wait_for(lambda: max_rel_err(agents, truth) < 1e-9, 30.0), max_rel_err(agents, truth)
        rounds = [a.cons.round for a in agents]

        ctl = open_session(lambda: zenoh_config(mode="peer", connect=[ep0]))
        spec = {"seed": 1, "partitions": [{"members": ["p0", "p1", "p2"], "start_s": 0.0, "end_s": 2.0}],
                "clock": {"p4": {"offset_s": 3.0, "skew_ppm": 50.0}}}
        frame = wire.encode_ctl("faults", 1, faults=spec)
        # a freshly opened peer may not have learned every subscriber yet: repeat the *same* frame
        # (same seq: an agent that already has it drops the copy as stale) until all have it
        deadline = time.monotonic() + 20.0
        while not all(a.counters.get("ctl_faults", 0) == 1 for a in agents) and time.monotonic() < deadline:
            ctl.put(keyexpr.fleet_ctl("peer"), frame, congestion_control=zenoh.CongestionControl.BLOCK)
            time.sleep(0.2)
        assert all(a.counters.get("ctl_faults", 0) == 1 for a in agents)
        assert agents[4].clock.offset == 3.0 and agents[4].clock.skew == pytest.approx(5e-5)
        time.sleep(0.5)
        cut = sum(a.faults.counts["inj_partition"] for a in agents)
        assert cut > 0
        # the cut links are p2—p3 and p5—p0 on the ring; inside each side the frames still flow
        assert agents[1].faults.counts["inj_partition"] == 0 and agents[0].faults.counts["inj_partition"] > 0
        time.sleep(2.0)
        assert wait_for(lambda: max_rel_err(agents, truth) < 1e-9, 30.0), max_rel_err(agents, truth)
        assert [a.cons.round for a in agents] == rounds     # no restart was needed: no mass was lost
        # telemetry reports the injected faults
        tm = wire.decode_telemetry(wire.encode_telemetry(agents[0].telemetry()))
        assert tm["cnt"]["inj_partition"] == agents[0].faults.counts["inj_partition"]
    finally:
        if ctl is not None:
            ctl.close()
        for w in workers:
            w.stop()
