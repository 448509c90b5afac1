"""Device agents for the tests/test_io_*.py modules: agents on gpiozero's mock pins, each wired
to an emulated room (edge_agent.io.bench) through a fake 1-Wire sysfs tree."""

from __future__ import annotations

import math
import time

from edge_agent.config import AgentConfig
from edge_agent.io.bench import Bench, Room
from edge_agent.law import LawConfig
from tclbase import topology
from tclfleet.fleet import devices
from tclfleet.fleet.devices import sensor_id

SPEEDUP = 100.0
LAW = LawConfig(dt=1.0, samples_per_tick=10, lock_gain=0.01, max_rate_dev=0.2)
# device seconds (x SPEEDUP wall): faults are judged in a fraction of a wall second
SAFETY = {"poll_s": 0.05, "max_age_s": 30.0, "stuck_s": 60.0, "fault_timeout_s": 150.0, "stall_s": 30.0}


def device_io(w1_dir, pin: int, safety: dict | None = None, **kw) -> dict:
    """The [io] table of a device agent on mock pin ``pin`` (the fleet harness's,
    :func:`tclfleet.fleet.devices.device_io`), with this bench's :data:`SAFETY` under ``safety``."""
    return devices.device_io(w1_dir, pin, {**SAFETY, **(safety or {})}, **kw)


def fleet(n: int, w1_dir, fleet_name: str, seed: int = 5, pin0: int = 2, **kw) -> tuple[list[AgentConfig], list[Room]]:
    """``n`` device agents on a ring with chords and their rooms (pins ``pin0 + i``)."""
    import numpy as np

    rng = np.random.default_rng(seed)
    f = np.round(rng.uniform(0.0029, 0.0033, n), 7)
    d = rng.uniform(0.422, 0.482, n)
    nb = topology.neighbours(n, topology.make("ring_chords", n, seed=seed)) if n > 1 else [[]]
    cfgs, rooms = [], []
    law = kw.pop("law", LAW)
    for i in range(n):
        cfg = AgentConfig(id=f"d{i}", fleet=fleet_name, neighbours=[f"d{j}" for j in nb[i]], seed=seed,
                          f=float(f[i]), d=float(d[i]), law=law, speedup=SPEEDUP, telemetry_hz=2.0,
                          io=device_io(w1_dir, pin0 + i), **kw)
        cfgs.append(cfg)
        rooms.append(Room(w1_dir, sensor_id(pin0 + i), pin0 + i, cfg.P, cfg.R, cfg.C, cfg.Ta, cfg.T0, active_high=False))
    return cfgs, rooms


def bench(rooms: list[Room]) -> Bench:
    return Bench(rooms, speedup=SPEEDUP).start()


def wait_for(pred, timeout: float, step: float = 0.05) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(step)
    return pred()


def ripple(samples: list[tuple[float, int]], t0: float, t1: float) -> tuple[int, float]:
    """Peak-to-peak and mean of the rooms-ON count between wall times ``t0`` and ``t1``."""
    xs = [n for t, n in samples if t0 <= t < t1]
    return (max(xs) - min(xs), sum(xs) / len(xs)) if xs else (math.inf, 0.0)
