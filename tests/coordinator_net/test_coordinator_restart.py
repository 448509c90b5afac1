"""coordinator_restart: a coordinator killed and started again over a running, regulating fleet
resumes with its first command (after ``learn_s``) — same fleet clock, the slots in force, the signal where it
was — learning the agents from their telemetry (their one hello went by before it started)."""

from __future__ import annotations

import pytest
from helpers.zenoh_net import client_factory

from coordinator.regsignal import parse_signal
from coordinator.regulate import LiveRegulator
from coordinator.service import Coordinator
from coordinator.service_config import CoordinatorConfig
from edge_agent.config import AgentConfig
from edge_agent.fleetkeys import generate_key
from edge_agent.law import LawConfig
from edge_agent.worker import Worker
from tclbase import topology
from tclfleet.fleet.procs import wait_until as wait_for

N = 12
FLEET = "crst"


@pytest.mark.timeout(120)
def test_regulation_resumes_after_a_coordinator_restart(fresh_router, tmp_path):
    ep = fresh_router
    client = client_factory(ep)
    key = generate_key("hmac-sha256", kid="crst")
    seq = str(tmp_path / "coordinator.seq")
    nb = topology.neighbours(N, topology.ring_chords(N, 1, seed=3))
    law = LawConfig(dt=1.0, samples_per_tick=2, lock_gain=0.05, max_rate_dev=0.5, arc_anchor="start",
                    arc_edges="centred", cycle_factor=1.25)
    w = Worker(client, session_mode="shared").start()

    def coordinator(mode):
        cfg = CoordinatorConfig(fleet=FLEET, key=key, speedup=50.0, mode=mode, ttl_s=10.0, resign_every_s=1.0,
                                seq_file=seq)
        return Coordinator(cfg, client, regulator=LiveRegulator(parse_signal("pjm"), capacity_frac=0.1)).start()
    a = b = None
    try:
        a = coordinator("desync")
        agents = [w.add_agent(AgentConfig(id=f"a{i:02d}", fleet=FLEET, neighbours=[f"a{j:02d}" for j in nb[i]],
                                          seed=i, d=0.40 + 0.01 * i, law=law, speedup=50.0, telemetry_hz=4.0,
                                          totals=True, command_key=key.secret, command_kid=key.kid))
                  for i in range(N)]
        assert wait_for(lambda: all(x.mode == "desync" for x in agents) and len(a.view.slots) == N, 20)
        a.set_mode("regulate")
        assert wait_for(lambda: all(x.counters.get("sig_applied", 0) > 5 for x in agents), 20)
        slots, epoch, t_start = dict(a.view.slots), a.epoch, a.regulator.t_start
        before = {x.id: (x.counters.get("cmd_applied", 0), x.counters.get("sig_applied", 0),
                         x.counters.get("clock_reset", 0)) for x in agents}
        a.stop()
        a = None
        b = coordinator("regulate")                      # knows nothing but its key and state files
        assert b.epoch == epoch and b.regulator.t_start == t_start
        assert wait_for(lambda: all(x.counters.get("cmd_applied", 0) > before[x.id][0]
                                    and x.counters.get("sig_applied", 0) > before[x.id][1] + 2 for x in agents), 15)
        assert b.view.slots == slots and b.view.counters.get("slots_adopted") == 1
        assert {x.id: x.slot for x in agents} == slots  # nobody's phase target moved
        assert all(x.counters.get("clock_reset", 0) == before[x.id][2] for x in agents)   # nor its clock
        assert all(x.mode == "regulate" and not any(k.startswith(("cmd_rejected", "sig_rejected"))
                                                    for k in x.counters) for x in agents)
        assert len(b.view.info) == N                   # rated P and duty learnt from telemetry
        assert abs(b.baseline_kW() - sum(x.cfg.P * x.cfg.d for x in agents)) < 1e-9
    finally:
        for c in (a, b):
            if c is not None:
                c.stop()
        w.stop()
