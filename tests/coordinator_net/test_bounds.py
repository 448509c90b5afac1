"""The coordinator bounds each device's reported power by the rated P of its hello (a lying device
cannot skew P_agg), counting the violations; over a real Zenoh router with a real agent."""

from __future__ import annotations

import time

from helpers.zenoh_net import client_factory

from coordinator.service import Coordinator
from coordinator.service_config import CoordinatorConfig
from edge_agent import wire
from edge_agent.config import AgentConfig
from edge_agent.fleetkeys import generate_key
from edge_agent.worker import Worker
from tclbase import keyexpr
from tclbase.zsession import open_session
from tclfleet.fleet.procs import wait_until as wait_for

FLEET = "pb"


def test_reported_power_is_bounded_by_the_rated_power_of_the_hello(fresh_router):
    ep = fresh_router
    client = client_factory(ep)
    co = Coordinator(CoordinatorConfig(fleet=FLEET, key=generate_key(kid="c"), sample_period_s=0.1), client).start()
    w = Worker(client, session_mode="shared").start()
    liar = open_session(client)
    try:
        time.sleep(0.5)   # the coordinator's subscribers reach the router before the hello is sent
        a = w.add_agent(AgentConfig(id="dev", fleet=FLEET, P=2.0, telemetry_hz=10.0, initial_mode="free"))
        assert wait_for(lambda: co.view.info.get("dev", {}).get("P") == 2.0, 10)
        assert wait_for(lambda: "dev" in co.view.latest and "dev" in co.view.live, 10)
        # frames on the device's own key claiming 1,000 kW (well-formed: they pass the decoder)
        tm = dict(a.telemetry(), P=1000.0, s=1)
        for _ in range(20):
            liar.put(keyexpr.telemetry(FLEET, "dev"), wire.encode_telemetry(tm))
            time.sleep(0.01)
        assert wait_for(lambda: co.view.counters.get("tm_p_over_rated", 0) >= 20, 10), co.view.counters
        with co.lock:
            seen = [tm["P"] for tm in co.view.latest.values()]
        assert max(seen) <= 2.0
        assert co.p_agg() <= 2.0
    finally:
        liar.close()
        w.stop()
        co.stop()
