"""edge_agent/examples/agent_device.toml: the example agent file of a real thermostat loads as it is,
and its [io] table drives the real I/O path — swapped only to gpiozero's mock pins and a fake 1-Wire
folder — against an emulated room: the driver reads the room's DS18B20 and enforces the example's
lock-outs at the relay."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
from helpers.io_bench import wait_for
from msgspec.structs import replace

from edge_agent.config import agent_config, load_toml
from edge_agent.io.bench import Room
from edge_agent.io.driver import IoDriver, relay_limits

pytestmark = pytest.mark.offline
EXAMPLE = Path(__file__).resolve().parents[1] / "edge_agent" / "examples" / "agent_device.toml"


def test_device_example_loads_as_a_device_agent():
    cfg = agent_config(load_toml(EXAMPLE), EXAMPLE.parent)
    io = cfg.io
    assert io.device and io.clock_bound_s == 1.0 and cfg.speedup == 1.0
    assert (io.relay.kind, io.relay.pin, io.relay.active_high, io.relay.pin_factory) == ("gpio", 17, False, "auto")
    assert (io.indoor.kind, io.indoor.sensor_id) == ("ds18b20", "0000075a1b2c")
    assert io.outdoor.kind == "file" and io.outdoor.path == "/run/tclfleet/outdoor.txt"
    assert io.watchdog.enabled and io.watchdog.path == "/dev/watchdog"
    assert cfg.command_key_file == str(EXAMPLE.parent / "fleet.key.pub")
    # the relay guard takes the law's lock-outs and the file's starts per hour
    assert relay_limits(io, cfg.law, cfg.f) == (180.0, 180.0, 6.0)


def test_device_example_reads_its_sensor_and_holds_its_lockouts_on_the_bench(tmp_path):
    cfg = agent_config(load_toml(EXAMPLE), EXAMPLE.parent)
    io = cfg.io
    # the bench stands in for the board: mock pins, a fake /sys/bus/w1/devices; no watchdog device
    io = replace(io, relay=replace(io.relay, pin_factory="mock"), indoor=replace(io.indoor, w1_dir=str(tmp_path)),
                 outdoor=replace(io.outdoor, kind="none", path=None), watchdog=replace(io.watchdog, enabled=False),
                 safety=replace(io.safety, poll_s=0.02))
    room = Room(tmp_path, io.indoor.sensor_id, io.relay.pin, cfg.P, cfg.R, cfg.C, cfg.Ta, 26.3,
                active_high=io.relay.active_high)
    lo, hi = cfg.Ts - cfg.delta / 2, cfg.Ts + cfg.delta / 2
    d = IoDriver(io, relay_limits(io, cfg.law, cfg.f), (lo, hi), name=cfg.id)
    try:
        # a driver starts on its local thermostat, and trusts the sensor after recover_readings good ones
        assert wait_for(lambda: d.state == 0, 5.0), d.counts
        assert d.reading == pytest.approx(26.3, abs=1 / 16)
        assert room.on == 0       # opened de-energised (active-low: the pin high)
        # the law asks ON, then OFF 1 s later: the relay holds ON for the example's 180-s minimum
        d.submit(np.ones(1, dtype=np.int8), time.monotonic(), 0.5)
        assert wait_for(lambda: room.on == 1, 2.0)
        d.submit(np.zeros(4, dtype=np.int8), time.monotonic(), 0.5)
        time.sleep(1.0)
        assert room.on == 1 and d.counts.get("relay_held_min_on", 0) >= 1, d.counts
    finally:
        d.shutdown()
    assert room.on == 0 and d.guard.breaks == 0
