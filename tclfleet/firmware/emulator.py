"""Run the firmware in the simavr harness (``firmware/emu/tclemu.c``): UART on a TCP port, pin
changes logged with simulated timestamps."""

from __future__ import annotations

import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

import serial

from .build import build_emulator, build_firmware

LED_PINS = ("D8", "D9", "D10", "D11")     # TCL 0..3
BUSY_PIN = "D12"                          # high while a control tick is computed
F_CPU = 16_000_000


@dataclass
class PinEvent:
    cycle: int
    ns: int
    pin: str
    value: int


def read_pin_log(path: str | Path) -> list[PinEvent]:
    ev = []
    for line in Path(path).read_text().splitlines():
        c, ns, pin, v = line.split()
        ev.append(PinEvent(int(c), int(ns), pin, int(v)))
    return ev


class Emulator:
    """``with Emulator() as emu:`` — a simulated Uno running the firmware.

    ``emu.url`` is the pyserial URL of its UART, ``emu.open()`` a connected serial object;
    after exit, ``emu.events`` holds the pin log and ``emu.end_ns`` the simulated time reached.
    """

    def __init__(self, elf: str | Path | None = None, sim_seconds: float | None = None, vcd: str | Path | None = None,
                 workdir: str | Path | None = None, realtime: bool = False, tcp_port: int = 0,
                 harness: str | Path | None = None) -> None:
        self.elf = Path(elf) if elf else build_firmware()
        self.harness = Path(harness) if harness else build_emulator()
        self._tmp = None if workdir else tempfile.TemporaryDirectory(prefix="tclemu-")
        self.workdir = Path(workdir or self._tmp.name)
        self.pin_log = self.workdir / "pins.log"
        self.sim_seconds = sim_seconds
        self.vcd = vcd
        self.realtime = realtime
        self.tcp_port = tcp_port
        self.proc: subprocess.Popen | None = None
        self.port = 0
        self.events: list[PinEvent] = []
        self.end_cycles = self.end_ns = 0

    @property
    def url(self) -> str:
        return f"socket://127.0.0.1:{self.port}"

    def start(self) -> Emulator:
        cmd = [str(self.harness), "-f", str(self.elf), "-p", str(self.tcp_port), "-l", str(self.pin_log)]
        if self.sim_seconds:
            cmd += ["-t", str(self.sim_seconds)]
        if self.vcd:
            cmd += ["-v", str(self.vcd)]
        if self.realtime:
            cmd.append("-r")
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        line = self.proc.stdout.readline()
        while line.startswith("Loaded "):          # simavr's own messages
            line = self.proc.stdout.readline()
        if not line.startswith("PORT "):
            self.proc.kill()
            raise RuntimeError(f"emulator did not start: {line!r} {self.proc.stderr.read()}")
        self.port = int(line.split()[1])
        return self

    def open(self, timeout: float = 0.05) -> serial.Serial:
        return serial.serial_for_url(self.url, timeout=timeout)

    def wait(self, timeout: float = 120.0) -> None:
        """Wait for a run with ``sim_seconds`` to reach its end."""
        self.proc.wait(timeout=timeout)
        self._finish()

    def stop(self) -> None:
        if self.proc and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._finish()

    def reset_board(self) -> None:
        """Press the reset button: the MCU reboots (HELLO frame, standalone mode); TCP stays up."""
        import signal
        self.proc.send_signal(signal.SIGUSR1)

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def _finish(self) -> None:
        if self.proc and self.proc.stdout and not self.proc.stdout.closed:
            for line in self.proc.stdout.read().splitlines():
                if line.startswith("END "):
                    _, c, ns, *_ = line.split()
                    self.end_cycles, self.end_ns = int(c), int(ns)
            self.proc.stdout.close()
            self.proc.stderr.close()
        if self.pin_log.exists():
            self.events = read_pin_log(self.pin_log)

    def __enter__(self) -> Emulator:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
        if self._tmp:
            self._tmp.cleanup()


def busy_windows(events: list[PinEvent]) -> list[tuple[int, int]]:
    """(start, end) cycles of each control-tick computation (BUSY pin high)."""
    out, start = [], None
    for e in events:
        if e.pin != BUSY_PIN:
            continue
        if e.value == 1:
            start = e.cycle
        elif start is not None:
            out.append((start, e.cycle))
            start = None
    return out


def led_samples(events: list[PinEvent], dt_ns: int, n_samples: int, pins=LED_PINS) -> tuple[list[list[int]], int]:
    """LED states sampled on the firmware's output grid.

    The grid starts at the first LED write after the two standalone ticks precomputed at reset
    (the second BUSY window); its phase is taken from the LED edges themselves (all LED writes
    happen on the grid). Returns (states per sample [n_samples][len(pins)], grid origin ns).
    """
    busy = busy_windows(events)
    if len(busy) < 2:
        raise ValueError("no standalone start in the pin log")
    t_ready = busy[1][1] * 1e9 / F_CPU
    edges = [e for e in events if e.pin in pins and e.ns > t_ready]
    if not edges:
        raise ValueError("no LED edges")
    # phase of the grid: median residue of the edge times (robust to micros() jitter)
    res = sorted(((e.ns - edges[0].ns + dt_ns // 2) % dt_ns) - dt_ns // 2 for e in edges)
    phase = edges[0].ns + res[len(res) // 2]
    origin = phase - ((phase - int(t_ready)) // dt_ns) * dt_ns       # first grid point after t_ready
    state = {p: 0 for p in pins}
    for e in events:
        if e.pin in pins and e.ns <= t_ready:
            state[e.pin] = e.value
    out, k = [], 0
    it = iter([e for e in events if e.pin in pins and e.ns > t_ready])
    pending = next(it, None)
    for k in range(n_samples):
        t_mid = origin + k * dt_ns + dt_ns // 2
        while pending is not None and pending.ns <= t_mid:
            state[pending.pin] = pending.value
            pending = next(it, None)
        out.append([state[p] for p in pins])
    return out, origin
