"""Live load following: the networked coordinator follows the PJM regulation signal with α on a
real 30-agent fleet and reports eq. (12)'s RMSE%; the mean aggregate does not move."""

from __future__ import annotations

import time

import numpy as np
import pytest
from helpers.zenoh_net import client_factory

from coordinator.follow import LiveFollower
from coordinator.service import Coordinator
from coordinator.service_config import CoordinatorConfig
from edge_agent.config import AgentConfig
from edge_agent.fleetkeys import generate_key
from edge_agent.law import LawConfig
from edge_agent.worker import Worker
from tclbase import topology

N = 30


@pytest.mark.slow
def test_pjm_following_on_a_live_fleet(fresh_router):
    ep = fresh_router
    client = client_factory(ep)
    key = generate_key("hmac-sha256", kid="f")   # in-process agents take the secret as bytes
    follower = LiveFollower.pjm(window_s=10.0, time_scale=600.0)
    coord = Coordinator(CoordinatorConfig(fleet="lf", key=key, speedup=100.0, ttl_s=10, resign_every_s=2,
                                          sample_period_s=0.05), client, follower=follower).start()
    rng = np.random.default_rng(2)
    nb = topology.neighbours(N, topology.ring_chords(N, 1, seed=2))
    law = LawConfig(dt=1.0, samples_per_tick=10, lock_gain=0.1, max_rate_dev=0.5, guard=False)
    w = Worker(client, session_mode="shared").start()
    try:
        for i in range(N):
            w.add_agent(AgentConfig(id=f"l{i}", fleet="lf", neighbours=[f"l{j}" for j in nb[i]], f=0.0031,
                                    d=float(rng.uniform(0.45, 0.5)), law=law, speedup=100.0, telemetry_hz=20.0,
                                    command_key=key.secret, command_kid=key.kid))
        time.sleep(55)
    finally:
        w.stop()
        coord.stop()
    s = follower.summary()
    print("load following summary:", s)
    alphas = {round(x.alpha, 9) for x in follower.windows}
    assert s["windows"] >= 4 and len(alphas) >= 3
    targets = [x.target_pct for x in follower.windows]
    assert np.ptp(targets) > 3                      # the request really moved
    assert s["p_norm_rmse_pp"] < 8                  # and the fleet followed it (telemetry-sampled RMS)
    assert s["p_mean_spread_pct"] < 6               # the mean stays Σ P d
    assert np.isfinite(s["rmse_pct_eq12"])
