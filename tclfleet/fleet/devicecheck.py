"""The judgements of a device fleet (``[fleet] io = "mock_devices"``, :mod:`tclfleet.fleet.devices`),
from the rooms' records its device workers wrote when the run ended (history events
``device_rooms``, one per worker; ``device_rooms_missing`` where a worker wrote none):

* :func:`check_lockout` (``[checkers] enabled = [..., "lockout"]``): every complete ON and OFF run
  seen on every relay pin lasts at least the law's lock-out (within two room steps: a room sees its
  pin at its own steps), no relay counted a ``relay_breaks``, the pins switched at all, and every
  worker not killed by the nemesis left its record;
* :func:`check_comfort`: the harness's comfort checker on the agents' telemetry and, for a device
  fleet, the same limit on the rooms' true temperatures (:func:`room_comfort`): a sensor or an
  estimator that reads well while the room drifts fails the run.
"""

from __future__ import annotations

import math
from typing import Any

from . import powercheck
from .history import Run
from .scenario import FleetScenario
from .verdict import Verdict


def room_records(run: Run) -> tuple[list[dict], dict[str, dict], list[dict]]:
    """The rooms' records, the agents' final counters (from the same workers) and the workers that
    wrote none (``{"process", "agents", "killed"}``: killed by the nemesis or not)."""
    killed = {e["detail"].get("process") for e in run.events_of("process_kill")}
    rooms: list[dict] = []
    counters: dict[str, dict] = {}
    for e in run.events_of("device_rooms"):
        rooms += e["detail"]["rooms"]
        counters.update(e["detail"]["counters"])
    missing = [{"process": d.get("process"), "agents": len(d.get("agents", [])), "killed": d.get("process") in killed}
               for d in (e["detail"] for e in run.events_of("device_rooms_missing"))]
    return rooms, counters, missing


def lockout_judgement(rooms: list[dict], counters: dict[str, dict], missing: list[dict] | None = None) -> Verdict:
    """The ``lockout`` verdict on rooms' records (:func:`tclfleet.fleet.device_worker.room_record`)."""
    missing = missing or []
    bad, breaks, worst = [], {}, None
    for r in rooms:
        tol = 2 * r["max_dt_s"]
        for what, lock in (("on", r["lockout_on_s"]), ("off", r["lockout_off_s"])):
            x = r[f"shortest_{what}_s"]
            if x is None:
                continue
            margin = x - lock
            if worst is None or margin < worst[2]:
                worst = (r["agent"], what, margin)
            if x < lock - tol:
                bad.append({"agent": r["agent"], "run": what, "shortest_s": x, "lockout_s": lock, "tol_s": tol})
        n = counters.get(r["agent"], {}).get("relay_breaks", 0)
        if n:
            breaks[r["agent"]] = n
    switches = sum(r["switches"] for r in rooms)
    lost = [m for m in missing if not m["killed"]]
    passed = bool(rooms) and not bad and not breaks and switches > 0 and not lost
    summary = (f"{len(rooms)} relays, {switches} switches on the pins: {len(bad)} runs shorter than the lock-out, "
               f"{sum(breaks.values())} relay breaks" + (f"; tightest: {worst[0]} {worst[1]} run "
                                                          f"{worst[2]:+.1f} s over its lock-out" if worst else ""))
    if missing:
        summary += (f"; {len(missing)} workers left no record ({len(missing) - len(lost)} of them killed by the "
                    f"nemesis, {sum(m['agents'] for m in missing)} agents unjudged)")
    if not rooms:
        summary = "no rooms' records in the history (not a device fleet, or every record lost)"
    return Verdict("lockout", passed, summary, {"short_runs": bad[:20], "n_short_runs": len(bad), "breaks": breaks,
                                                "switches": switches, "relays": len(rooms), "missing": missing})


def check_lockout(run: Run, sc: FleetScenario) -> Verdict:
    """Lock-outs at the relays of a device fleet, judged from its rooms' records."""
    return lockout_judgement(*room_records(run))


def room_comfort(rooms: list[dict]) -> dict[str, Any]:
    """The rooms' own (true) time outside their band, °C·min per room-hour: the mean, the worst room
    and the worst excursion, °C."""
    per = {r["agent"]: r["dm"] / r["hours"] for r in rooms if r["hours"] > 0}
    worst_room = max(per, key=per.__getitem__) if per else None
    return {"rooms": len(per), "mean_dm_per_h": sum(per.values()) / len(per) if per else math.nan,
            "worst_dm_per_h": per[worst_room] if per else math.nan, "worst_room": worst_room,
            "worst_C": max((r["worst_C"] for r in rooms), default=math.nan)}


def check_comfort(run: Run, sc: FleetScenario) -> Verdict:
    """:func:`tclfleet.fleet.powercheck.check_comfort` on the telemetry; for a device fleet the rooms'
    true temperatures are judged by the same limit too (mean and worst room)."""
    v = powercheck.check_comfort(run, sc)
    if sc.io != "mock_devices":
        return v
    limit = sc.checkers.comfort_dm_per_h_max
    rc = room_comfort(room_records(run)[0])
    ok = rc["rooms"] > 0 and rc["mean_dm_per_h"] <= limit and rc["worst_dm_per_h"] <= limit
    summary = (f"{v.summary}; rooms (true): mean {rc['mean_dm_per_h']:.2f}, worst {rc['worst_room']} "
               f"{rc['worst_dm_per_h']:.2f} °C·min per room-hour, worst excursion {rc['worst_C']:.2f} °C")
    return Verdict(v.name, v.passed and ok, summary, {**v.details, "rooms_true": rc}, figure=v.figure)
