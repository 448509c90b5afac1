"""Sensor faults, a crashing law, a law asking for 2 Hz switching and a clock off the fleet's, on
device agents over real Zenoh wired to emulated rooms (tests/io_bench.py): each ends in its
documented safe state within its timeout (docs/thermostat.md)."""

from __future__ import annotations

import math
import time

import pytest
from helpers.io_bench import SAFETY, SPEEDUP, bench, fleet, wait_for
from helpers.zenoh_net import client_factory

from edge_agent.config import AgentConfig
from edge_agent.envelope import CommandSigner
from edge_agent.io.bench import Bench, Room, in_band
from edge_agent.io.safety import FALLBACK, OFF, OK
from edge_agent.law import LawConfig
from edge_agent.worker import Worker
from tclbase import keyexpr
from tclbase.zsession import open_session

FAULTS = ("pulled", "frozen", "garbage", "reset", "hot")
KEY = bytes(range(3, 35))


@pytest.fixture
def worker(router):
    w = Worker(client_factory(router), session_mode="shared").start()
    yield w
    w.stop()


def _close(agents, b):
    for a in agents:
        a.law.close()
    b.stop()


@pytest.mark.timeout(120)
def test_each_sensor_fault_ends_in_its_safe_state_and_recovers(worker, tmp_path):
    cfgs = []
    rooms = []
    for i, _ in enumerate(FAULTS):
        c, r = fleet(1, tmp_path, "iofault", seed=11 + i, pin0=2 + i, initial_mode="free")
        c[0].id = f"f{i}"
        cfgs += c
        rooms += r
    b = bench(rooms)
    agents = [worker.add_agent(c) for c in cfgs]
    try:
        assert wait_for(lambda: all(a.law.driver.state == OK for a in agents), 10.0)
        time.sleep(1.0)
        t0 = time.monotonic()
        for r, fault in zip(rooms, FAULTS):
            r.fault = fault
        seen: dict[int, dict[int, float]] = {i: {} for i in range(len(FAULTS))}
        relay_on_after_off = [0] * len(FAULTS)
        # OFF is reached within the ON run's lock-out: a running compressor still gets its min_on
        min_on_wall = cfgs[0].law.lockout_seconds()[0] / SPEEDUP
        while time.monotonic() - t0 < 7.0:
            for i, a in enumerate(agents):
                st = a.law.driver.state
                seen[i].setdefault(st, time.monotonic() - t0)
                if OFF in seen[i] and time.monotonic() - t0 > seen[i][OFF] + min_on_wall + 0.05:
                    relay_on_after_off[i] += rooms[i].on
            time.sleep(0.01)
        wall = lambda dev: dev / SPEEDUP   # noqa: E731
        for i, fault in enumerate(FAULTS):
            to_fallback = wall(SAFETY["max_age_s"] if fault not in ("frozen",) else 3 * SAFETY["stuck_s"])
            assert FALLBACK in seen[i], (fault, seen[i])
            assert seen[i][FALLBACK] <= to_fallback + 0.3, (fault, seen[i])
            assert OFF in seen[i] and seen[i][OFF] - seen[i][FALLBACK] <= wall(SAFETY["fault_timeout_s"]) + 0.3, \
                (fault, seen[i])
            assert relay_on_after_off[i] == 0 and rooms[i].on == 0, fault
            cnt = agents[i].counters
            assert cnt["io_alarm"] == OFF and cnt["sensor_alarms"] == 1 and cnt["io_off_ticks"] > 0, (fault, dict(cnt))
            assert cnt["io_fallback_ticks"] > 0 and cnt["relay_breaks"] == 0
        reasons = {f: [k for k in agents[i].counters if k.startswith("sensor_fault_")] for i, f in enumerate(FAULTS)}
        assert reasons == {"pulled": ["sensor_fault_missing"], "frozen": ["sensor_fault_stuck"],
                           "garbage": ["sensor_fault_garbage"], "reset": ["sensor_fault_not_ready"],
                           "hot": ["sensor_fault_range"]}, reasons
        for r in rooms:                      # the sensor comes back: the law runs again
            r.fault = None
        assert wait_for(lambda: all(a.law.driver.state == OK for a in agents), 5.0)
        assert wait_for(lambda: all(a.counters.get("sensor_recovered") == 1 and a.counters["io_alarm"] == OK
                                    for a in agents), 5.0)
    finally:
        _close(agents, b)


