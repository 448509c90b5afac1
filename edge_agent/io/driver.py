"""The device driver of one agent: a thread that owns the relay, reads the sensors and runs the
safety layer (:mod:`edge_agent.io.safety`), and :class:`IoLaw`, the agent's law on a device.

How the law meets the device. At each control tick (fleet time ``t``) :meth:`IoLaw.tick`

1. re-anchors the thermal model to the last good measured temperature (``io_anchored``), the
   model's switch state to the relay's, its ambient to the outdoor reading if any: the law (guard,
   phase, duty channel) runs on the **measured** state, and the model — stepped through the tick by
   the same :func:`edge_agent.law.da_tick` — is the agent's estimator of its state of charge and
   flexibility between readings;
2. ticks the law (``LawRunner``) in the agent's mode, or in ``thermostat`` mode while the sensor is
   faulty (``io_fallback_ticks``), or asks OFF once the fault timed out (``io_off_ticks``);
3. hands the tick's ``m`` switch samples to the driver thread, which plays them on the relay at
   their wall times ``wall_at(t + j dt)`` through the :class:`~edge_agent.io.safety.RelayGuard`.

When no tick arrives for ``stall_s`` (the law crashed or the scheduler hangs) the driver runs its
own hysteresis thermostat on the last good reading (``io_law_stalled``); a law that raises is
caught (``io_law_error``) and its tick asks nothing.
"""

from __future__ import annotations

import logging
import math
import threading
import time

import numpy as np

from tclbase.schema.io import IoTable

from .relay import make_relay
from .safety import FALLBACK, OFF, OK, ExitGuard, RelayGuard, SensorSupervisor, Watchdog
from .sensors import Outdoor, SensorError, make_indoor

log = logging.getLogger("edge_agent.io")


def relay_limits(io: IoTable, law, f_nat: float) -> tuple[float, float, float]:
    """``(min_on, min_off, max_starts_per_hour)`` of the relay guard: ``[io.safety]``'s, ``"law"``
    taking the law's resolved lock-outs, ``"auto"`` the law's ``max_cycles_per_hour`` if set, else
    twice the TCL's natural cycles per hour (× the law's ``cycle_factor``)."""
    s = io.safety
    on, off = law.lockout_seconds()
    mph = s.max_cycles_per_hour
    if mph == "auto":
        mph = law.max_cycles_per_hour if law.max_cycles_per_hour > 0 else 2 * 3600.0 * f_nat * law.cycle_factor
    return (on if s.min_on_s == "law" else s.min_on_s), (off if s.min_off_s == "law" else s.min_off_s), float(mph)


