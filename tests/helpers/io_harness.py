"""A device fleet (``[fleet] io = "mock_devices"``) run by the fleet harness, as ``tclfleet fleet run``
runs it (:func:`tclfleet.fleet.run.run_fleet`: the run folder, the checkers, the report), and what
the tests read back: the verdicts, the history, the rooms' records and the agents' final counters
(:mod:`tclfleet.fleet.devicecheck`)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from tclfleet.fleet.devicecheck import room_comfort, room_records
from tclfleet.fleet.history import HISTORY_FILE, load_history
from tclfleet.fleet.run import run_fleet
from tclfleet.fleet.scenario import FleetScenario
from tclfleet.fleet.verdict import Verdict

# [devices] of the small 20x device fleets of the tests: the rooms step every 0.2 device s and
# rewrite their sensors every device s; a sensor is faulty after 3 wall s without a good reading
# (a loaded 2-core host)
DEVICES_20X: dict[str, Any] = {"write_s": 0.05, "safety": {
    "poll_s": 0.1, "max_age_s": 60.0, "stuck_s": 300.0, "fault_timeout_s": 600.0, "stall_s": 60.0}}


def run_device_fleet(sc: FleetScenario, out: Path) -> dict[str, Any]:
    """Run ``sc`` (a device fleet) into the new folder ``out`` and judge it: ``{"ok", "verdicts":
    {name: Verdict}, "run": the history (Run), "rooms", "counters", "missing", "comfort_true", "info"}``."""
    assert sc.io == "mock_devices", sc.io
    ok, out = run_fleet(sc, out, progress=False)
    doc = json.loads((out / "verdicts.json").read_text())
    verdicts = {v["name"]: Verdict(v["name"], v["passed"], v["summary"], v["details"]) for v in doc["verdicts"]}
    hist = load_history(out / HISTORY_FILE, sc)
    rooms, counters, missing = room_records(hist)
    return {"ok": ok, "verdicts": verdicts, "run": hist, "rooms": rooms, "counters": counters, "missing": missing,
            "comfort_true": room_comfort(rooms), "info": json.loads((out / "run.json").read_text())}
