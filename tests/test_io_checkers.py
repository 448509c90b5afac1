"""The closed-loop device fleet judged by the fleet harness's own checkers (issue 29).

24 device agents (``[fleet] io = "mock_devices"``: relays on gpiozero's mock pins, DS18B20s read
through w1thermsensor from a fake sysfs tree, each wired to an emulated room) in one device worker
process (:mod:`tclfleet.fleet.device_worker`), over real Zenoh, run as ``tclfleet fleet run`` runs a
scenario (its router, observer, history, coordinator process signing the phases, its forged and
replayed commands). The recorded history is judged by the same checkers as an emulated fleet's —
consensus, desync, comfort (on the rooms' true temperatures too), liveness, command safety — and
the rooms' pins by the lockout checker (every run at least the law's lock-out, no relay breaks)."""

from __future__ import annotations

import pytest
from helpers.fleet_toml import fleet_scenario
from helpers.io_harness import DEVICES_20X, run_device_fleet

from tclfleet.fleet.scenario import parse_fleet_scenario

SCENARIO = fleet_scenario("""
name = "t_io_checkers"
seed = 5
duration_s = 46
[fleet]
n = 24
hosting = "shared"
io = "mock_devices"
agents_per_worker = 24
topology = "ring_chords"
chords = 2
[[phases]]
t_s = 0
mode = "sync"
[[phases]]
t_s = 12
mode = "desync"
[checkers]
enabled = ["consensus", "desync", "comfort", "liveness", "command_safety", "lockout"]
converge_within_s = 10
settle_s = 18
""", devices=DEVICES_20X)


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_device_fleet_passes_the_fleet_checkers(tmp_path):
    sc = parse_fleet_scenario(SCENARIO)
    res = run_device_fleet(sc, tmp_path / sc.name)
    v = res["verdicts"]
    for name, verdict in v.items():
        print(f"{name}: {'PASS' if verdict.passed else 'FAIL'}: {verdict.summary}")
    print(f"rooms (true temperatures): {res['comfort_true']}")
    cnt = res["counters"]
    assert len(cnt) == sc.n and all(c.get("io_anchored", 0) > 50 for c in cnt.values()), "not every agent read its sensor"
    assert not any(c.get("io_alarm") or c.get("sensor_off") or c.get("clock_unsynced_ticks") for c in cnt.values())
    assert set(v) == set(sc.checkers.enabled)
    failed = {k: x.summary for k, x in v.items() if not x.passed}
    assert not failed, failed
    assert res["ok"] and len(res["rooms"]) == sc.n and not res["missing"]
    # the synchronised phase really was synchronised (the desync checker shows it, not judged)
    sync = [p for p in v["desync"].details["phases"] if p["phase"] == "sync"]
    assert sync and sync[0]["fluct_pct"] > 50, v["desync"].details
    # and the rooms themselves (their true temperatures, not the agents' estimates) by the same limit:
    # the comfort checker judged them
    limit = sc.checkers.comfort_dm_per_h_max
    assert v["comfort"].details["rooms_true"]["rooms"] == sc.n
    assert res["comfort_true"]["worst_dm_per_h"] <= limit, res["comfort_true"]