@pytest.mark.timeout(60)
def test_a_crashing_law_leaves_the_room_to_the_drivers_thermostat(worker, tmp_path):
    cfgs, rooms = fleet(1, tmp_path, "iocrash", initial_mode="free")
    b = bench(rooms)
    a = worker.add_agent(cfgs[0])
    try:
        assert wait_for(lambda: a.counters.get("io_anchored", 0) > 5, 10.0)

        def boom(*args, **kw):
            raise ZeroDivisionError("a bug in the law")
        a.law.runner.tick = boom
        assert wait_for(lambda: a.counters.get("io_law_stalled", 0) == 1, 3.0)
        temps = []
        t0 = time.monotonic()
        while time.monotonic() - t0 < 10.0:    # ~3 natural cycles
            temps.append(rooms[0].T)
            time.sleep(0.02)
        c = cfgs[0]
        assert a.counters["io_law_error"] > 50 and a.counters["relay_breaks"] == 0
        assert all(in_band(T, c.Ts, c.delta, margin=0.5) for T in temps), (min(temps), max(temps))
        assert max(temps) - min(temps) > 0.8 * c.delta, "the driver's thermostat should cycle the room"
    finally:
        _close([a], b)


@pytest.mark.timeout(60)
def test_no_lockout_break_at_the_relay_under_a_law_switching_at_2hz(worker, tmp_path):
    # an LED-like TCL cycling at 1 Hz, its law's own lock-outs off: the law asks two switches a second
    law = LawConfig(dt=0.05, samples_per_tick=2, lock_gain=0.5, max_rate_dev=0.2, min_on=0.0, min_off=0.0, guard=False)
    io = {"backend": "device", "relay": {"pin": 20, "pin_factory": "mock"},
          "indoor": {"kind": "ds18b20", "sensor_id": "00000000a2a2", "w1_dir": str(tmp_path)},
          "safety": {"min_on_s": 1.5, "min_off_s": 1.0, "max_cycles_per_hour": 3.0, "poll_s": 0.05,
                     "max_age_s": 5.0, "t_min": -50.0, "t_max": 100.0}}
    cfg = AgentConfig(id="fast", fleet="io2hz", f=1.0, d=0.5, law=law, initial_mode="free", io=io)
    room = Room(tmp_path, "00000000a2a2", 20, cfg.P, cfg.R, cfg.C, cfg.Ta, cfg.T0, active_high=True)
    b = Bench([room], speedup=1.0, write_s=0.002).start()
    a = worker.add_agent(cfg)
    asked = []
    orig = a.law.driver.submit

    def spy(samples, start, dt):
        asked.append(samples.copy())
        orig(samples, start, dt)
    a.law.driver.submit = spy
    try:
        time.sleep(12.0)
    finally:
        _close([a], b)
    import numpy as np
    seq = np.concatenate(asked)
    asked_hz = np.count_nonzero(np.diff(seq)) / (len(seq) * law.dt)
    on, off = room.shortest_runs()
    starts = [t for t, s in room.edges[1:] if s == 1]
    cnt = a.counters
    print(f"law asked {asked_hz:.2f} switches/s; relay: {len(room.edges) - 1} switches, shortest ON {on:.3f} s, "
          f"OFF {off:.3f} s; held {cnt.get('relay_held_min_on', 0)} / {cnt.get('relay_held_min_off', 0)} / "
          f"{cnt.get('relay_held_rate', 0)}")
    assert asked_hz >= 1.8
    assert cnt["relay_breaks"] == 0 and a.law.driver.guard.breaks == 0
    tol = 2 * b.max_dt
    assert on >= 1.5 - tol and off >= 1.0 - tol
    assert len(starts) == 3                        # 3 starts an hour, whatever the law asks
    assert cnt["relay_held_min_on"] > 0 and cnt["relay_held_min_off"] > 0 and cnt["relay_held_rate"] > 0


@pytest.mark.timeout(60)
def test_an_agent_whose_clock_is_off_the_fleets_falls_back_to_its_thermostat(worker, router):
    law = LawConfig(dt=1.0, samples_per_tick=10, lock_gain=0.01, max_rate_dev=0.2)
    mk = lambda i: AgentConfig(id=f"c{i}", fleet="ioclock", command_key=KEY, command_kid="k1", law=law,  # noqa: E731
                               speedup=100.0, initial_mode="free", io={"max_clock_offset_s": 1.0})
    good, bad = worker.add_agent(mk(0)), worker.add_agent(mk(1))
    bad.clock.fault(3.0, 0.0, time.time())          # its clock runs 3 s ahead of the fleet's
    zs = open_session(client_factory(router))
    signer = CommandSigner(KEY, "k1", "ioclock")
    body = {"epoch": time.time() - 10, "speedup": 100.0, "alpha": math.pi, "mode": "desync", "n": 2,
            "slots": {"c0": 0, "c1": 1}}
    try:
        t0 = time.monotonic()
        while time.monotonic() - t0 < 4.0:
            zs.put(keyexpr.cmd_state("ioclock"), signer.sign(body, ttl=30.0))
            time.sleep(0.2)
    finally:
        zs.close()
    assert good.mode == bad.mode == "desync"
    assert bad.clock_offset.estimate(bad.clock.local(time.time())) == pytest.approx(3.0, abs=0.2)
    assert abs(good.clock_offset.estimate(time.time())) < 0.2
    assert bad.counters["clock_unsynced_ticks"] > 10 and bad.tick_mode() == "thermostat"
    assert "clock_unsynced_ticks" not in good.counters and good.tick_mode() == "desync"
