"""The safety layer below the law, in the driver: it owns the relay, and nothing the law asks
gets past it.

* :class:`RelayGuard` — minimum ON and OFF times and a maximum number of starts per hour, at the
  relay, on the relay's own clock; every switch it holds back is counted (``relay_held_min_on``,
  ``relay_held_min_off``, ``relay_held_rate``).
* :class:`SensorSupervisor` — judges each reading: missing, not ready, garbage, out of range,
  stuck (unchanged for ``stuck_s`` while the relay ran, or ``3 × stuck_s`` at all), too old. The unit runs the law while the sensor is good (``ok``), its plain local
  thermostat on the estimate from the last good reading while it is faulty (``fallback``), and
  the relay is held OFF once the fault lasts ``fault_timeout_s`` (``off``), until
  ``recover_readings`` good readings in a row. The state is a telemetry gauge (``io_alarm``:
  0 ok, 1 fallback, 2 off) beside the counters of each fault.
* :class:`Watchdog` — kicks a hardware watchdog (``/dev/watchdog``) while the driver runs; a
  clean exit writes the magic close ``V`` (disarm). A hung or SIGKILLed agent stops kicking and
  the board resets, which releases the GPIO pin (relay de-energised).
* :class:`ExitGuard` — de-energises every relay of the process at exit (``atexit``) and on
  SIGTERM/SIGINT (then hands the signal to the handler that was there before).

Times are *device seconds* (wall × ``[clock] speedup``; wall seconds on a device).
"""

from __future__ import annotations

import atexit
import logging
import math
import signal
import threading
from collections import deque

from tclbase.schema.io import SafetyTable

log = logging.getLogger("edge_agent.io")

OK, FALLBACK, OFF = 0, 1, 2
STATE_NAMES = ("ok", "fallback", "off")


class RelayGuard:
    """Minimum ON/OFF and maximum starts per hour, enforced at the relay.

    :meth:`request` takes what is asked and returns what the relay may do now; ``counts`` holds
    the switches held back, by reason. ``breaks`` counts applied switches that violated a rule:
    it can only stay 0 (the tests assert it) unless :meth:`force_off` (exit) was used."""

    def __init__(self, min_on: float, min_off: float, max_per_hour: float, counts: dict) -> None:
        self.min_on, self.min_off, self.max_per_hour = float(min_on), float(min_off), float(max_per_hour)
        self.counts = counts
        self.state = 0
        self.since = -math.inf           # device time of the last switch (-inf: long ago)
        self.starts: deque[float] = deque()
        self.breaks = 0

    def allowed(self, want: int, now: float) -> tuple[int, str | None]:
        """``(state, reason)``: what may be applied at device time ``now``, and why a switch is held."""
        if want == self.state:
            return want, None
        age = now - self.since
        if self.state == 1 and age < self.min_on:
            return 1, "min_on"
        if self.state == 0:
            if age < self.min_off:
                return 0, "min_off"
            if self.max_per_hour > 0:
                while self.starts and self.starts[0] <= now - 3600.0:
                    self.starts.popleft()
                if len(self.starts) >= self.max_per_hour:
                    return 0, "rate"
        return want, None

    def request(self, want: int, now: float) -> int:
        s, why = self.allowed(int(bool(want)), now)
        if why is not None:
            self.counts[f"relay_held_{why}"] = self.counts.get(f"relay_held_{why}", 0) + 1
        elif s != self.state:
            self._switch(s, now)
        return self.state

    def _switch(self, s: int, now: float) -> None:
        age = now - self.since
        if (self.state == 1 and age < self.min_on) or (self.state == 0 and age < self.min_off):
            self.breaks += 1
        if s == 1:
            self.starts.append(now)
        self.state, self.since = s, now
        self.counts["relay_switches"] = self.counts.get("relay_switches", 0) + 1

    def force_off(self, now: float) -> None:
        """OFF now whatever the minimum ON time (exit, shutdown): stopping early is safe, a restart
        is what hurts a compressor, and min_off still protects it afterwards."""
        if self.state == 1:
            self.state, self.since = 0, now
            self.counts["relay_forced_off"] = self.counts.get("relay_forced_off", 0) + 1


