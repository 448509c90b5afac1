"""OpenMetrics (Prometheus) exposition of what a receiver believes about its fleet.

Everything is computed **at scrape time** from an :class:`coordinator.intake.Intake` (the
coordinator's, or the fleet harness's observer's), copied under its lock — no background thread,
nothing to fall out of date. :func:`serve` puts the collector on its own registry behind
``prometheus_client``'s HTTP server (``/metrics``; OpenMetrics text when the scraper asks for
``application/openmetrics-text``, the classic text format otherwise).

Metrics (label ``fleet`` on each):

============================================== =======  ====================================================
name                                           type     meaning
============================================== =======  ====================================================
``tclfleet_live_agents``                       gauge    agents whose liveliness token is up
``tclfleet_reporting_agents``                  gauge    live agents that sent at least one telemetry frame
``tclfleet_p_agg_kw``                          gauge    eq. (2): latest reported P of the live agents ON, kW
``tclfleet_agents_by_mode{mode}``              gauge    live agents reporting each mode
``tclfleet_alpha_rad``                         gauge    α the coordinator last commanded (coordinator only)
``tclfleet_frequency_mean_hz``                 gauge    mean consensus frequency f of the live agents
``tclfleet_consensus_spread``                  gauge    (max f − min f) / mean f over the live agents
``tclfleet_consensus_rel_std``                 gauge    population std of f / mean f over the live agents
``tclfleet_commands_sent_total``               counter  signed α commands (coordinator: published;
                                                        harness: valid ones the observer verified)
``tclfleet_commands_applied_total``            counter  Σ agents' ``cmd_applied``
``tclfleet_commands_rejected_total{reason}``   counter  Σ agents' ``cmd_rejected_<reason>``
``tclfleet_signals_applied_total``             counter  Σ agents' ``sig_applied``
``tclfleet_signals_rejected_total{reason}``    counter  Σ agents' ``sig_rejected_<reason>``
``tclfleet_drops_total{side,reason}``          counter  ``side="agent"``: Σ agents' ``drop_<reason>``;
                                                        ``side="intake"``: this receiver's own drops
                                                        (``tm_drop_*``, ``hello_drop_*``, ``inbox_shed_*``,
                                                        ``alive_bad_key``, ``sink_errors``)
``tclfleet_regulation_capacity_kw{kind}``      gauge    ``committed`` (last signal frame's cap),
                                                        ``offered_up`` / ``offered_down`` (median of the
                                                        live agents' telemetry ``offer``)
``tclfleet_regulation_signal``                 gauge    r of the last signal frame, [−1, 1]
``tclfleet_regulation_baseline_kw``            gauge    base of the last signal frame, kW
``tclfleet_regulation_score{part}``            gauge    PJM Manual 12 score (composite, accuracy,
                                                        delay, precision) over the trailing 15 fleet
                                                        minutes, response metered from energy counters
``tclfleet_exporter_errors_total``             counter  metric families that failed to compute (per scrape)
============================================== =======  ====================================================

Counters summed from telemetry are summed over **every agent this receiver has heard** (the last
frame of each, live or not): summing only the live ones would make a counter fall each time an
agent leaves. It still falls when an agent restarts (its counters start again at 0); Prometheus'
``rate()`` treats that as a counter reset.

The live regulation score (``tclfleet_regulation_score``) needs what only the records show —
signal frames ``(r, cap, base)`` and every telemetry frame's energy counter — so it exists only
where a :class:`RecordTap` sees them (``tap.tee(sink)``, or a history tap). It is the
``regulation`` checker's score, computed live: :func:`coordinator.score.performance_score` on a
10-s fleet-time grid over the last 15 fleet minutes (the first 10 scored, 5 more of response for
the delay search), the response metered from the agents' energy counters as the checker meters
it. Where it differs from the checker's verdict: a trailing 15-minute window instead of the whole
regulate phase, and no settle time. It is absent until 15 fleet minutes of signal frames and
metered bins exist, and once the last signal frame is older than 3 signal periods.

A collector error never reaches the receiver: the failing family is left out of that scrape,
counted in ``tclfleet_exporter_errors_total`` and logged.
"""

