"""Device hosting of a fleet run (``[fleet] io = "mock_devices"``): the agents are device agents —
``[io] backend = "device"``, a relay on gpiozero's mock pins and a DS18B20 read through
w1thermsensor from a fake sysfs tree — each wired to an emulated room, and their worker processes
are :mod:`tclfleet.fleet.device_worker` (the rooms run beside the agents: mock pins exist only in
the process that drives them). Everything else is the harness as it is: router, observer, history,
coordinator, nemesis, checkers.

The harness's hooks (:class:`tclfleet.fleet.runagents.AgentControl`) call in here:

* :func:`worker_entry`, for each worker spawned: gives each of its agents (at most
  :data:`PINS`, a Pi's header) the relay pin ``BCM 2 + its place`` and a DS18B20 in the worker's
  own 1-Wire folder (``w1/<worker>`` of the run folder), and names the worker's entry point and
  its rooms' record (``rooms/<worker>.json``);
* :func:`stop_workers`, when the run ends, before the supervisor's shutdown: each device worker
  is sent SIGTERM and given :func:`record_grace_s` to write its record (it writes it before it
  closes its sessions), then every record goes into the history as a ``device_rooms`` event (a
  worker that wrote none: ``device_rooms_missing``) — what the ``lockout`` checker and the rooms'
  true comfort are judged from (:mod:`tclfleet.fleet.devicecheck`), ``tclfleet fleet report``
  included.
"""

from __future__ import annotations

import json
import logging
import signal
import time
from pathlib import Path
from typing import Any

from msgspec.structs import asdict

from tclbase.schema.fleet import MAX_DEVICES_PER_WORKER

log = logging.getLogger("tclfleet.fleet.devices")

WORKER_TARGET = "tclfleet.fleet.device_worker:main"
PIN0 = 2                      # BCM 2..27 on each worker's mock factory
PINS = MAX_DEVICES_PER_WORKER
# the harness's [io.safety] for a device fleet, device s: a 20x fleet on a loaded 2-core machine
# (a sensor is faulty after 3 wall s without a good reading)
FLEET_SAFETY = {"poll_s": 0.2, "max_age_s": 60.0, "stuck_s": 300.0, "fault_timeout_s": 600.0, "stall_s": 60.0}


def sensor_id(pin: int) -> str:
    """The DS18B20 of the agent on ``pin`` (its sysfs folder ``28-<id>``)."""
    return f"{0x75a0000 + pin:012x}"


def device_io(w1_dir: str | Path, pin: int, safety: dict | None = None, **kw: Any) -> dict:
    """The ``[io]`` table of a device agent on mock pin ``pin`` (active-low, as most relay boards),
    its DS18B20 numbered after the pin in ``w1_dir``; ``safety``: its ``[io.safety]``."""
    return {"backend": "device", "relay": {"pin": pin, "pin_factory": "mock", "active_high": False},
            "indoor": {"kind": "ds18b20", "sensor_id": sensor_id(pin), "w1_dir": str(w1_dir)},
            "safety": dict(safety or {}), **kw}


def fleet_safety(sc) -> dict:
    """The agents' ``[io.safety]`` of scenario ``sc``: the keys ``[devices.safety]`` gives (as
    validated) over :data:`FLEET_SAFETY`; the rest are ``[io.safety]``'s defaults."""
    from msgspec import UNSET

    table = sc.devices.safety if sc.devices is not None else UNSET
    if table is UNSET:
        return dict(FLEET_SAFETY)
    given = (sc.source.get("devices") or {}).get("safety") or {}
    decoded = asdict(table)
    return {**FLEET_SAFETY, **{k: decoded[k] for k in given}}


def worker_entry(run, name: str, agents: list[str]) -> tuple[str, dict[str, Any]]:
    """Worker ``name`` of ``run`` hosts ``agents`` as device agents: their configurations get their
    ``[io]`` tables (pins ``PIN0 + place``), and the worker's spec its rooms' bench and record
    path. Returns the worker's entry point and what its spec carries besides the harness's."""
    if len(agents) > PINS:
        raise ValueError(f"worker {name}: {len(agents)} device agents, at most {PINS} per worker "
                         f"(mock pins {PIN0}..{PIN0 + PINS - 1})")
    sc, out = run.sc, Path(run.out)
    w1, safety = out / "w1" / name, fleet_safety(sc)     # this worker's fake /sys/bus/w1/devices
    for j, a in enumerate(agents):
        run.agent_cfg[a]["io"] = device_io(w1, PIN0 + j, safety)
    dump = out / "rooms" / f"{name}.json"
    dumps = run.__dict__.setdefault("device_dumps", {})
    dumps[name] = dump
    return WORKER_TARGET, {"bench": {"speedup": sc.speedup, "write_s": sc.devices.write_s}, "dump": str(dump)}


def record_grace_s(workers: int) -> float:
    """How long the device workers of a run are given, together, to write their rooms' records
    after SIGTERM: generous (a worker freezes its rooms and writes one file first, but on a loaded
    2-core machine its main thread may wait seconds for the GIL behind 25 agents)."""
    return 30.0 + 2.0 * workers


def stop_workers(run) -> dict[str, int]:
    """End ``run``'s device workers, each given the time to write its rooms' record, and record every
    record into the history (events ``device_rooms``, ``device_rooms_missing``). Returns counts."""
    dumps: dict[str, Path] = getattr(run, "device_dumps", {})
    if not dumps:
        return {"records": 0, "missing": 0}
    sup = run.sup

    def alive(n: str) -> bool:
        c = sup.children.get(n)
        return c is not None and c.alive()
    live = [n for n in dumps if alive(n)]
    for n in live:
        sup.signal(n, signal.SIGCONT)
        sup.signal(n, signal.SIGTERM)
    end = time.monotonic() + record_grace_s(len(live))
    while time.monotonic() < end and any(not dumps[n].exists() and alive(n) for n in live):
        time.sleep(0.1)
    counts = {"records": 0, "missing": 0}
    for n, path in dumps.items():
        try:
            doc = json.loads(path.read_text())
        except (OSError, ValueError) as e:
            agents = run.proc_agents.get(n, [])
            log.warning("device worker %s wrote no rooms' record (%s): %d agents unjudged", n, e, len(agents),
                        extra={"process": n, "agents": len(agents)})
            run.history.event("device_rooms_missing", None, process=n, agents=agents, error=str(e))
            counts["missing"] += 1
            continue
        run.history.event("device_rooms", None, process=n, rooms=doc["rooms"], counters=doc["counters"],
                          max_dt_s=doc.get("max_dt_s"))
        counts["records"] += 1
    log.info("device workers: %d records, %d missing", counts["records"], counts["missing"], extra=counts)
    return counts
