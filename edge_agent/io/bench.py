"""An emulated room on the agent's real I/O path, for tests and demos without a board.

:class:`Room` is a TCL's room, eq. (1) stepped exactly (:func:`edge_agent.law.temperature_step`)
with the switch read from the relay's GPIO pin on gpiozero's ``MockFactory`` (the pin the
agent's ``OutputDevice`` drives), and its temperature written, as a DS18B20's kernel driver
writes it, to ``<w1_dir>/28-<id>/w1_slave`` — which the agent reads through w1thermsensor. The
relay pin drives the room; the room writes the sensor. :class:`Bench` keeps many rooms on one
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

from edge_agent.law import time_constant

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


EDGE_RESOLUTION_S = 0.02   # wall s: how exactly a room knows when its pin switched (scheduling jitter)


def excursion(T0: float, Teq: float, tau: float, L: float, lo: float, hi: float) -> tuple[float, float]:
    """``(∫ max(T − hi, lo − T, 0) dt, max of it)`` over ``L`` s of eq. (1)'s exact segment
    ``T(t) = Teq + (T0 − Teq) e^{−t/τ}`` (°C·s, °C). ``T`` is monotone on a segment, so each side
    is outside on one interval, found by its crossing time, and integrated in closed form."""
    def side(c: float, sign: float) -> float:
        # ∫ sign (T − c) over the part of [0, L] where it is positive
        g0, gL = sign * (T0 - c), sign * (Teq + (T0 - Teq) * math.exp(-L / tau) - c)
        if g0 <= 0 and gL <= 0:
            return 0.0
        a, b = 0.0, L
        if (g0 > 0) != (gL > 0):          # one crossing: T(t*) = c
            t = -tau * math.log((c - Teq) / (T0 - Teq))
            a, b = (t, L) if gL > 0 else (0.0, t)
        return sign * ((Teq - c) * (b - a) + (T0 - Teq) * tau * (math.exp(-a / tau) - math.exp(-b / tau)))
    T_end = Teq + (T0 - Teq) * math.exp(-L / tau)
    worst = max(T0 - hi, lo - T0, T_end - hi, lo - T_end, 0.0)
    return side(hi, 1.0) + side(lo, -1.0), worst


class Room:
    """One room: ``P`` kW, ``R`` °C/kW, ``C`` kWh/°C, ambient ``Ta``; switch from ``pin``.

    Exact and event-driven: gpiozero's ``MockPin`` records every change of its state with its
    time, so the room integrates eq. (1) in closed form over each run between two switches
    (:meth:`sync`, at every sensor write) instead of stepping it — exact at any rate, and a
    room costs nothing between writes. ``speedup``: device s per wall s."""

    def __init__(self, w1_dir: str | Path, sensor_id: str, pin: int, P: float, R: float, C: float, Ta: float,
                 T0: float, active_high: bool = True, factory=None, speedup: float = 1.0) -> None:
        from .relay import mock_factory
        self.dir = Path(w1_dir) / f"{W1_FAMILY}-{sensor_id}"
        self.P, self.R, self.C, self.Ta, self.T = P, R, C, Ta, T0
        self.tau = float(time_constant(R, C))
        self.active_high, self.speedup = active_high, float(speedup)
        self.pin = (factory or mock_factory()).pin(pin)
        self.fault: str | None = None
        self.on_time = 0.0          # device s the compressor ran
        self.t = 0.0                # device s integrated
        self.edges: list[tuple[float, int]] = []   # (device s, new state) at each switch seen on the pin
        self._seen = len(self.pin.states)          # pin state changes integrated so far
        self._changed = self.pin._last_change       # wall (monotonic) s of the last of them
        self._state = bool(self.pin.state)
        self._drive = self.pin.function == "output"
        self._wall = time.monotonic()               # wall s integrated up to
        self._last_on: int | None = None
        self.write()

    @property
    def on(self) -> int:
        """Whether the compressor runs: the pin driven to its energising level. A pin nobody drives
        (before the agent opens it, after it closes it) is an input: the relay board's pull resistor
        keeps the coil de-energised (docs/thermostat.md, wiring)."""
        if self.pin.function != "output":
            return 0
        return int(bool(self.pin.state) == self.active_high)

    def _run(self, s: int, L: float) -> None:
        """``L`` device s of eq. (1) with the switch at ``s``, exactly."""
        if L <= 0:
            return
        if s != self._last_on:
            self.edges.append((self.t, s))
            self._last_on = s
        Teq = self.Ta - s * self.P * self.R
        self.segment(self.T, Teq, L)
        self.T = Teq + (self.T - Teq) * math.exp(-L / self.tau)
        self.on_time += s * L
        self.t += L

    def segment(self, T0: float, Teq: float, L: float) -> None:
        """Called for each exact run before it is applied (a metering subclass integrates it)."""

    def sync(self, now: float | None = None) -> None:
        """Integrate up to wall time ``now`` (monotonic s): each run between the pin's recorded
        changes with the state it held. A pin that is not an output now (closed) draws nothing."""
        now = time.monotonic() if now is None else now
        # the pin's function is not recorded: up to its first recorded change the pin drove as it
        # did at the last sync, from there as it does now (opening a relay or closing it changes
        # the state as it changes the function: an active-low pin left as an input reads as ON)
        drive, driven = self._drive, self.pin.function == "output"
        states = self.pin.states
        for ps in states[self._seen:]:
            t_change = self._changed + ps.timestamp      # MockPin: the time since its previous change
            self._run(int(drive and self._state == self.active_high), (t_change - self._wall) * self.speedup)
            self._wall = max(self._wall, t_change)
            self._changed, self._state, drive = t_change, bool(ps.state), driven
        self._seen, self._drive = len(states), driven
        self._run(int(driven and self._state == self.active_high), (now - self._wall) * self.speedup)
        self._wall = max(self._wall, now)

    def step(self, dt: float) -> None:
        """Advance ``dt`` device seconds with the switch as the pin holds it now (tests that drive
        time themselves; the pin's recorded changes are taken as they come)."""
        self._seen, self._changed = len(self.pin.states), self.pin._last_change
        self._state, self._drive = bool(self.pin.state), self.pin.function == "output"
        self._run(self.on, dt)
        self._wall += dt / self.speedup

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
    """Brings ``rooms`` up to date and writes their sensor files every ``write_s`` wall seconds,
    at ``speedup`` device s per wall s (each room integrates exactly between its pin's switches:
    :meth:`Room.sync`)."""

    def __init__(self, rooms: list[Room], speedup: float = 1.0, write_s: float = 0.02) -> None:
        self.rooms, self.speedup, self.write_s = rooms, speedup, write_s
        for r in rooms:
            r.speedup = float(speedup)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="io-bench", daemon=True)
        self.on_samples: list[tuple[float, int]] = []   # (wall time, rooms ON) at every write
        self.record = True
        # a run seen on a pin is exact to the scheduling of the pin's change, device s
        self.max_dt = EDGE_RESOLUTION_S * speedup

    def start(self) -> Bench:
        now = time.monotonic()
        for r in self.rooms:          # the rooms' clocks start with the bench
            r.sync(now)
        self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.wait(self.write_s):
            now = time.monotonic()
            for r in self.rooms:
                r.sync(now)
                r.write()
            if self.record:
                self.on_samples.append((time.time(), sum(r.on for r in self.rooms)))

    def stop(self) -> None:
        """Freeze the rooms where they are now (once: a later call changes nothing — what they
        saw is what ran until the first stop, not the relays forced OFF after it)."""
        if self._stop.is_set():
            return
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(2.0)
        now = time.monotonic()
        for r in self.rooms:
            r.sync(now)


def in_band(T: float, Ts: float, delta: float, margin: float = 0.0) -> bool:
    return Ts - delta / 2 - margin <= T <= Ts + delta / 2 + margin and math.isfinite(T)
