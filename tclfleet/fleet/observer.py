"""The harness's own view of the fleet over Zenoh: it records telemetry, membership and every
command it sees (verified with the fleet key, so forged and replayed ones are recorded as such)
into the history, and samples P_agg (eq. (2)) from the latest frames.

Zenoh callbacks only enqueue, into a bounded inbox (:mod:`edge_agent.inbox`: frames beyond its
bounds are shed and counted ``inbox_shed_<kind>``); one thread validates and records.
"""

from __future__ import annotations

import queue
import threading
import time
from typing import Any

from edge_agent import keys, wire
from edge_agent.auth import CommandRejected, CommandVerifier
from edge_agent.inbox import Inbox

from .history import History


class Observer:
    def __init__(self, fleet: str, endpoints: list[str], history: History, key: Any, sample_s: float = 0.5) -> None:
        self.fleet = fleet
        self.endpoints = endpoints
        self.history = history
        self.verifier = CommandVerifier(key, fleet)
        self.sig_verifier = CommandVerifier(key, fleet, kind="sig")
        self.sample_s = sample_s
        self.latest: dict[str, dict] = {}
        self.live: set[str] = set()
        self.counters: dict[str, int] = {}
        self.valid_alphas: set[float] = set()
        self.last_valid: bytes | None = None
        self._q = Inbox(max_items=100_000, max_bytes=64 << 20)
        self._running = False
        self.session = None
        self._decls: list[Any] = []
        self.lock = threading.Lock()

    def count(self, k: str) -> None:
        self.counters[k] = self.counters.get(k, 0) + 1

    def start(self) -> Observer:
        import zenoh

        from edge_agent.config import zenoh_config
        from edge_agent.worker import open_session

        self.session = s = open_session(lambda: zenoh_config(mode="client", connect=self.endpoints))
        offer = self._q.offer
        cb = zenoh.handlers.Callback

        def on_tm(smp):
            raw = smp.payload.to_bytes()
            offer("tm", ("tm", str(smp.key_expr), raw, time.time()), len(raw))

        def on_alive(smp):
            offer("alive", ("alive", str(smp.key_expr), smp.kind == zenoh.SampleKind.PUT, time.time()), 64)

        def on_signed(kind):
            def on(smp):
                raw = smp.payload.to_bytes()
                offer(kind, (kind, raw, time.time()), len(raw))
            return on

        self._decls = [
            s.declare_subscriber(keys.telemetry_all(self.fleet), cb(on_tm, indirect=False)),
            s.liveliness().declare_subscriber(keys.alive_all(self.fleet), cb(on_alive, indirect=False), history=True),
            s.declare_subscriber(keys.cmd_state(self.fleet), cb(on_signed("cmd"), indirect=False)),
            s.declare_subscriber(keys.cmd_signal(self.fleet), cb(on_signed("sig"), indirect=False)),
        ]
        self._running = True
        self._thread = threading.Thread(target=self._loop, name="observer", daemon=True)
        self._thread.start()
        return self

    def publisher(self, key: str):
        return self.session.declare_publisher(key)

    def _loop(self) -> None:
        next_sample = time.monotonic() + self.sample_s
        while self._running:
            try:
                ev = self._q.get(timeout=0.1)
            except queue.Empty:
                ev = None
            if ev is not None:
                self._handle(ev)
            if time.monotonic() >= next_sample:
                next_sample += self.sample_s
                with self.lock:
                    p = sum(tm["P"] for a, tm in self.latest.items() if a in self.live)
                    n_rep = sum(1 for a in self.latest if a in self.live)
                    n_live = len(self.live)
                self.history.sample(p, n_live, n_rep)

    def _handle(self, ev: tuple) -> None:
        kind = ev[0]
        if kind == "tm":
            agent = keys.agent_of(ev[1], self.fleet, "telemetry")
            try:
                tm = wire.decode_telemetry(ev[2])
            except wire.Drop as e:
                self.count("tm_drop_" + e.reason)
                return
            if agent is None or tm["src"] != agent:
                self.count("tm_drop_src_mismatch")
                return
            with self.lock:
                self.latest[agent] = tm
            self.count("tm")
            self.history.telemetry(tm, ev[3])
        elif kind == "alive":
            agent = keys.agent_of(ev[1], self.fleet, "")
            if agent is None:
                return
            with self.lock:
                was = agent in self.live
                (self.live.add if ev[2] else self.live.discard)(agent)
            if was != ev[2]:
                self.history.event("join" if ev[2] else "leave", agent, ts=ev[3])
        elif kind == "sig":
            try:
                payload = self.sig_verifier.verify(ev[1], ev[2])
            except CommandRejected as e:
                self.history.event("signal_rejected", None, ts=ev[2], reason=e.reason)
                return
            b = payload["body"]
            self.history.event("signal", None, ts=ev[2], seq=payload["seq"], r=b["r"], cap=b["cap"], base=b["base"])
        elif kind == "cmd":
            try:
                payload = self.verifier.verify(ev[1], ev[2])
            except CommandRejected as e:
                self.history.event("command_rejected", None, ts=ev[2], reason=e.reason)
                return
            b = payload["body"]
            self.valid_alphas.add(float(b["alpha"]))
            self.last_valid = ev[1]
            self.history.event("command", None, ts=ev[2], seq=payload["seq"], alpha=b["alpha"], mode=b["mode"],
                               n=b["n"], expires=payload["expires"], slots=b["slots"])

    def inbox_stats(self) -> dict:
        """The inbox's offered / queued / shed counts by kind (every frame the observer saw)."""
        return self._q.stats()

    def stop(self) -> None:
        self._running = False
        if hasattr(self, "_thread"):
            self._thread.join(5.0)
        while True:
            try:
                self._handle(self._q.get_nowait())
            except queue.Empty:
                break
        for d in self._decls:
            try:
                d.undeclare()
            except Exception:
                pass
        if self.session is not None:
            self.session.close()
