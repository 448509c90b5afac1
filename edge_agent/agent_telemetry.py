"""What an agent tells the fleet about itself: its hello (rated power, duty, natural frequency,
neighbours; again every ``hello_period_s``) and its telemetry (``telemetry_hz``: s, T, f, P,
consensus state and counters).

A mixin of :class:`edge_agent.agent.Agent`: its methods run on the agent's scheduler thread and
use the agent's state.
"""

from __future__ import annotations

import itertools
import time

import numpy as np

from tclbase import keyexpr

from . import wire
from .faults import INJECT_COUNTERS

LAG_WINDOW = 256   # gossip frames the telemetry's lag percentiles are taken over


class Reporting:
    """The hello and telemetry of one agent."""

    def _send_hello(self) -> None:
        try:
            self.session.put(keyexpr.hello(self.fleet, self.id),
                             wire.encode_hello(self.id, time.time(), self.f_nat, self.d_nat, self.cfg.P,
                                               self.neighbours, _version()))
            self.count("tx_hello")
        except Exception:
            self.count("tx_error")

    def _hello_timer(self) -> None:
        """The hello again every ``hello_period_s``: a coordinator (re)started after this agent
        joined learns its rated P, duty and frequency without a round trip."""
        if self.closed:
            return
        self.worker.call_at(time.monotonic() + self.cfg.hello_period_s, self._hello_timer)
        self._send_hello()

    def telemetry(self) -> dict:
        s = self.law.s
        cnt = dict(self.counters)
        for k in INJECT_COUNTERS:
            cnt[k] = self.faults.counts[k]
        cnt["worker_rx_overload"] = self.worker.overload
        if self.lags:   # gauges: the gossip lag (sender's clock to delivery) of the last frames, ms
            # the two order statistics of a sort, by a partial sort (np.partition puts them in place)
            recent = np.fromiter(itertools.islice(reversed(self.lags), LAG_WINDOW), dtype=float)
            n = len(recent)
            i50, i99 = n // 2, min(n - 1, (99 * n) // 100)
            recent.partition(sorted({i50, i99}))
            cnt["lag_p50_ms"] = int(float(recent[i50]) * 1000)
            cnt["lag_p99_ms"] = int(float(recent[i99]) * 1000)
        return {"src": self.id, "ts": time.time(), "t": self.last_t if self.last_t == self.last_t else 0.0,
                "s": s, "T": self.law.T, "f": self.cons.estimate, "fl": self.f_law, "fnat": self.f_nat, "P": s * self.cfg.P,
                "mode": self.mode, "alpha": self.alpha, "slot": self.slot, "guard": self.law.guard,
                "ovr": self.law.overrides, "duty": self.law.duty, "dnat": self.d_nat, "Prated": self.cfg.P,
                "lock": self.law.lockouts, "offer": self.offer(), "E": self.law.energy, "Ts": self.cfg.Ts,
                "cons": {"y": float(self.cons.y), "z": float(self.cons.z), "r": self.cons.round,
                         "D": len(self.live), "est": self.cons.estimate},
                "cnt": cnt, **self.weather_telemetry()}   # under weather: Ta, base (edge_agent.agent_weather)

    def _telemetry_timer(self) -> None:
        if self.closed:
            return
        self.worker.call_at(time.monotonic() + 1.0 / self.cfg.telemetry_hz, self._telemetry_timer)
        try:
            self._pub_tm.put(wire.encode_telemetry(self.telemetry()))
            self.count("tx_telemetry")
        except Exception:
            self.count("tx_error")


def _version() -> str:
    try:
        from tclbase import __version__
        return __version__
    except Exception:
        return "0"
