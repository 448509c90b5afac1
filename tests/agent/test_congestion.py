"""What must not be lost unseen is put with Zenoh's ``CongestionControl.BLOCK``: an agent's
telemetry (the energy meter the regulation and liveness checkers read) and a host-transport
worker's gossip batches; an agent's own gossip frames keep the default ``DROP`` (the running-sum
consensus absorbs a lost frame, and a put must not stall the agent's loop).

Zenoh drops a default put silently once a transmit queue stays full for 1 ms (queue
``congestion_control.drop.wait_before_drop``): on 2,000 agents saturating 2 cores that lost 5.8 %
of the telemetry and 0.8 % of the gossip (``tclfleet/scenarios/fleet_weather_hosts.toml``). The
congestion control travels with each sample, so a subscriber on the router sees which was used.
"""

from __future__ import annotations

import threading

import zenoh
from agent_helpers import fleet_configs, wait_for
from helpers.zenoh_net import client_factory

from edge_agent.worker import Worker
from tclbase import keyexpr
from tclbase.zsession import open_session


def _listen(router: str, keys: list[str]):
    """A raw session on the router recording (key, congestion control) of every sample on ``keys``."""
    seen: list[tuple[str, str]] = []
    lock = threading.Lock()

    def cb(sample):
        with lock:
            seen.append((str(sample.key_expr), str(sample.congestion_control)))   # the enum is unhashable
    s = open_session(client_factory(router))
    subs = [s.declare_subscriber(k, cb) for k in keys]
    return s, subs, seen, lock


def _run(router: str, transport: str, keys: list[str], fleet: str):
    cfgs, _, _ = fleet_configs(6, fleet=fleet, gossip_period_s=0.05, initial_mode="free", telemetry_hz=10.0)
    s, subs, seen, lock = _listen(router, keys)
    w = Worker(client_factory(router), session_mode="shared", transport=transport,
               **({"host_name": "h0"} if transport == "host" else {}))
    try:
        for c in cfgs:
            w.add_agent(c)
        w.start()
        assert wait_for(lambda: len(seen) > 60, 30.0), len(seen)
    finally:
        w.stop()
        for x in subs:
            x.undeclare()
        s.close()
    with lock:
        return list(seen)


def test_telemetry_and_host_batches_block_rather_than_drop(router):
    fleet = "cgh"
    seen = _run(router, "host", [keyexpr.telemetry_all(fleet), keyexpr.host_gossip(fleet, "*")], fleet)
    tm = [cc for k, cc in seen if "/telemetry" in k or k.endswith("/tm")]
    batches = [cc for k, cc in seen if k == keyexpr.host_gossip(fleet, "h0")]
    assert tm and batches, sorted({k for k, _ in seen})
    assert set(tm) == {str(zenoh.CongestionControl.BLOCK)}
    assert set(batches) == {str(zenoh.CongestionControl.BLOCK)}


def test_an_agents_own_gossip_frames_may_drop(router):
    fleet = "cga"
    seen = _run(router, "agent", [keyexpr.telemetry_all(fleet), keyexpr.gossip(fleet, "*")], fleet)
    gossip = [cc for k, cc in seen if k.endswith("/gossip")]
    tm = [cc for k, cc in seen if not k.endswith("/gossip")]
    assert gossip and tm
    assert set(gossip) == {str(zenoh.CongestionControl.DROP)}
    assert set(tm) == {str(zenoh.CongestionControl.BLOCK)}
