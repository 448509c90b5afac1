"""A worker process of device agents (``[fleet] io = "mock_devices"``, :mod:`tclfleet.fleet.devices`):
like :mod:`tclfleet.fleet.worker_main` it hosts the agents of its spec on its Zenoh session(s), but
each agent has an ``[io]`` table (``backend = "device"``: a relay on gpiozero's mock pins, a DS18B20
read through w1thermsensor) and this process also runs their emulated rooms
(:mod:`edge_agent.io.bench`) — the mock pins exist only in the process that drives them. The relay
pin drives the room, the room writes the sensor's sysfs file.

    python -m tclfleet.fleet.device_worker SPEC.json

Besides a worker spec, SPEC carries ``bench`` ({"speedup", "write_s"}) and ``dump`` (a JSON
path). On SIGTERM the rooms stop first (what they saw is what the agents did while the fleet ran,
not the relays forced OFF at exit), then every relay is de-energised; then each room's record
(:func:`room_record`) and the agents' counters are written to ``dump`` — atomically, and before the
Zenoh sessions close, which can outlast a supervisor's grace on a loaded machine — and the agents stop.
"""

from __future__ import annotations

import json
import math
import signal
import sys
import time
from pathlib import Path

from edge_agent.io.bench import Bench, Room, excursion


class MeteredRoom(Room):
    """A room that also integrates its own time outside the deadband ``[Ts ∓ delta/2]`` (°C·min),
    the true comfort (the agents' telemetry carries their estimate)."""

    def __init__(self, *a, band: tuple[float, float], **kw) -> None:
        self._written: int | None = None     # the value in the sensor's file, 1/16 °C
        self.rewrites_skipped = 0
        super().__init__(*a, **kw)
        self.band = band
        self.dm = 0.0
        self.worst = 0.0

    def write(self) -> None:
        """The sensor's file, rewritten only when its text changes: a DS18B20 reads in steps of
        1/16 °C, and rewriting the same two lines (a third of a device worker's CPU, most of it
        the rename) changes nothing its reader sees. A fault always writes (or removes) it."""
        if self.fault is None:
            v = int(round(self.T * 16))
            if v == self._written:
                self.rewrites_skipped += 1
                return
            self._written = v
        else:
            self._written = None
        super().write()

    def segment(self, T0: float, Teq: float, L: float) -> None:
        # each exact run of the room, integrated in closed form (edge_agent.io.bench.excursion)
        area, worst = excursion(T0, Teq, self.tau, L, *self.band)
        self.dm += area / 60.0
        self.worst = max(self.worst, worst)


def room_record(agent_id: str, room: MeteredRoom, cfg, max_dt: float) -> dict:
    """What the lock-out and comfort judgements read (:mod:`tclfleet.fleet.devicecheck`): the
    shortest complete ON and OFF runs seen on the pin (device s; ``None``: no complete run), the
    law's lock-outs, the switches seen, the longest room step (the runs' resolution), the room's
    time outside its band and its meter."""
    on, off = room.shortest_runs()
    lo_on, lo_off = cfg.law.lockout_seconds()
    fin = lambda x: x if math.isfinite(x) else None   # noqa: E731  (JSON has no inf)
    return {"agent": agent_id, "pin": cfg.io.relay.pin, "shortest_on_s": fin(on), "shortest_off_s": fin(off), "lockout_on_s": lo_on,
            "lockout_off_s": lo_off, "switches": len(room.edges), "max_dt_s": max_dt, "T": room.T,
            "hours": room.t / 3600.0, "dm": room.dm, "worst_C": room.worst, "on_time_s": room.on_time,
            "energy_kWh": room.P * room.on_time / 3600.0, "rewrites_skipped": room.rewrites_skipped}


def write_record(path: Path, doc: dict) -> None:
    """``doc`` to ``path`` as JSON, atomically (a reader sees the whole record or none)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(doc))
    tmp.replace(path)


def main(argv: list[str] | None = None) -> int:
    from edge_agent.worker import Worker

    from .spec import read_spec, stop_event, zenoh_factory
    from .worker_main import agent_config, check_state, host_grant

    spec = read_spec(argv, "tclfleet.fleet.device_worker")
    if spec is None:
        return 2
    done = stop_event()          # chained behind the relays' SIGTERM handler (edge_agent.io.safety.ExitGuard)
    try:
        grant, keyring = host_grant(spec)
        check_state(spec)
        cfgs = [agent_config(d) for d in spec["agents"]]
    except (OSError, ValueError) as e:
        print(f"tclfleet.fleet.device_worker: {e}", file=sys.stderr)
        return 2
    rooms = {}
    for c in cfgs:
        ind, rel = c.io.indoor, c.io.relay
        rooms[c.id] = MeteredRoom(ind.w1_dir, ind.sensor_id, rel.pin, c.P, c.R, c.C, c.Ta, c.T0,
                                  active_high=rel.active_high, band=(c.Ts - c.delta / 2, c.Ts + c.delta / 2))
    b = spec["bench"]
    bench = Bench(list(rooms.values()), speedup=b["speedup"], write_s=b["write_s"])
    bench.record = False
    bench.start()
    w = Worker(zenoh_factory(spec), session_mode=spec["session_mode"], open_pace_s=spec.get("open_pace_s", 0.01),
               open_deadline_s=spec.get("open_deadline_s", 0.0), transport=spec.get("transport", "agent"),
               host_name=spec.get("host_name"), host_grant=grant, grant_keyring=keyring)
    for c in cfgs:
        if done.is_set():
            break
        w.add_agent(c)
    w.start()
    # SIGTERM: freeze the rooms, then the relays' handler (every relay OFF) hands on to ``done``
    relays_off = signal.getsignal(signal.SIGTERM)

    def on_term(signum, frame):
        bench.stop()
        if callable(relays_off):
            relays_off(signum, frame)
        done.set()
    signal.signal(signal.SIGTERM, on_term)
    print(f"device worker up: {len(w.agents)} agents on mock pins, rooms at {b['speedup']:g}x", flush=True)
    done.wait()
    bench.stop()
    records = [room_record(c.id, rooms[c.id], c, bench.max_dt) for c in cfgs if c.id in w.agents]
    counters = {a.id: dict(a.counters) for a in w.agents.values()}
    # the record first: closing 25 Zenoh sessions can outlast the supervisor's grace on a loaded
    # machine (SIGKILL then), and what the rooms saw is complete already
    write_record(Path(spec["dump"]), {"rooms": records, "counters": counters, "max_dt_s": bench.max_dt})
    t = time.monotonic()
    for a in list(w.agents.values()):
        a.law.close()
    w.stop()
    print(f"device worker stopped in {time.monotonic() - t:.2f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