class SensorSupervisor:
    """Judges the indoor readings (see the module's docstring); ``state`` is OK, FALLBACK or OFF."""

    def __init__(self, cfg: SafetyTable, counts: dict, now: float) -> None:
        self.cfg, self.counts = cfg, counts
        self.state = FALLBACK            # until the first good readings: not trusted yet
        self.good: float | None = None   # the last good reading, °C
        self.t_good = -math.inf          # its device time
        self.fault_since: float | None = now
        self.streak = 0                  # good readings in a row
        self.same_since: float | None = None
        self.ran_since_change = False    # the relay was ON since the reading last changed
        self.first = True

    def _count(self, k: str) -> None:
        self.counts[k] = self.counts.get(k, 0) + 1

    def observe(self, value: float | None, reason: str | None, now: float, relay_on: bool) -> None:
        """One read at device time ``now``: ``value`` °C, or ``None`` with the read error's reason."""
        c = self.cfg
        if value is not None and not (math.isfinite(value) and c.t_min <= value <= c.t_max):
            reason, value = "range", None
        if value is not None:
            if self.good is not None and value == self.good and not self.first:
                self.ran_since_change |= relay_on
                if self.same_since is None:
                    self.same_since = now
                # unchanged while the compressor ran, or for 3 × stuck_s at all (a frozen reading
                # with the relay OFF would otherwise keep the law from ever starting it)
                age = now - self.same_since
                if (self.ran_since_change and age >= c.stuck_s) or age >= 3 * c.stuck_s:
                    reason, value = "stuck", None
            else:
                self.same_since, self.ran_since_change = None, bool(relay_on)
        if value is None:
            self._count(f"sensor_fault_{reason}")
            self.streak = 0
        else:
            self.good, self.t_good, self.first = value, now, False
            self.streak += 1
            self._count("sensor_reads")
        self._judge(now, stuck=reason == "stuck")

    def _judge(self, now: float, stuck: bool = False) -> None:
        c = self.cfg
        faulty = stuck or now - self.t_good > c.max_age_s
        if self.state == OK:
            if faulty:
                self._enter(FALLBACK, now)
                self.fault_since = now
                self._count("sensor_alarms")
            elif self.streak == 0:
                return       # one bad read inside max_age_s: keep the last good one
        elif self.streak >= c.recover_readings and not faulty:
            if self.counts.get("sensor_alarms"):
                self._count("sensor_recovered")
            self._enter(OK, now)
            self.fault_since = None
        elif self.state == FALLBACK and self.fault_since is not None and now - self.fault_since >= c.fault_timeout_s:
            self._enter(OFF, now)

    def tick(self, now: float) -> None:
        """Re-judge at ``now`` without a reading (a read that hangs still ages the last one)."""
        self._judge(now)

    def _enter(self, state: int, now: float) -> None:
        if state != self.state:
            log.warning("io: sensor %s -> %s", STATE_NAMES[self.state], STATE_NAMES[state])
        self.state = state
        if state == OFF:
            self._count("sensor_off")


class Watchdog:
    """A watchdog device kicked by :meth:`kick` (a file stands in for it in the tests)."""

    def __init__(self, path: str, period_s: float, counts: dict) -> None:
        self.path, self.period_s, self.counts = path, period_s, counts
        try:
            self.f = open(path, "wb", buffering=0)   # noqa: SIM115 - held open: closing a watchdog disarms or fires it
        except OSError as e:
            raise OSError(f"io.watchdog.path {path}: {e.strerror or e}") from None
        self.last = -math.inf

    def kick(self, mono: float) -> None:
        if mono - self.last < self.period_s or self.f is None:
            return
        try:
            self.f.write(b"\0")
            self.last = mono
            self.counts["watchdog_kicks"] = self.counts.get("watchdog_kicks", 0) + 1
        except OSError:
            self.counts["watchdog_error"] = self.counts.get("watchdog_error", 0) + 1

    def disarm(self) -> None:
        """The magic close: a clean exit stops the watchdog instead of resetting the board."""
        if self.f is None:
            return
        try:
            self.f.write(b"V")
            self.f.close()
        except OSError:
            pass
        self.f = None


class ExitGuard:
    """De-energises every registered driver's relay on exit and on SIGTERM/SIGINT."""

    _lock = threading.Lock()
    _drivers: list = []
    _installed = False
    _previous: dict = {}

    @classmethod
    def register(cls, driver) -> None:
        with cls._lock:
            cls._drivers.append(driver)
            if cls._installed:
                return
            cls._installed = True
        atexit.register(cls.all_off)
        if threading.current_thread() is not threading.main_thread():
            log.warning("io: driver made off the main thread: no SIGTERM handler (atexit only)")
            return
        for sig in (signal.SIGTERM, signal.SIGINT):
            cls._previous[sig] = signal.signal(sig, cls._on_signal)

    @classmethod
    def unregister(cls, driver) -> None:
        with cls._lock:
            if driver in cls._drivers:
                cls._drivers.remove(driver)

    @classmethod
    def all_off(cls) -> None:
        for d in list(cls._drivers):
            d.shutdown()

    @classmethod
    def _on_signal(cls, signum, frame) -> None:
        for d in list(cls._drivers):
            d.emergency_off()           # relay OFF first, from the handler itself
        prev = cls._previous.get(signum)
        if callable(prev):
            prev(signum, frame)         # e.g. ``tclfleet agent``'s graceful stop
        elif prev == signal.SIG_DFL:
            signal.signal(signum, signal.SIG_DFL)
            signal.raise_signal(signum)