from __future__ import annotations

import logging
import math
import statistics
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from typing import Any

import numpy as np
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.registry import Collector, CollectorRegistry

from .intake import Intake

__all__ = ["FleetCollector", "MetricsServer", "RecordTap", "serve"]

log = logging.getLogger("coordinator.openmetrics")

# the receiver's own counters that count something it did not take in
_INTAKE_DROP_PREFIXES = ("tm_drop_", "hello_drop_", "inbox_shed_")
_INTAKE_DROP_NAMES = ("alive_bad_key", "sink_errors")


class RecordTap:
    """Sees the records a receiver writes (``tap(kind, record)``, :data:`coordinator.store_records.RECORD_KINDS`):
    counts commands, keeps the recent signal frames, and meters the fleet's energy for the live
    regulation score.

    Metering is the ``regulation`` checker's (:func:`tclfleet.fleet.powercheck.regulation_series`),
    done as frames arrive: each telemetry frame's energy counter ``E`` (kWh) minus the same agent's
    previous one is spread over the 10-s fleet-time bins between the two frames' clocks ``t`` —
    what interpolating every counter at the grid times gives — so a bin holds the fleet's energy in
    it, i.e. its mean power, not a snapshot of who is ON. A counter that goes back (the agent
    restarted) starts that agent again; an agent that stops reporting stops adding energy.

    Parameters
    ----------
    speedup : float
        Fleet seconds per wall second.
    epoch : float, optional
        Unix time of fleet clock zero: puts a signal frame recorded with its wall ``ts`` only (the
        harness's observer) on the fleet clock; frames that carry ``t`` (the coordinator's) need none.
    score_span_s : float, default 900.0
        Fleet seconds the live score covers (its last 300 only as response for the delay search).
    margin_s : float, default 30.0
        Fleet seconds behind the newest frame still treated as incomplete (agents report at their
        own times: a bin is scored once every agent has likely reported past it; ≥ 2 telemetry periods).
    keep_bins : int, default 2000
        Energy bins kept (bounded memory whatever the run's length).
    """

    STEP_S = 10.0      # PJM's sample period, fleet s
    TAIL_S = 300.0     # response past the scored signal: the delay search's 5 minutes

    def __init__(self, speedup: float = 1.0, epoch: float | None = None, score_span_s: float = 900.0,
                 margin_s: float = 30.0, keep_bins: int = 2000) -> None:
        if not (math.isfinite(speedup) and speedup > 0):
            raise ValueError(f"speedup must be positive, got {speedup!r}")
        if score_span_s < 2 * self.TAIL_S:
            raise ValueError(f"score_span_s must be at least {2 * self.TAIL_S:g} fleet s, got {score_span_s!r}")
        self.speedup, self.epoch = float(speedup), epoch
        self.score_span_s, self.margin_s, self.keep_bins = float(score_span_s), float(margin_s), int(keep_bins)
        self.lock = threading.Lock()
        self.commands = 0
        self.signals: deque[tuple[float, float, float, float, float]] = deque(maxlen=keep_bins)  # ts, t, r, cap, base
        self._last: dict[str, tuple[float, float]] = {}    # agent -> (t, E) of its last frame
        self._bins: dict[int, float] = {}                   # 10-s fleet bin -> kWh drawn in it
        self._t_max = -math.inf

    def __call__(self, kind: str, rec: dict) -> None:
        if kind == "telemetry":
            frame = rec.get("frame")
            if isinstance(frame, dict) and "E" in frame:
                self._meter(str(frame["src"]), float(frame["t"]), float(frame["E"]))
            return
        with self.lock:
            if kind == "command":
                self.commands += 1
            elif kind == "signal":
                t = rec.get("t")
                if t is None and self.epoch is not None:
                    t = (float(rec["ts"]) - self.epoch) * self.speedup
                if t is not None:
                    self.signals.append((float(rec["ts"]), float(t), float(rec["r"]), float(rec["cap"]),
                                         float(rec["base"])))

    def _meter(self, agent: str, t: float, e: float) -> None:
        step = self.STEP_S
        with self.lock:
            prev = self._last.get(agent)
            self._last[agent] = (t, e)
            self._t_max = max(self._t_max, t)
            if prev is None or t <= prev[0] or e < prev[1]:
                return                     # first frame, a reordered one, or a restarted counter
            t0, e0 = prev
            k = math.floor(t0 / step)
            while k * step < t:
                overlap = min(t, (k + 1) * step) - max(t0, k * step)
                if overlap > 0:
                    self._bins[k] = self._bins.get(k, 0.0) + (e - e0) * overlap / (t - t0)
                k += 1
            if len(self._bins) > self.keep_bins:
                for old in sorted(self._bins)[: len(self._bins) - self.keep_bins]:
                    del self._bins[old]

    def tee(self, sink: Callable[[str, dict], Any] | None) -> Callable[[str, dict], Any]:
        """A sink that shows each record to this tap, then hands it to ``sink`` (its return value).
        A tap error is logged, never passed on: the history must not lose a record to the metrics."""
        def both(kind: str, rec: dict) -> Any:
            try:
                self(kind, rec)
            except Exception:
                log.exception("metrics tap failed on a %s record", kind)
            return None if sink is None else sink(kind, rec)
        return both

    def last_signal(self) -> tuple[float, float, float, float, float] | None:
        """``(ts, t, r, cap, base)`` of the last signal frame, or None."""
        with self.lock:
            return self.signals[-1] if self.signals else None

    def score(self, now: float | None = None) -> dict[str, float] | None:
        """PJM composite and its parts over the trailing span (see the module docstring), or None."""
        from .score import performance_score

        now = time.time() if now is None else now
        with self.lock:
            sig, bins, t_max = list(self.signals), dict(self._bins), self._t_max
        if len(sig) < 2:
            return None
        period = (sig[-1][0] - sig[0][0]) / (len(sig) - 1)      # wall s between frames
        if now - sig[-1][0] > 3 * period + 1.0:                 # regulation has stopped
            return None
        step, n = self.STEP_S, int(round(self.score_span_s / self.STEP_S))
        k_end = math.floor((min(t_max - self.margin_s, sig[-1][1])) / step)   # bins [k_end - n, k_end)
        k0 = k_end - n
        if k0 * step < sig[0][1] or any(k not in bins for k in range(k0, k_end)):
            return None
        ks = np.arange(k0, k_end)
        p = np.array([bins[k] for k in ks]) * 3600.0 / step    # kWh per bin -> mean kW
        ts = np.array([x[1] for x in sig])
        # the frame in force at each bin's middle (the checker's sample-and-hold)
        idx = np.clip(np.searchsorted(ts, (ks + 0.5) * step, side="right") - 1, 0, len(sig) - 1)
        r, cap, base = (np.array([sig[i][j] for i in idx]) for j in (2, 3, 4))
        tail = int(round(self.TAIL_S / step))
        sc = performance_score(r[:n - tail], (p - base) / np.maximum(cap, 1e-9), step=step)
        return {"composite": sc.composite, "accuracy": sc.accuracy, "delay": sc.delay, "precision": sc.precision}


