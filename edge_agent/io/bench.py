"""An emulated room on the agent's real I/O path, for tests and demos without a board.

:class:`Room` is a TCL's room, eq. (1) stepped exactly (:func:`edge_agent.law.temperature_step`)
with the switch read from the relay's GPIO pin on gpiozero's ``MockFactory`` (the pin the
agent's ``OutputDevice`` drives), and its temperature written, as a DS18B20's kernel driver
writes it, to ``<w1_dir>/28-<id>/w1_slave`` — which the agent reads through w1thermsensor. The
relay pin drives the room; the room writes the sensor. :class:`Bench` steps many rooms on one
thread. Faults a room can play: ``pulled`` (the device folder vanishes), ``frozen`` (the file is
no longer rewritten), ``garbage`` (a malformed file), ``crc`` (the driver's CRC check failed),
``reset`` (the power-on value 85 °C).
"""

from __future__ import annotations

import math
import os
import shutil
import threading
import time
from pathlib import Path

from edge_agent.law import step_decay, temperature_step

W1_FAMILY = "28"   # DS18B20


def w1_slave_text(T: float, crc_ok: bool = True) -> str:
    """The two lines of a DS18B20's ``w1_slave`` at ``T`` °C (12-bit: steps of 1/16 °C)."""
    raw = int(round(T * 16)) & 0xFFFF
    b = f"{raw & 0xFF:02x} {raw >> 8:02x} 4b 46 7f ff 0c 10 1c"
    return f"{b} : crc=1c {'YES' if crc_ok else 'NO'}\n{b} t={int(round(T * 16)) * 1000 // 16}\n"


def write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


class Room:
    """One room: ``P`` kW, ``R`` °C/kW, ``C`` kWh/°C, ambient ``Ta``; switch from ``pin``."""

    def __init__(self, w1_dir: str | Path, sensor_id: str, pin: int, P: float, R: float, C: float, Ta: float,
                 T0: float, active_high: bool = True, factory=None) -> None:
        from .relay import mock_factory
        self.dir = Path(w1_dir) / f"{W1_FAMILY}-{sensor_id}"
        self.P, self.R, self.C, self.Ta, self.T = P, R, C, Ta, T0
        self.active_high = active_high
        self.pin = (factory or mock_factory()).pin(pin)
        self.fault: str | None = None
        self.on_time = 0.0          # device s the compressor ran
        self.t = 0.0                # device s stepped
        self.edges: list[tuple[float, int]] = []   # (device s, new state) at each switch seen on the pin
        self._last_on = None
        self.write()

    @property
    def on(self) -> int:
        """Whether the compressor runs: the pin driven to its energising level. A pin nobody drives
        (before the agent opens it, after it closes it) is an input: the relay board's pull resistor
        keeps the coil de-energised (docs/thermostat.md, wiring)."""
        if self.pin.function != "output":
            return 0
        return int(bool(self.pin.state) == self.active_high)

    def step(self, dt: float) -> None:
        """Advance ``dt`` device seconds with the switch as the pin holds it now."""
        s = self.on
        if s != self._last_on:
            self.edges.append((self.t, s))
        self._last_on = s
        self.T = float(temperature_step(self.T, s, self.Ta, self.P, self.R, step_decay(dt, self.R, self.C)))
        self.on_time += s * dt
        self.t += dt

    def shortest_runs(self) -> tuple[float, float]:
        """The shortest complete ON run and OFF run seen on the pin, device s (inf: none)."""
        runs = {0: float("inf"), 1: float("inf")}
        for (t0, s), (t1, _) in zip(self.edges[1:], self.edges[2:]):
            runs[s] = min(runs[s], t1 - t0)
        return runs[1], runs[0]

    def write(self) -> None:
        f = self.fault
        if f == "frozen":
            return
        if f == "pulled":
            shutil.rmtree(self.dir, ignore_errors=True)
            return
        self.dir.mkdir(parents=True, exist_ok=True)
        if f == "garbage":
            text = "ff ff ff ff : crc=?? YES\nno temperature here\n"
        elif f == "crc":
            text = w1_slave_text(self.T, crc_ok=False)
        elif f == "reset":
            text = w1_slave_text(85.0)
        elif f == "hot":
            text = w1_slave_text(125.0)
        else:
            text = w1_slave_text(self.T)
        write_atomic(self.dir / "w1_slave", text)


class Bench:
    """Steps ``rooms`` every ``step_s`` wall seconds at ``speedup`` device s per wall s; writes
    their sensor files every ``write_s`` wall s."""

    def __init__(self, rooms: list[Room], speedup: float = 1.0, step_s: float = 0.005, write_s: float = 0.02) -> None:
        self.rooms, self.speedup, self.step_s, self.write_s = rooms, speedup, step_s, write_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="io-bench", daemon=True)
        self.on_samples: list[tuple[float, int]] = []   # (wall time, rooms ON) at every write
        self.record = True
        self.max_dt = 0.0        # the longest step taken, device s: a run seen on a pin is this exact

    def start(self) -> Bench:
        self._thread.start()
        return self

    def _run(self) -> None:
        last = time.monotonic()
        next_write = last
        while not self._stop.wait(self.step_s):
            now = time.monotonic()
            dt = (now - last) * self.speedup
            last = now
            self.max_dt = max(self.max_dt, dt)
            for r in self.rooms:
                r.step(dt)
            if now >= next_write:
                next_write = now + self.write_s
                for r in self.rooms:
                    r.write()
                if self.record:
                    self.on_samples.append((time.time(), sum(r.on for r in self.rooms)))

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(2.0)


def in_band(T: float, Ts: float, delta: float, margin: float = 0.0) -> bool:
    return Ts - delta / 2 - margin <= T <= Ts + delta / 2 + margin and math.isfinite(T)
