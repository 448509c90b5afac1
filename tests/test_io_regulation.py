"""One PJM RegD hour followed by a closed-loop device fleet, scored by the fleet harness (issue 29).

The live regulation of tclfleet/scenarios/fleet_regulation.toml (20x speed, a 2-s control tick,
energy counters every 10 fleet s, the coordinator process signing one signal frame every 2 fleet s)
with device agents: relays on gpiozero's mock pins, DS18B20s read through w1thermsensor, each wired
to an emulated room (:mod:`helpers.io_harness`). The response is metered from the agents' energy
counters — on a device, the rated power over the time the relay was ON — and scored by PJM Manual
12 by the harness's regulation checker; comfort, liveness, command safety and lock-outs (on the
rooms' pins) are judged beside it.

A small fleet is coarse: one TCL is 1/N of the baseline Σ P d, and the flexibility 50 TCLs can hold
for ``reg_hold`` is ~15 % of it (~3.5 compressors), so the 10-s ripple is a large part of the
capacity; a larger capacity only saturates (30 %: 58 % of ticks saturated, composite 0.58). Measured
on this 2-core machine: 0.825 (the emulated fleet of the same scenario: 0.840; 100 device agents:
0.837) — below issue 29's 0.90 target, which a fleet this small does not reach on this hour (the
simulator: 0.75 at N = 50, 0.94 at N = 300; docs/thermostat.md, results). The test holds the device
path to what its size delivers: composite >= 0.75, every other checker passing."""

from __future__ import annotations

import pytest
from helpers.fleet_toml import fleet_scenario
from helpers.io_harness import run_device_fleet

from tclfleet.fleet.scenario import parse_fleet_scenario

N = 50
PER_WORKER = 25     # a Pi's header has 26 GPIOs: two device worker processes
CAPACITY = 0.15
# the rooms step every 0.4 device s and rewrite their sensors every 2 device s (a DS18B20 converts in 0.75 s)
BENCH = {"step_s": 0.02, "write_s": 0.1}
SAFETY = {"poll_s": 0.2, "max_age_s": 60.0, "stuck_s": 300.0, "fault_timeout_s": 600.0, "stall_s": 60.0}

SCENARIO = fleet_scenario(f"""
name = "t_io_regulation"
seed = 5
duration_s = 210
[fleet]
n = {N}
agents_per_worker = {PER_WORKER}
[[phases]]
t_s = 0
mode = "sync"
[[phases]]
t_s = 15
mode = "desync"
[[phases]]
t_s = 30
mode = "regulate"
[regulation]
signal = "pjm:2017-08-02:20"
capacity = {CAPACITY}
period_s = 2
[coordinator]
ttl_s = 10
resign_every_s = 2
[checkers]
enabled = ["regulation", "comfort", "command_safety", "liveness"]
regulation_min_composite = 0.75
regulation_settle_s = 10
""", base="regulating")


@pytest.mark.slow
@pytest.mark.timeout(420)
def test_device_fleet_regulates_one_pjm_hour(tmp_path):
    sc = parse_fleet_scenario(SCENARIO)
    res = run_device_fleet(sc, tmp_path / sc.name, safety=SAFETY, per_worker=PER_WORKER, bench=BENCH)
    v = res["verdicts"]
    for name, verdict in v.items():
        print(f"{name}: {'PASS' if verdict.passed else 'FAIL'}: {verdict.summary}")
    reg = v["regulation"].details
    print(f"composite {reg.get('composite')}, capacity {reg.get('capacity_kW')} kW of baseline "
          f"{reg.get('baseline_kW')} kW; rooms (true temperatures): {res['comfort_true']}")
    cnt = res["counters"]
    assert len(cnt) == N and not any(c.get("io_alarm") or c.get("sensor_off") for c in cnt.values())
    assert all(c.get("sig_applied", 0) > 1000 for c in cnt.values()), "every agent follows the signed signal"
    failed = {k: x.summary for k, x in v.items() if not x.passed}
    assert not failed, failed
    assert reg["composite"] >= 0.75
    assert res["comfort_true"]["worst_dm_per_h"] <= sc.checkers.comfort_dm_per_h_max, res["comfort_true"]