class FleetCollector(Collector):
    """A ``prometheus_client`` collector over one receiver's :class:`~coordinator.intake.Intake`.

    Parameters
    ----------
    intake : coordinator.intake.Intake
        Read under its lock at every scrape.
    commands : callable, optional
        ``commands() -> int``: commands sent so far; default the view's ``commands`` (what a
        coordinator published). The harness passes its tap's count of verified valid commands.
    tap : RecordTap, optional
        Signal frames and samples for the regulation metrics (capacity committed, r, score).
    """

    def __init__(self, intake: Intake, commands: Callable[[], int] | None = None, tap: RecordTap | None = None) -> None:
        self.intake = intake
        self.fleet = intake.fleet
        self.commands = commands
        self.tap = tap
        self.errors = 0

    def collect(self) -> Iterator[Metric]:
        with self.intake.lock:
            v = self.intake.view
            live = set(v.live)
            latest = dict(v.latest)          # frames are never mutated once stored: a shallow copy suffices
            counters = dict(v.counters)
            alpha, view_commands = v.alpha, v.commands
        frames = [tm for a, tm in latest.items() if a in live]
        out: list[Metric] = []
        for part in (lambda: self._fleet(live, frames, alpha, view_commands > 0),
                     lambda: self._commands(latest, view_commands),
                     lambda: self._drops(latest, counters),
                     lambda: self._regulation(frames)):
            try:
                out += part()
            except Exception:       # a bad frame or a bug costs this family, never the scrape or the receiver
                self.errors += 1
                log.exception("metrics family failed")
        out.append(self._counter("tclfleet_exporter_errors", "metric families that failed to compute, over all scrapes",
                                 [((), self.errors)]))
        return iter(out)

    # ------------------------------------------------------------------ families
    def _gauge(self, name: str, doc: str, values: Iterable[tuple[tuple[str, ...], float]],
               labels: tuple[str, ...] = (), unit: str = "") -> GaugeMetricFamily:
        g = GaugeMetricFamily(name, doc, labels=("fleet", *labels), unit=unit)
        for lv, x in values:
            g.add_metric([self.fleet, *lv], float(x))
        return g

    def _counter(self, name: str, doc: str, values: Iterable[tuple[tuple[str, ...], float]],
                 labels: tuple[str, ...] = ()) -> CounterMetricFamily:
        c = CounterMetricFamily(name, doc, labels=("fleet", *labels))
        for lv, x in values:
            c.add_metric([self.fleet, *lv], float(x))
        return c

    def _fleet(self, live: set[str], frames: list[dict], alpha: float, commanded: bool) -> list[Metric]:
        p_agg = sum(tm["P"] for tm in frames if tm["s"] == 1)
        modes: dict[str, int] = {}
        for tm in frames:
            modes[tm["mode"]] = modes.get(tm["mode"], 0) + 1
        out = [self._gauge("tclfleet_live_agents", "agents whose liveliness token is up", [((), len(live))]),
               self._gauge("tclfleet_reporting_agents", "live agents that sent telemetry", [((), len(frames))]),
               self._gauge("tclfleet_p_agg_kw", "eq. (2): latest reported P of the live agents that are ON, kW",
                           [((), p_agg)]),
               self._gauge("tclfleet_agents_by_mode", "live agents reporting each mode",
                           [((m,), n) for m, n in sorted(modes.items())], labels=("mode",)),
               # only a receiver that commands (the coordinator) knows the α in force; the harness's view has none
               *([self._gauge("tclfleet_alpha_rad", "phase separation commanded last, rad", [((), alpha)])]
                 if commanded else [])]
        f = [float(tm["f"]) for tm in frames if math.isfinite(tm["f"])]
        mean = sum(f) / len(f) if f else 0.0
        if mean > 0:   # no frequency from a fleet that has not reported yet: absent, not 0
            out += [self._gauge("tclfleet_frequency_mean_hz", "mean consensus frequency f of the live agents, Hz",
                                [((), mean)]),
                    self._gauge("tclfleet_consensus_spread", "(max f - min f) / mean f over the live agents",
                                [((), (max(f) - min(f)) / mean)]),
                    self._gauge("tclfleet_consensus_rel_std", "population std of f / mean f over the live agents",
                                [((), statistics.pstdev(f) / mean)])]
        return out

    def _commands(self, latest: dict[str, dict], view_commands: int) -> list[Metric]:
        sums = _sum_counters(latest.values())
        sent = self.commands() if self.commands is not None else view_commands
        out = [self._counter("tclfleet_commands_sent", "signed alpha commands sent (coordinator) or verified "
                                                       "valid (harness)", [((), sent)])]
        for what, prefix, doc in (("commands", "cmd", "commands"), ("signals", "sig", "regulation signal frames")):
            out.append(self._counter(f"tclfleet_{what}_applied", f"{doc} the agents applied (sum of {prefix}_applied)",
                                     [((), sums.get(f"{prefix}_applied", 0))]))
            out.append(self._counter(f"tclfleet_{what}_rejected", f"{doc} the agents rejected, by reason "
                                                                   f"(sum of {prefix}_rejected_<reason>)",
                                     _by_prefix(sums, f"{prefix}_rejected_"), labels=("reason",)))
        return out

    def _drops(self, latest: dict[str, dict], counters: dict[str, int]) -> list[Metric]:
        agent = _by_prefix(_sum_counters(latest.values()), "drop_")
        intake = sorted(((k,), n) for k, n in counters.items()
                        if k.startswith(_INTAKE_DROP_PREFIXES) or k in _INTAKE_DROP_NAMES)
        return [self._counter("tclfleet_drops", "frames dropped: by the agents (side=agent, sum of drop_<reason>) "
                                                "or by this receiver's intake (side=intake)",
                              [(("agent", r), n) for (r,), n in agent] + [(("intake", r), n) for (r,), n in intake],
                              labels=("side", "reason"))]

    def _regulation(self, frames: list[dict]) -> list[Metric]:
        from .regulate import LiveRegulator

        caps: list[tuple[tuple[str, ...], float]] = []
        out: list[Metric] = []
        offer = LiveRegulator.offer([list(tm["offer"]) for tm in frames if "offer" in tm])
        if offer is not None:
            caps += [(("offered_up",), offer[0]), (("offered_down",), offer[1])]
        last = self.tap.last_signal() if self.tap is not None else None
        if last is not None:
            caps.append((("committed",), last[3]))
            out += [self._gauge("tclfleet_regulation_signal", "r of the last signal frame", [((), last[2])]),
                    self._gauge("tclfleet_regulation_baseline_kw", "baseline of the last signal frame, kW",
                                [((), last[4])])]
        if caps:
            out.append(self._gauge("tclfleet_regulation_capacity_kw", "regulation capacity: committed (last signal "
                                                                      "frame) and offered (median agent report), kW",
                                   sorted(caps), labels=("kind",)))
        score = self.tap.score() if self.tap is not None else None
        if score is not None:
            out.append(self._gauge("tclfleet_regulation_score", "PJM Manual 12 score over the trailing "
                                                                "15 fleet minutes (metered response)",
                                   [((k,), x) for k, x in score.items()], labels=("part",)))
        return out


