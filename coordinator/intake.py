"""The fleet as a receiver sees it over Zenoh: telemetry, membership and hellos, taken in.

Shared by the coordinator (:class:`coordinator.service.Coordinator`) and the fleet harness's
observer (:class:`tclfleet.fleet.observer.Observer`):

* **Bounded inbox** — Zenoh callbacks only enqueue (:class:`tclbase.inbox.Inbox`: beyond its
  bounds frames are shed, counted ``inbox_shed_<kind>``); an oversized telemetry or hello frame is
  dropped (counted) before it is queued. Extra subscriptions (signed commands, signal frames) feed
  the same inbox for the owner to handle.
* **Validation** — telemetry by :func:`edge_agent.wire.decode_telemetry` (the one validator), hellos
  by :func:`edge_agent.wire.decode_hello`; the frame's ``src`` must be the agent its key names. Bad
  frames are dropped and counted (``tm_dropped``, ``tm_drop_<reason>``; ``hello_drop_<reason>``).
* **Latest-frame table and live set** (:class:`coordinator.fleet_view.FleetView`) — the last
  accepted frame of each agent; the live set from the liveliness tokens
  ``tclfleet/<fleet>/alive/<id>`` (joins and leaves go to the sink).
  A device's reported P is bounded by its rated P (its hello's, else the frame's own ``Prated``):
  one lying device must not skew P_agg; violations are counted (``tm_p_over_rated``) and clamped.
* **P_agg** — eq. (2) of the paper, ``P_agg = Σ_j P_j s_j`` over the live agents: the sum of the
  latest reported P of the live agents that are ON.

What is taken in goes to the optional ``sink(kind, record)`` (the store's record format,
:data:`coordinator.store_records.RECORD_KINDS`): ``membership`` ``{ts, agent, event}`` and ``telemetry``
``{ts, frame}`` (ts: when it was received); a failing sink is counted (``sink_errors``), never fatal.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Mapping
from typing import Any

from edge_agent import wire
from tclbase import keyexpr
from tclbase.inbox import Inbox

from .fleet_view import FleetView

log = logging.getLogger("coordinator.intake")


class Intake:
    """Telemetry, membership and hello intake of one fleet (see module docstring).

    Call :meth:`subscribe` on a Zenoh session, then feed what :meth:`get` returns to :meth:`handle`
    (its kinds, :data:`KINDS`) or to the owner's own handlers (extra subscriptions, control items).
    """

    KINDS = ("alive", "tm", "hello")

    def __init__(self, fleet: str, sink: Callable[[str, dict], Any] | None = None, inbox_items: int = 50_000,
                 inbox_bytes: int = 32 << 20) -> None:
        self.fleet = fleet
        self.sink = sink
        self.view = FleetView()
        self.lock = threading.Lock()
        self.inbox = Inbox(max_items=inbox_items, max_bytes=inbox_bytes,
                           on_shed=lambda k: self.count("inbox_shed_" + k))

    # ------------------------------------------------------------------ counting and recording
    def count(self, k: str, n: int = 1) -> None:
        with self.lock:
            self.view.counters[k] = self.view.counters.get(k, 0) + n

    def emit(self, kind: str, rec: dict) -> None:
        """Hand a record to the sink; a failing sink is counted, never fatal."""
        if self.sink is None:
            return
        try:
            self.sink(kind, rec)
        except Exception:
            self.count("sink_errors")
            log.exception("sink failed for %s", kind)

    # ------------------------------------------------------------------ Zenoh side (callbacks only enqueue)
    def subscribe(self, session: Any, extra: Mapping[str, str] | None = None,
                  accept: Callable[[str], bool] | None = None) -> list[Any]:
        """Declare the liveliness, telemetry and hello subscribers on ``session``, plus one per
        ``extra`` ``{kind: key}`` whose payloads are queued as ``(kind, raw, ts)``; returns the
        declarations (undeclare them on stop). ``accept(agent_id)``: take only those agents'
        tokens, telemetry and hellos from this session (an observer with one session per emulated
        host hears each agent through its own host's router, also while hosts are cut apart)."""
        import zenoh

        offer, count, f = self.inbox.offer, self.count, self.fleet
        ok = accept if accept is not None else (lambda _agent: True)

        def on_alive(sample):
            key = str(sample.key_expr)
            if not ok(keyexpr.agent_of(key, f, "alive") or ""):
                return
            offer("alive", ("alive", key, sample.kind == zenoh.SampleKind.PUT, time.time()), len(key))

        def bounded(kind, limit, drops, leaf):
            def on(sample):
                key = str(sample.key_expr)
                if accept is not None and not ok(keyexpr.agent_of(key, f, leaf) or ""):
                    return
                raw = sample.payload.to_bytes()
                if len(raw) > limit:   # what the decoder would drop, before queueing
                    for k in drops:
                        count(k)
                    return
                offer(kind, (kind, key, raw, time.time()), len(raw))
            return on

        def raw_of(kind):
            def on(sample):
                raw = sample.payload.to_bytes()
                offer(kind, (kind, raw, time.time()), len(raw))
            return on

        cb = zenoh.handlers.Callback
        decls = [
            session.liveliness().declare_subscriber(keyexpr.alive_all(f), cb(on_alive, indirect=False), history=True),
            session.declare_subscriber(keyexpr.telemetry_all(f), cb(bounded("tm", wire.MAX_TELEMETRY_BYTES,
                                                                         ("tm_dropped", "tm_drop_size"), "telemetry"),
                                                                 indirect=False)),
            session.declare_subscriber(keyexpr.hello(f, "*"), cb(bounded("hello", wire.MAX_HELLO_BYTES,
                                                                      ("hello_drop_size",), "hello"), indirect=False)),
        ]
        for kind, key in (extra or {}).items():
            decls.append(session.declare_subscriber(key, cb(raw_of(kind), indirect=False)))
        return decls

    def get(self, timeout: float | None = None) -> Any:
        """The oldest queued item; raises ``queue.Empty`` after ``timeout`` s."""
        return self.inbox.get(timeout=timeout)

    # ------------------------------------------------------------------ taking frames in (one thread)
    def handle(self, ev: tuple) -> bool:
        """Take in one queued ``alive``/``tm``/``hello`` item; True iff it changed the live set."""
        kind = ev[0]
        if kind == "alive":
            return self.on_alive(ev[1], ev[2], ev[3])
        if kind == "tm":
            self.on_telemetry(ev[1], ev[2], ev[3])
        elif kind == "hello":
            self.on_hello(ev[1], ev[2])
        else:
            raise ValueError(f"not an intake item: {kind!r}")
        return False

    def on_alive(self, key: str, alive: bool, ts: float) -> bool:
        agent = keyexpr.agent_of(key, self.fleet, "alive")
        if agent is None:
            self.count("alive_bad_key")
            return False
        with self.lock:
            changed = (agent in self.view.live) != alive
            (self.view.live.add if alive else self.view.live.discard)(agent)
        if changed:
            self.emit("membership", {"ts": ts, "agent": agent, "event": "join" if alive else "leave"})
        return changed

    def on_hello(self, key: str, raw: bytes) -> None:
        agent = keyexpr.agent_of(key, self.fleet, "hello")
        try:
            h = wire.decode_hello(raw)
        except wire.Drop as e:
            self.count("hello_drop_" + e.reason)
            return
        if h["src"] != agent:
            self.count("hello_drop_src_mismatch")
            return
        with self.lock:
            self.view.info[agent] = {"P": h["P"], "d": h["d"], "fnat": h["fnat"]}

    def on_telemetry(self, key: str, raw: bytes, ts: float) -> dict | None:
        """Validate, bound and keep one frame; returns the accepted map (None if dropped)."""
        agent = keyexpr.agent_of(key, self.fleet, "telemetry")
        try:
            tm = wire.decode_telemetry(raw)
            if agent is None or tm["src"] != agent:
                raise wire.Drop("src_mismatch")
        except wire.Drop as e:
            self.count("tm_dropped")
            self.count("tm_drop_" + e.reason)
            return None
        with self.lock:
            inf = self.view.info.get(agent)
        rated = inf["P"] if inf is not None else tm.get("Prated")
        if rated is not None and tm["P"] > rated * (1 + 1e-9):
            self.count("tm_p_over_rated")
            tm = dict(tm, P=float(rated))
        with self.lock:
            self.view.latest[agent] = tm
            if inf is None and "Prated" in tm and "dnat" in tm:
                # its hello went by before this receiver started: telemetry carries the same facts
                self.view.info[agent] = {"P": float(tm["Prated"]), "d": float(tm["dnat"]), "fnat": float(tm["fnat"])}
                self.view.counters["info_from_telemetry"] = self.view.counters.get("info_from_telemetry", 0) + 1
        self.count("tm_accepted")
        self.emit("telemetry", {"ts": ts, "frame": tm})
        return tm

    # ------------------------------------------------------------------ what the fleet does
    def live_frames(self) -> list[dict]:
        """The latest frame of every live agent that reported one."""
        with self.lock:
            return [tm for a, tm in self.view.latest.items() if a in self.view.live]

    def sample(self, ts: float | None = None) -> dict[str, Any]:
        """``{ts, p_agg, n_live, n_reporting}`` now: a ``sample`` record (not emitted). ``p_agg`` is
        eq. (2): the latest reported P of the live agents that are ON, summed, kW."""
        with self.lock:
            n_live = len(self.view.live)
            frames = [tm for a, tm in self.view.latest.items() if a in self.view.live]
        return {"ts": time.time() if ts is None else ts, "p_agg": float(sum(tm["P"] for tm in frames if tm["s"] == 1)),
                "n_live": n_live, "n_reporting": len(frames)}

    def p_agg(self) -> float:
        """Eq. (2), kW (see :meth:`sample`)."""
        return self.sample()["p_agg"]


class HeardCommands:
    """Command and signal frames heard on the fleet's keys (``extra={"cmd": …, "sig": …}`` of
    :meth:`Intake.subscribe`), verified with the fleet's key as the agents verify them.

    :meth:`record` turns one raw frame into the record a recorder takes: ``("command", {...})``
    or ``("signal", {...})`` for a valid frame, ``("event", {"kind": "command_rejected" |
    "signal_rejected", "detail": {"reason"}})`` for a forged, replayed, expired or malformed one.
    Used by the fleet harness's observer and the dashboard's live feed."""

    def __init__(self, key: Any, fleet: str) -> None:
        from edge_agent.verifier import CommandVerifier

        self.verifiers = {"cmd": CommandVerifier(key, fleet), "sig": CommandVerifier(key, fleet, kind="sig")}

    def record(self, kind: str, raw: bytes, ts: float) -> tuple[str, dict[str, Any], dict[str, Any] | None]:
        """``(record kind, record, verified payload or None)`` of frame ``raw`` (kind ``cmd``/``sig``)."""
        from edge_agent.envelope import CommandRejected

        try:
            payload = self.verifiers[kind].verify(raw, ts)
        except CommandRejected as e:
            return "event", {"ts": ts, "kind": "command_rejected" if kind == "cmd" else "signal_rejected",
                             "agent": None, "detail": {"reason": e.reason}}, None
        b = payload["body"]
        if kind == "sig":
            return "signal", {"ts": ts, "seq": payload["seq"], "r": b["r"], "cap": b["cap"], "base": b["base"]}, payload
        return "command", {"ts": ts, "alpha": b["alpha"], "seq": payload["seq"], "mode": b["mode"], "n": b["n"],
                           "expires": payload["expires"], "slots": b["slots"]}, payload

