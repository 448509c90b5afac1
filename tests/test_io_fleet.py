"""A fleet of device agents over real Zenoh, each a relay on gpiozero's mock pins wired to an
emulated room that writes its DS18B20's sysfs file (edge_agent.io.bench): the relay pin drives the
room, the room writes the sensor, the agent reads it through w1thermsensor. In sync the fleet
switches together; commanded to desynchronise it spreads out, keeps every room in its deadband,
and no relay ever breaks its lock-outs."""

from __future__ import annotations

import math
import time

import pytest
from helpers.io_bench import bench as start_bench
from helpers.io_bench import fleet, ripple, wait_for
from helpers.zenoh_net import client_factory

from edge_agent.envelope import CommandSigner
from edge_agent.io.bench import in_band
from edge_agent.worker import Worker
from tclbase import keyexpr
from tclbase.zsession import open_session

N = 20
FLEET = "iofleet"
KEY = bytes(range(7, 39))


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_device_fleet_desynchronises_regulates_and_keeps_lockouts(router, tmp_path):
    cfgs, rooms = fleet(N, tmp_path, FLEET, initial_mode="sync", command_key=KEY, command_kid="k1")
    bench = start_bench(rooms)
    w = Worker(client_factory(router), session_mode="shared").start()
    zs = open_session(client_factory(router))
    agents = []
    try:
        agents = [w.add_agent(c) for c in cfgs]
        assert wait_for(lambda: all(a.counters.get("io_anchored", 0) > 3 for a in agents), 20.0)
        # sync: every agent locks on phase 0 of the fleet clock, the rooms switch together
        time.sleep(8.0)
        t_sync = time.time()
        time.sleep(6.0)
        sync_ptp, sync_mean = ripple(bench.on_samples, t_sync, time.time())
        # desync: a signed command (re-signed every 0.5 s, as a coordinator does) spreads the slots
        signer = CommandSigner(KEY, "k1", FLEET)
        body = {"epoch": cfgs[0].epoch or w.epoch, "speedup": cfgs[0].speedup, "alpha": 2 * math.pi / N,
                "mode": "desync", "n": N, "slots": {c.id: i for i, c in enumerate(cfgs)}}
        t_cmd = time.time()
        while time.time() - t_cmd < 22.0:
            zs.put(keyexpr.cmd_state(FLEET), signer.sign(body, ttl=30.0))
            time.sleep(0.5)
        assert all(a.mode == "desync" for a in agents), [a.mode for a in agents]
        de_ptp, de_mean = ripple(bench.on_samples, t_cmd + 12.0, time.time())
        # consensus: every agent runs at the fleet's mean natural frequency
        truth = sum(c.f for c in cfgs) / N
        err = max(abs(a.estimate - truth) / truth for a in agents)
        counters = [dict(a.counters) for a in agents]
        # the agent's meter is its relay's ON time: what the room drew
        for a, r, c in zip(agents, rooms, cfgs):
            assert a.law.energy == pytest.approx(c.P * r.on_time / 3600.0, rel=0.05, abs=0.002), a.id
        tol = 2 * bench.max_dt   # the rooms see the pins at their own steps
    finally:
        bench.stop()      # the rooms first: what they saw is the fleet's run, not the relays forced OFF at exit
        for a in agents:
            a.law.close()
        zs.close()
        w.stop()
    print(f"sync: ptp {sync_ptp} of mean {sync_mean:.1f} ON; desync: ptp {de_ptp} of mean {de_mean:.1f}; "
          f"consensus error {err:.2e}")
    assert err < 1e-3
    assert sync_ptp >= 12, "in sync the rooms should switch together"
    # desynchronised: within two TCLs either way of the mean (the emulated fleet's checker allows as much)
    assert de_ptp <= 5, f"desync ripple {de_ptp} ON"
    for c, r, cnt in zip(cfgs, rooms, counters):
        assert cnt.get("relay_breaks", 0) == 0
        assert in_band(r.T, c.Ts, c.delta, margin=0.3), (c.id, r.T)
        assert cnt.get("io_alarm") == 0 and not cnt.get("sensor_off") and not cnt.get("clock_unsynced_ticks")
        on, off = r.shortest_runs()
        lo_on, lo_off = c.law.lockout_seconds()
        assert on >= lo_on - tol and off >= lo_off - tol, (c.id, on, off, tol)
        assert cnt["cmd_applied"] >= 1 and cnt["io_anchored"] > 100