def _sum_counters(frames: Iterable[dict]) -> dict[str, int]:
    out: dict[str, int] = {}
    for tm in frames:
        for k, n in tm.get("cnt", {}).items():
            out[k] = out.get(k, 0) + int(n)
    return out


def _by_prefix(sums: dict[str, int], prefix: str) -> list[tuple[tuple[str, ...], float]]:
    return sorted(((k[len(prefix):],), n) for k, n in sums.items() if k.startswith(prefix) and len(k) > len(prefix))


class MetricsServer:
    """The running exporter: ``port`` (the bound one), ``url``; :meth:`close` stops it."""

    def __init__(self, httpd: Any, thread: threading.Thread, addr: str) -> None:
        self.httpd, self.thread = httpd, thread
        self.addr = addr
        self.port = int(httpd.server_port)

    @property
    def url(self) -> str:
        host = f"[{self.addr}]" if ":" in self.addr else self.addr
        return f"http://{host}:{self.port}/metrics"

    def close(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()
        self.thread.join(5.0)


def serve(collector: Collector, port: int, addr: str = "127.0.0.1") -> MetricsServer:
    """Serve ``collector`` alone (its own registry: no process or platform metrics of the default
    one) at ``http://addr:port/metrics``; ``port`` 0 picks a free port (:attr:`MetricsServer.port`).

    Raises
    ------
    OSError
        If the address cannot be bound (in use, not local).
    """
    from prometheus_client import start_http_server

    if not (isinstance(port, int) and 0 <= port <= 65535):
        raise ValueError(f"metrics port must be an integer in [0, 65535], got {port!r}")
    reg = CollectorRegistry(auto_describe=False)
    reg.register(collector)
    httpd, thread = start_http_server(port, addr=addr, registry=reg)
    return MetricsServer(httpd, thread, addr)