class IoDriver:
    """Relay, sensors and safety of one agent, on a thread of their own.

    Parameters
    ----------
    io : IoTable
    limits : (min_on, min_off, max_per_hour)
        The relay guard's, device s (:func:`relay_limits`).
    band : (Tmin, Tmax)
        The deadband of the driver's own thermostat (°C).
    speedup : callable
        Device seconds per wall second now (``[clock] speedup``; 1 on a device).
    """

    def __init__(self, io: IoTable, limits: tuple[float, float, float], band: tuple[float, float],
                 speedup=lambda: 1.0, name: str = "agent") -> None:
        self.io, self.band, self.speedup, self.name = io, band, speedup, name
        self.counts: dict[str, int] = {}
        self._clock_lock = threading.Lock()
        self._mono = time.monotonic()
        self._dev = 0.0
        self.indoor = make_indoor(io.indoor)     # None: [io.indoor] kind = "model"
        self.outdoor = Outdoor(io.outdoor)
        self.guard = RelayGuard(*limits, self.counts)
        self.sup = SensorSupervisor(io.safety, self.counts, 0.0)
        if self.indoor is None:
            self.sup.state = OK
        self.relay = make_relay(io.relay)
        self.watchdog = Watchdog(io.watchdog.path, io.watchdog.period_s, self.counts) if io.watchdog.enabled else None
        self._cv = threading.Condition()
        self._sched: tuple[float, float, np.ndarray] | None = None   # (mono start, wall dt, samples)
        self._last_end = time.monotonic()
        self._stalled = False
        self._stop = False
        self.closed = False
        self.on_dev = 0.0                       # device s the relay was ON (up to _last_dev)
        self._last_dev = 0.0
        self._meter_lock = threading.Lock()
        self.reading: float | None = None       # the last good indoor reading, °C
        self.reading_seq = 0                    # bumped by each good reading
        ExitGuard.register(self)
        self._thread = threading.Thread(target=self._run, name=f"io-{name}", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ clocks
    def dev_now(self) -> float:
        """Device time, s: wall seconds × speedup, integrated (a command may change the speedup)."""
        with self._clock_lock:
            m = time.monotonic()
            self._dev += (m - self._mono) * self.speedup()
            self._mono = m
            return self._dev

    def _count(self, k: str, n: int = 1) -> None:
        self.counts[k] = self.counts.get(k, 0) + n

    # ------------------------------------------------------------------ the law's side
    def submit(self, samples: np.ndarray, mono_start: float, dt_wall: float) -> None:
        """Play ``samples`` on the relay from monotonic time ``mono_start``, one per ``dt_wall``.

        A tick that reaches the driver after its whole window (a late scheduler; at a high
        ``speedup`` a window is a fraction of a wall second) is played from now, late but whole
        (counted ``io_samples_late``): dropped, the relay would hold its old state through the
        tick while the estimator assumed the law's switching."""
        with self._cv:
            now = time.monotonic()
            if mono_start + len(samples) * dt_wall < now:
                self._count("io_samples_late")
                mono_start = now
            self._sched = (mono_start, dt_wall, np.asarray(samples, dtype=np.int8).copy())
            self._cv.notify()

    def on_time(self) -> float:
        """Device s the relay was ON up to now (the meter: read at any time, not only when the
        driver thread last woke — it may sleep for a sensor poll while the relay runs)."""
        dev = self.dev_now()
        with self._meter_lock:
            return self.on_dev + self.guard.state * max(dev - self._last_dev, 0.0)

    @property
    def state(self) -> int:
        return self.sup.state

    @property
    def relay_on(self) -> int:
        return self.guard.state

    # ------------------------------------------------------------------ the thread
    def _read(self, dev: float) -> None:
        if self.indoor is None:
            return
        try:
            v, why = self.indoor.read(), None
        except SensorError as e:
            v, why = None, e.reason
        except Exception as e:   # noqa: BLE001 - a driver's own bug or an odd device: a fault, not a crash
            v, why = None, "error"
            log.warning("io: %s: %s: %s", self.name, type(e).__name__, e)
        before = self.sup.t_good
        self.sup.observe(v, why, dev, bool(self.guard.state))
        if self.sup.t_good != before:
            self.reading = self.sup.good
            self.reading_seq += 1

    def _want(self, mono: float) -> tuple[int, float]:
        """What to ask the relay now, and until when (monotonic) that holds."""
        if self.sup.state == OFF:
            return 0, mono + 0.5
        sc = self._sched
        if sc is not None:
            start, dt, s = sc
            j = int((mono - start) / dt) if mono >= start else -1
            if 0 <= j < len(s):
                self._stalled = False
                self._last_end = start + len(s) * dt
                nxt = np.flatnonzero(s[j:] != s[j])
                until = start + (j + nxt[0]) * dt if nxt.size else self._last_end
                return int(s[j]), until
            if j >= len(s):
                self._sched = None
        if (mono - self._last_end) * self.speedup() < self.io.safety.stall_s:
            return self.guard.state, mono + 0.05     # between ticks: hold
        if not self._stalled:
            self._stalled = True
            self._count("io_law_stalled")
            log.warning("io: %s: no control tick for %g s: the driver's thermostat runs", self.name,
                        self.io.safety.stall_s)
        T = self.sup.good
        lo, hi = self.band
        if T is None:
            return 0, mono + 0.5
        return (1 if T >= hi else 0 if T <= lo else self.guard.state), mono + 0.5

    def _run(self) -> None:
        poll = self.io.safety.poll_s
        next_poll = time.monotonic()
        while True:
            with self._cv:
                if self._stop:
                    return
            mono = time.monotonic()
            dev = self.dev_now()
            if mono >= next_poll:
                self._read(dev)
                next_poll = mono + poll
            else:
                self.sup.tick(dev)
            want, until = self._want(mono)
            prev = self.guard.state
            with self._meter_lock:
                self.on_dev += prev * (dev - self._last_dev)     # the relay's ON time, device s (the meter)
                self._last_dev = dev
            s = self.guard.request(want, dev)
            if s != prev or self.relay.value != s:
                self.relay.set(bool(s))
            if self.watchdog is not None:
                self.watchdog.kick(mono)
            wake = min(until, next_poll)
            if self.watchdog is not None:
                wake = min(wake, self.watchdog.last + self.watchdog.period_s)
            if want != s:   # held by the guard: look again soon (its lock-out ends in device time)
                wake = min(wake, mono + 0.02)
            with self._cv:
                if not self._stop:
                    self._cv.wait(max(0.0, min(wake - time.monotonic(), 0.5)))

    # ------------------------------------------------------------------ exits
    def emergency_off(self) -> None:
        """Relay OFF now and for good (a signal handler): no further switching."""
        self._stop = True
        self.guard.force_off(self._dev)
        self.relay.off()

    def shutdown(self) -> None:
        """Stop the thread, de-energise, release the pin, disarm the watchdog (idempotent)."""
        if self.closed:
            return
        self.closed = True
        with self._cv:
            self._stop = True
            self._cv.notify()
        if self._thread is not threading.current_thread():
            self._thread.join(2.0)
        self.guard.force_off(self._dev)
        self.relay.close()
        if self.watchdog is not None:
            self.watchdog.disarm()
        ExitGuard.unregister(self)


class IoLaw:
    """The law of an agent on a device (its ``make_law``): a :class:`~edge_agent.lawpath.LawRunner`
    run on the measured state, its samples played on the relay by an :class:`IoDriver`.

    ``wall_at(t)`` is the agent's fleet clock (wall time at fleet time ``t``); ``count`` the
    agent's counter. State properties are the runner's (``T`` is the estimate: the measured
    temperature at the tick's start, stepped by the model), but ``s`` is the relay's."""

    def __init__(self, runner, io: IoTable, band: tuple[float, float], limits: tuple[float, float, float],
                 wall_at, speedup, counters: dict, name: str = "agent") -> None:
        self.runner, self.io, self.cfg = runner, io, runner.cfg
        self.wall_at, self.counters = wall_at, counters
        self.driver = IoDriver(io, limits, band, speedup, name)
        self.cfg_key = ("edge_agent.io.IoLaw", id(self))    # ticked alone: a tick reads a device
        self._seq = 0

    def __getattr__(self, name):   # the runner's state (theta, guard, overrides, duty, energy, p, st, ...)
        return getattr(self.runner, name)

    @property
    def s(self) -> int:
        return int(self.driver.relay_on)

    @property
    def energy(self) -> float:
        """kWh drawn since start: the rated power over the time the relay was ON (not what the law asked)."""
        return float(self.runner.p.P[0]) * self.driver.on_time() / 3600.0

    def _anchor(self) -> None:
        d, r = self.driver, self.runner
        if d.reading is not None and d.reading_seq != self._seq and d.state == OK:
            self._seq = d.reading_seq
            r.st.T[0] = d.reading
            self.counters["io_anchored"] += 1
        r.st.s[0] = d.relay_on
        # the relay's age, in samples: the model's lock-out agrees with the relay's
        held = (d.dev_now() - d.guard.since) / self.cfg.dt
        r.st.held[0] = int(min(held, 1 << 40)) if math.isfinite(held) else 1 << 40
        ta = d.outdoor.value()
        if ta is not None:
            if ta != r.p.Ta[0]:
                r.p.Ta[0] = ta
                r.p.Teq_on[0] = ta - r.p.P[0] * r.p.R[0]
            self.counters["io_outdoor_reads"] += 1
        elif d.outdoor.last_error is not None:
            self.counters[f"io_outdoor_{d.outdoor.last_error}"] += 1

    def tick(self, mode: str, t: float, f: float, alpha: float, slot: int, dd=None) -> np.ndarray:
        d, m = self.driver, self.cfg.samples_per_tick
        self._anchor()
        state = d.state
        if state == OFF:
            self.counters["io_off_ticks"] += 1
            out = np.zeros(m, dtype=np.int8)
        else:
            if state == FALLBACK and mode != "thermostat":
                self.counters["io_fallback_ticks"] += 1
                mode = "thermostat"
            try:
                out = self.runner.tick(mode, t, f, alpha, slot, dd)
            except Exception as e:   # noqa: BLE001 - a crash in the law must not hold the relay
                self.counters["io_law_error"] += 1
                log.exception("io: the law raised %s: the driver's thermostat takes over", type(e).__name__)
                self._sync_counts()
                return np.full(m, d.relay_on, dtype=np.int8)
        speed = self.runner_speedup()
        dt_wall = self.cfg.dt / speed
        d.submit(out, time.monotonic() + (self.wall_at(t) - time.time()), dt_wall)
        self._sync_counts()
        return out

    def runner_speedup(self) -> float:
        return max(self.driver.speedup(), 1e-9)

    def _sync_counts(self) -> None:
        """The driver's counters into the agent's (set, on the agent's thread), and the alarm gauge."""
        c = self.counters
        for k, v in list(self.driver.counts.items()):
            c[k] = v
        c["io_alarm"] = self.driver.state
        c["relay_breaks"] = self.driver.guard.breaks

    def close(self) -> None:
        self.driver.shutdown()
