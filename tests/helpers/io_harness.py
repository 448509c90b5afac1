"""A fleet run of device agents judged by the fleet harness's own checkers.

:class:`DeviceFleetRun` is the harness's :class:`tclfleet.fleet.run.FleetRun` (its router, observer,
history, coordinator process with its signed commands and regulation frames, nemesis) with one
difference: its agents are hosted by :mod:`helpers.io_worker` processes — device agents (``[io]
backend = "device"``: relays on gpiozero's mock pins, DS18B20s read through w1thermsensor) each
wired to an emulated room in the same process. Everything else is the harness's code, used as it
is: :func:`run_device_fleet` records the run into the harness's history and judges it with
:func:`tclfleet.fleet.checkers.judge`, plus :func:`lockout_verdict` (the harness has no lock-out
checker: the rooms' pins are the judge, and each relay's ``relay_breaks`` counter).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

from helpers.io_bench import device_io
from tclbase import topology
from tclfleet.fleet.history import HISTORY_FILE, load_history
from tclfleet.fleet.run import FleetRun
from tclfleet.fleet.runsetup import agent_config, worker_spec, write_spec
from tclfleet.fleet.scenario import FleetScenario
from tclfleet.fleet.verdict import Verdict

WORKER = Path(__file__).resolve().with_name("io_worker.py")
PIN0 = 2            # BCM 2..27 on each worker's mock factory (a Pi's header: at most 26 agents a worker)
PINS = 26


class DeviceFleetRun(FleetRun):
    """A :class:`FleetRun` whose agents are device agents on mock pins with emulated rooms.

    ``safety``: overrides of ``[io.safety]`` (device s); ``bench``: the rooms' stepping
    (``step_s``, ``write_s``, wall s); ``per_worker``: agents per device worker process (one
    Pi's GPIO header: at most 26)."""

    def __init__(self, sc: FleetScenario, out: Path, safety: dict | None = None, bench: dict | None = None,
                 per_worker: int = PINS) -> None:
        super().__init__(sc, out, progress=False)
        if not 1 <= per_worker <= PINS:
            raise ValueError(f"per_worker must be in [1, {PINS}] (mock pins {PIN0}..{PIN0 + PINS - 1}), got {per_worker}")
        self.safety = safety or {}
        self.bench = {"step_s": 0.01, "write_s": 0.05, **(bench or {})}
        self.per_worker = per_worker
        self.dumps: list[Path] = []

    def start_agents(self) -> None:
        sc = self.sc
        ids = sc.agent_ids()
        edges = topology.make(sc.topology, sc.n, seed=sc.seed, k=int(sc.topo_opts["k"]),
                              chords=int(sc.topo_opts["chords"]), p=sc.topo_opts["p"])
        nb = topology.neighbours(sc.n, edges)
        for k in range(0, sc.n, self.per_worker):
            name = f"w{self._worker_no}"
            self._worker_no += 1
            group = ids[k:k + self.per_worker]
            w1 = self.out / "w1" / name      # this worker's fake /sys/bus/w1/devices
            for j, a in enumerate(group):
                i = k + j
                self.neighbours[a] = [ids[x] for x in nb[i]]
                cfg = agent_config(sc, i, self.neighbours[a], self.epoch, self.keys)
                cfg["io"] = device_io(w1, PIN0 + j, self.safety)
                self.agent_cfg[a] = cfg
                self.agent_host[a] = 0
            endpoints = [self.site_endpoints[self._worker_no % len(self.site_endpoints)]]
            spec = worker_spec(sc, name, endpoints, [self.agent_cfg[a] for a in group])
            dump = self.out / "rooms" / f"{name}.json"
            spec.update(bench={"speedup": sc.speedup, **self.bench}, dump=str(dump))
            path = write_spec(self.out, name, spec)
            self.sup.start(name, "worker", [sys.executable, str(WORKER), str(path)], agents=group)
            self.dumps.append(dump)
            self.worker_site[name] = endpoints[0]
            for a in group:
                self.agent_proc[a] = name
            self.proc_agents[name] = list(group)
            self.history.event("process_start", None, process=name, agents=group)

    def rooms(self) -> tuple[list[dict], dict[str, dict]]:
        """The rooms' records and the agents' final counters, from every worker's dump."""
        rooms, counters = [], {}
        for p in self.dumps:
            if not p.exists():
                raise RuntimeError(f"{p}: the device worker wrote no record (see {self.out / 'logs'})")
            d = json.loads(p.read_text())
            rooms += d["rooms"]
            counters.update(d["counters"])
        return rooms, counters


def lockout_verdict(rooms: list[dict], counters: dict[str, dict]) -> Verdict:
    """Every run seen on every relay pin at least the law's lock-out (within two bench steps: a room
    sees its pin at its own steps), and no relay's ``relay_breaks``."""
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
                bad.append({"agent": r["agent"], "run": what, "shortest_s": x, "lockout_s": lock})
        n = counters.get(r["agent"], {}).get("relay_breaks", 0)
        if n:
            breaks[r["agent"]] = n
    switches = sum(r["switches"] for r in rooms)
    passed = bool(rooms) and not bad and not breaks and switches > 0
    summary = (f"{len(rooms)} relays, {switches} switches on the pins: {len(bad)} runs shorter than the lock-out, "
               f"{sum(breaks.values())} relay breaks" + (f"; tightest: {worst[0]} {worst[1]} run "
                                                          f"{worst[2]:+.1f} s over its lock-out" if worst else ""))
    return Verdict("lockout", passed, summary, {"short_runs": bad[:20], "breaks": breaks, "switches": switches})


def room_comfort(rooms: list[dict]) -> dict[str, float]:
    """The rooms' own (true) time outside the band, °C·min per room-hour: mean and worst, and the worst
    excursion, °C."""
    per = {r["agent"]: r["dm"] / r["hours"] for r in rooms if r["hours"] > 0}
    return {"mean_dm_per_h": sum(per.values()) / max(len(per), 1), "worst_dm_per_h": max(per.values(), default=0.0),
            "worst_C": max((r["worst_C"] for r in rooms), default=0.0)}


def run_device_fleet(sc: FleetScenario, out: Path, **kw: Any) -> dict[str, Any]:
    """Run ``sc`` with device agents into ``out`` and judge it: ``{"verdicts": {name: Verdict}, "run":
    the history (Run), "rooms", "counters", "comfort_true", "info"}``; ``verdicts.json`` in ``out``."""
    from tclfleet.fleet.checkers import judge

    out.mkdir(parents=True, exist_ok=True)
    run = DeviceFleetRun(sc, out, **kw)
    try:
        info = run.execute()
    finally:
        run.close()
    hist = load_history(out / HISTORY_FILE, sc)
    verdicts = judge(hist, sc, info["valid_alphas"], progress=False)
    rooms, counters = run.rooms()
    verdicts.append(lockout_verdict(rooms, counters))
    (out / "verdicts.json").write_text(json.dumps([v.as_json() for v in verdicts], indent=1, default=str))
    return {"verdicts": {v.name: v for v in verdicts}, "run": hist, "rooms": rooms, "counters": counters,
            "comfort_true": room_comfort(rooms), "info": info}
