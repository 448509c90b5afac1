"""Churn over real Zenoh: agents SIGKILLed mid-run, an agent joining; survivors re-converge.

45 agents run in this process (one client session each); 5 more run as separate
``tclfleet agent`` processes and are killed with SIGKILL — no goodbye, their liveliness tokens
vanish with their sessions. Their neighbours start a new consensus round, which floods the
fleet, so the mass the dead agents held is discarded and the survivors converge to the exact
mean of the live set. Then a new agent joins and its neighbours learn about it through a ``ctl``
neighbour-list update at run time.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import zenoh
from agent_helpers import fleet_configs, max_rel_err, wait_for
from helpers.zenoh_net import client_factory

from edge_agent import wire
from edge_agent.config import AgentConfig
from tclbase import keyexpr, topology
from tclbase.zsession import open_session

N = 50
VICTIMS = [5, 15, 25, 33, 45]
FAULTS_TOML = """
[faults]
seed = 5
[faults.default]
drop = 0.1
delay_ms = 20.0
jitter_ms = 10.0
"""


def _spawn(cfg: AgentConfig, endpoint: str, faults_file: str) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "tclfleet.cli", "agent", "--id", cfg.id, "--fleet", cfg.fleet,
           "--neighbours", ",".join(cfg.neighbours), "--f", repr(cfg.f), "--d", repr(cfg.d),
           "--gossip-period", str(cfg.gossip_period_s), "--speedup", "100", "--zenoh-mode", "client",
           "--connect", endpoint, "--faults", faults_file]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_sigkill_five_of_fifty_then_join(router, worker_factory, tmp_path):
    faults_file = tmp_path / "faults.toml"
    faults_file.write_text(FAULTS_TOML)
    from edge_agent.config import load_toml
    faults = load_toml(faults_file)["faults"]
    cfgs, f, edges = fleet_configs(N, faults=faults, prefix="c", fleet="churn", harness_control="open")
    survivors = [i for i in range(N) if i not in VICTIMS]
    # precondition: the survivors' graph is connected (else "the live-set mean" is per component)
    idx = {v: k for k, v in enumerate(survivors)}
    sub_edges = [(idx[a], idx[b]) for a, b in edges if a in idx and b in idx]
    assert topology.is_connected(len(survivors), sub_edges)

    procs = [_spawn(cfgs[i], router, str(faults_file)) for i in VICTIMS]
    try:
        w = worker_factory(router, "per_agent")
        agents = {i: w.add_agent(cfgs[i]) for i in survivors}
        live = list(agents.values())
        # the five processes are live Zenoh nodes: everyone converges to the mean of all 50
        mean50 = float(np.mean(f))
        assert wait_for(lambda: max_rel_err(live, mean50) < 1e-6, timeout=60.0, poll=0.25), \
            f"no convergence with all 50: {max_rel_err(live, mean50):.2e}"
        rounds_before = max(a.cons.round for a in live)
        for p in procs:
            assert p.poll() is None, p.stderr.read()
            p.send_signal(signal.SIGKILL)
        for p in procs:
            p.wait(10)
        mean45 = float(np.mean(f[survivors]))
        assert abs(mean45 - mean50) / mean50 > 1e-4   # the test could tell the two means apart
        ok = wait_for(lambda: max_rel_err(live, mean45) < 1e-6, timeout=60.0, poll=0.25)
        assert ok, f"survivors did not re-converge to the live-set mean: {max_rel_err(live, mean45):.2e}"
        assert max(a.cons.round for a in live) > rounds_before
        nbrs_of_victims = {j for v in VICTIMS for j in cfgs[v].neighbours} - {cfgs[v].id for v in VICTIMS}
        assert all(agents[int(n[1:])].counters.get("nbr_left", 0) >= 1 for n in nbrs_of_victims)

        # an agent joins; its two neighbours get their new neighbour lists at run time (ctl)
        new = AgentConfig(id="c50", fleet="churn", neighbours=["c0", "c20"], f=0.0036, d=0.45, seed=3,
                          gossip_period_s=cfgs[0].gossip_period_s, faults=cfgs[0].faults, law=cfgs[0].law,
                          speedup=100.0)
        ctl = open_session(client_factory(router))
        try:
            frames = {i: wire.encode_ctl("neighbours", 1, nbrs=list(cfgs[i].neighbours) + ["c50"]) for i in (0, 20)}
            updated = lambda: all("c50" in agents[i].neighbours for i in frames)  # noqa: E731
            deadline = time.monotonic() + 20.0
            while not updated() and time.monotonic() < deadline:   # same seq: repeats are dropped as stale
                for i, fr in frames.items():
                    ctl.put(keyexpr.agent_ctl("churn", f"c{i}"), fr, congestion_control=zenoh.CongestionControl.BLOCK)
                time.sleep(0.2)
            assert updated()
            assert agents[0].counters["nbr_list_changes"] == 1 and agents[20].counters["nbr_list_changes"] == 1
            joined = w.add_agent(new)
            live.append(joined)
            mean46 = float(np.mean(np.r_[f[survivors], 0.0036]))
            ok = wait_for(lambda: max_rel_err(live, mean46) < 1e-6, timeout=60.0, poll=0.25)
            assert ok, f"no re-convergence after the join: {max_rel_err(live, mean46):.2e}"
        finally:
            ctl.close()
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait(5)
