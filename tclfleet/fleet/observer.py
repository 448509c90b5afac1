"""The harness's own view of the fleet over Zenoh.

Telemetry, membership and hellos are taken in by the coordinator's intake
(:class:`coordinator.intake.Intake`: bounded inbox, the wire validator, drop counters, latest-frame
table, live set, P_agg as eq. (2)), recording into the history. What only the harness does is
here: it verifies every command and signal frame it sees with the fleet key (so forged and
replayed ones are recorded as such, valid ones into the history's commands) and samples P_agg
into the history every ``sample_s``. Zenoh callbacks only enqueue; one thread records.
"""

from __future__ import annotations

import queue
import threading
from typing import Any

from coordinator.intake import HeardCommands, Intake
from tclbase import keyexpr

from .feed import FeedThread
from .history import History


class Observer:
    """``endpoints``: the router(s) of a one-host fleet. With emulated hosts, ``host_endpoints``
    gives each host's router (a unix socket: the harness stays in the root namespace) and
    ``host_of`` each agent's host: one client session per host, each taking only its own host's
    agents, so the observer sees every agent also while hosts are cut apart. Commands and signals
    are heard on every host's session (the coordinator's host's alone missed 13 s of re-signed
    commands after a cut healed, which every agent obeyed: command_safety then failed 300 agents
    for an α no recorded command carried); each frame is taken once (:class:`FrameCopies`)."""

    def __init__(self, fleet: str, endpoints: list[str], history: History, key: Any, sample_s: float = 0.5,
                 host_endpoints: list[list[str]] | None = None, host_of: dict[str, int] | None = None) -> None:
        self.fleet = fleet
        self.endpoints = endpoints
        self.host_endpoints = host_endpoints
        self.host_of = host_of if host_of is not None else {}
        self.sessions: list[Any] = []
        self.history = history
        self.intake = Intake(fleet, history.sink(), inbox_items=100_000, inbox_bytes=64 << 20)
        self.heard = HeardCommands(key, fleet)
        self.sample_s = sample_s
        self.valid_alphas: set[float] = set()
        self.last_valid: bytes | None = None
        self._decls: list[Any] = []
        self.copies = FrameCopies()
        self._feed = FeedThread(self.intake, self._handle, lambda rec: self.intake.emit("sample", rec), sample_s,
                                "observer", "observer_errors")

    # the intake's view, read under ``lock``
    @property
    def lock(self) -> threading.Lock:
        return self.intake.lock

    @property
    def live(self) -> set[str]:
        return self.intake.view.live

    @property
    def latest(self) -> dict[str, dict]:
        return self.intake.view.latest

    @property
    def counters(self) -> dict[str, int]:
        return self.intake.view.counters

    def start(self) -> Observer:
        from tclbase.zsession import open_session, zenoh_config

        extra = {"cmd": keyexpr.cmd_state(self.fleet), "sig": keyexpr.cmd_signal(self.fleet)}
        if self.host_endpoints is None:
            s = open_session(lambda: zenoh_config(mode="client", connect=self.endpoints))
            self.sessions = [s]
            self._decls = self.intake.subscribe(s, extra=extra)
        else:
            for h, eps in enumerate(self.host_endpoints):
                s = open_session(lambda eps=eps: zenoh_config(mode="client", connect=eps))
                self.sessions.append(s)
                # commands and signals from every host's router, tagged with the session (kind@h)
                ex = {(k if h == 0 else f"{k}@{h}"): key for k, key in extra.items()}
                self._decls += self.intake.subscribe(s, extra=ex, accept=lambda a, h=h: self.host_of.get(a, -1) == h)
        self._feed.start()
        return self

    def _handle(self, ev: tuple) -> None:
        kind = ev[0]
        if kind in Intake.KINDS:
            self.intake.handle(ev)
            return
        kind, _, via = kind.partition("@")
        if not self.copies.first(kind, ev[1], int(via or 0)):
            return      # the same frame through another host's router
        rk, rec, payload = self.heard.record(kind, ev[1], ev[2])
        if rk == "command":
            self.valid_alphas.add(float(rec["alpha"]))
            self.last_valid = ev[1]
        self.history.record(rk, rec)

    def inbox_stats(self) -> dict:
        """The inbox's offered / queued / shed counts by kind (every frame the observer saw)."""
        return self.intake.inbox.stats()

    def stop(self) -> None:
        self._feed.stop()
        while True:
            try:
                self._handle(self.intake.inbox.get_nowait())
            except queue.Empty:
                break
        for d in self._decls:
            try:
                d.undeclare()
            except Exception:
                pass
        for s in self.sessions:
            s.close()


class FrameCopies:
    """Which arrivals of a command or signal frame are new, when one frame reaches the observer
    through several sessions (one per emulated host). The k-th arrival of the same bytes through
    one session is new iff no other session has delivered it k times yet: each copy the routers
    fan out is taken once, and a frame really sent again (a replay, which every session hears
    again) is taken again, to be judged (rejected as replayed) like the agents judge it. Remembers
    the last ``keep`` distinct frames."""

    def __init__(self, keep: int = 512) -> None:
        from collections import OrderedDict

        self.keep = keep
        self._seen: OrderedDict[tuple[str, bytes], dict[int, int]] = OrderedDict()
        self.duplicates = 0

    def first(self, kind: str, raw: bytes, via: int) -> bool:
        key = (kind, bytes(raw))
        counts = self._seen.get(key)
        if counts is None:
            counts = self._seen[key] = {}
            if len(self._seen) > self.keep:
                self._seen.popitem(last=False)
        else:
            self._seen.move_to_end(key)
        k = counts.get(via, 0) + 1
        counts[via] = k
        others = max((c for h, c in counts.items() if h != via), default=0)
        if k > others:
            return True
        self.duplicates += 1
        return False
