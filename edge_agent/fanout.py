"""How the agents of a worker share Zenoh subscribers, queries and liveliness subscribers.

Agents never declare Zenoh subscribers themselves: :meth:`SubscriptionFanout.subscribe` declares
**one subscriber per (session, key expression)** and fans each sample out to every agent of the
worker listening to that key, decoding the frame once. With a session per agent this is exactly
one subscriber per listener; on a shared session it turns the 1,000 ``cmd/state`` and ``ctl``
subscribers of 1,000 agents into one each, and the four gossip subscribers to a neighbour held by
its four neighbours in the same worker into one — a router propagates, and a session matches,
every declared subscriber, and each delivery is a Zenoh-to-Python callback. Likewise
:meth:`SubscriptionFanout.fetch` runs one ``get`` for all agents asking the same question at
once, and :meth:`SubscriptionFanout.watch_alive` one fleet-wide liveliness subscriber per shared
session.

Every subscribed frame is bounded on its way to the scheduler, per key and for the whole worker;
what does not fit is shed in the Zenoh callback and counted.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

from .wire import Drop

FRAME_OVERHEAD = 200          # bytes charged per queued frame besides its payload (tuples, float)
SHED_REASONS = ("backlog", "key_backlog", "bytes")


class Listener:
    """One agent's interest in a key expression (:meth:`Worker.subscribe`); ``undeclare()`` ends it."""

    __slots__ = ("worker", "entry", "handler")

    def __init__(self, worker: SubscriptionFanout, entry: _Fanout, handler: Callable) -> None:
        self.worker, self.entry, self.handler = worker, entry, handler

    def undeclare(self) -> None:
        self.worker._unlisten(self)


class _Fanout:
    """The Zenoh subscriber of one (session, key) and the handlers of the agents listening to it.

    ``handlers`` is a tuple replaced whole (copy on write), so the scheduler thread iterates it
    without a lock while agents are added from another thread."""

    __slots__ = ("fk", "decode", "handlers", "sub", "worker", "pending", "pending_bytes", "max_items", "max_bytes",
                 "seen", "queued", "shed")

    def __init__(self, worker: SubscriptionFanout, fk: tuple[int, str], decode: Callable | None, max_items: int = 256,
                 max_bytes: int = 4 << 20) -> None:
        self.worker, self.fk, self.decode = worker, fk, decode
        self.handlers: tuple = ()
        self.sub = None
        # frames of this key waiting for the scheduler (bounded: a flood on one key is shed at its
        # own bound and cannot crowd out the others)
        self.pending = self.pending_bytes = 0
        self.max_items, self.max_bytes = max_items, max_bytes
        self.seen = self.queued = self.shed = 0    # frames of this key: seen == queued + shed

    def dispatch(self, raw: bytes, t_arr: float, *key: str) -> None:
        self.worker._dequeued(self, len(raw))
        msg: Any = raw
        if self.decode is not None:
            try:
                msg = self.decode(raw)
            except Drop as e:   # each listener counts the invalid frame under its own drop_<reason>
                msg = e
        for h in self.handlers:
            try:
                h(msg, t_arr, *key)   # keyed subscriptions (wildcards) also pass the sample's key
            except Exception:   # one agent's failure must not starve the others of the frame
                self.worker._failed(h)


class _Fetch:
    """One ``get`` in flight on a session and the agents waiting for its replies."""

    __slots__ = ("waiters", "replies")

    def __init__(self) -> None:
        self.waiters: list[Callable] = []
        self.replies: list[tuple[bytes, float]] = []


class SubscriptionFanout:
    """Shared subscriptions, queries and liveliness of a worker's agents (a base of
    :class:`edge_agent.worker.Worker`, which provides ``post``, ``session`` and ``_failed``)."""

    def __init__(self) -> None:
        # Gossip frames arriving while more than max_backlog items wait are shed in the Zenoh
        # callback (counted in `overload`, approximately: incremented from Zenoh's threads).
        # Ratio consensus loses nothing by it: the next frame carries the running sums.
        self.max_backlog = 200_000
        # Every subscribed frame is bounded on its way to the scheduler: per key (max_items /
        # max_bytes of its subscription) and for the whole worker (max_backlog_bytes). What does
        # not fit is shed in the Zenoh callback and counted in `shed` (by reason) and `overload`
        # (total); `rx_frames` counts every frame the callbacks saw, `rx_queued` those queued, so
        # rx_frames == rx_queued + overload.
        self.max_backlog_bytes = 24 << 20
        self.overload = 0
        self.shed = dict.fromkeys(SHED_REASONS, 0)
        self.rx_frames = self.rx_queued = 0
        self.backlog_bytes = 0
        self._rx_lock = threading.Lock()
        self._alive_subs: dict[str, Any] = {}                 # fleet -> its alive/* subscriber
        self._alive_watch: dict[tuple[str, str], set] = {}    # (fleet, neighbour) -> agents watching
        self._alive_state: dict[tuple[str, str], bool] = {}   # (fleet, neighbour) -> last liveliness seen
        self._fan_lock = threading.Lock()   # guards the shared-subscription tables below
        self._fanouts: dict[tuple[int, str], _Fanout] = {}
        self._fetches: dict[tuple[int, str], _Fetch] = {}
        self.zenoh_subscribers = 0   # declared through subscribe() and still live

    # ------------------------------------------------------------------ subscriptions (one per key)
    def subscribe(self, session, key: str, handler: Callable, decode: Callable | None = None,
                  shed: bool = False, max_items: int | None = None, max_bytes: int | None = None,
                  keyed: bool = False) -> Listener:
        """Call ``handler(msg, t_arrival)`` on the scheduler thread for every sample on ``key``.

        ``msg`` is the payload bytes, or ``decode(bytes)`` (run once per sample for all listeners;
        a :class:`edge_agent.wire.Drop` it raises is passed as ``msg``). ``shed``: drop samples in
        the Zenoh callback while the scheduler's backlog exceeds :attr:`max_backlog` (counted in
        :attr:`overload`). Every key is also bounded on its own (``max_items`` frames, ``max_bytes``;
        defaults 1,024 / 1 MiB for shed keys, 256 / 4 MiB for the others: commands are large) and
        by the worker's :attr:`max_backlog_bytes`; frames beyond are shed and counted in
        :attr:`shed`. The first listener of (session, key) declares the Zenoh subscriber, the
        last one to leave undeclares it. ``keyed``: the handler is called as
        ``handler(msg, t_arrival, key)`` with the sample's key expression (for wildcards)."""
        import zenoh

        with self._fan_lock:
            fk = (id(session), key)
            e = self._fanouts.get(fk)
            if e is None:
                e = self._fanouts[fk] = _Fanout(self, fk, decode,
                                                max_items or (1024 if shed else 256),
                                                max_bytes or ((1 << 20) if shed else (4 << 20)))
                post, mono, dq, dispatch = self.post, time.monotonic, self._dq, e.dispatch
                limit = self.max_backlog if shed else None
                admit = self._admit

                if keyed:
                    def cb(sample):
                        raw = sample.payload.to_bytes()
                        if admit(e, len(raw), dq, limit):
                            post(dispatch, raw, mono(), str(sample.key_expr))
                else:
                    def cb(sample):
                        raw = sample.payload.to_bytes()
                        if admit(e, len(raw), dq, limit):   # else shed here rather than grow without bound
                            post(dispatch, raw, mono())
                e.sub = session.declare_subscriber(key, zenoh.handlers.Callback(cb, indirect=False))
                self.zenoh_subscribers += 1
            e.handlers = e.handlers + (handler,)
            return Listener(self, e, handler)

    def _admit(self, e: _Fanout, n: int, dq: deque, limit: int | None) -> bool:
        """Zenoh thread: may a frame of ``n`` bytes for ``e`` be queued? Counts it either way."""
        cost = n + FRAME_OVERHEAD
        with self._rx_lock:
            self.rx_frames += 1
            e.seen += 1
            if limit is not None and len(dq) > limit:
                why = "backlog"
            elif e.pending >= e.max_items or e.pending_bytes + cost > e.max_bytes:
                why = "key_backlog"
            elif self.backlog_bytes + cost > self.max_backlog_bytes:
                why = "bytes"
            else:
                e.pending += 1
                e.pending_bytes += cost
                self.backlog_bytes += cost
                self.rx_queued += 1
                e.queued += 1
                return True
            e.shed += 1
            self.shed[why] += 1
            self.overload += 1
            return False

    def _dequeued(self, e: _Fanout, n: int) -> None:
        cost = n + FRAME_OVERHEAD
        with self._rx_lock:
            e.pending -= 1
            e.pending_bytes -= cost
            self.backlog_bytes -= cost

    def rx_stats(self) -> dict[str, int]:
        """Frames seen by the subscription callbacks, queued, shed (total and by reason)."""
        with self._rx_lock:
            return {"rx_frames": self.rx_frames, "rx_queued": self.rx_queued, "overload": self.overload,
                    **{f"shed_{k}": v for k, v in self.shed.items()}, "backlog_bytes": self.backlog_bytes}

    def key_stats(self, key: str) -> dict[str, int]:
        """Frames seen / queued / shed / still pending on subscriptions to ``key`` (all sessions)."""
        out = {"seen": 0, "queued": 0, "shed": 0, "pending": 0}
        with self._fan_lock, self._rx_lock:
            for (_, k), e in self._fanouts.items():
                if k == key:
                    out["seen"] += e.seen
                    out["queued"] += e.queued
                    out["shed"] += e.shed
                    out["pending"] += e.pending
        return out

    def _unlisten(self, li: Listener) -> None:
        e = li.entry
        with self._fan_lock:
            hs = list(e.handlers)
            if li.handler not in hs:
                return
            hs.remove(li.handler)
            e.handlers = tuple(hs)
            if hs or e.sub is None:
                return
            if self._fanouts.get(e.fk) is e:
                del self._fanouts[e.fk]
            sub, e.sub = e.sub, None
            self.zenoh_subscribers -= 1
        try:
            sub.undeclare()
        except Exception:   # the session may already be closed
            pass

    def fetch(self, session, key: str, handler: Callable, timeout: float = 5.0) -> None:
        """``get(key)`` and call ``handler(payload, t_arrival)`` per OK reply, on the scheduler thread.

        Agents asking for the same key while a ``get`` is in flight share it (replies that
        already arrived are handed to a late asker at once)."""
        import zenoh

        fk = (id(session), key)
        with self._fan_lock:
            q = self._fetches.get(fk)
            issue = q is None
            if issue:
                q = self._fetches[fk] = _Fetch()
            q.waiters.append(handler)
            early = list(q.replies)
        for raw, t in early:
            self.post(handler, raw, t)
        if not issue:
            return
        post, mono, lock = self.post, time.monotonic, self._fan_lock

        def deliver(raw: bytes, t: float) -> None:
            with lock:
                q.replies.append((raw, t))
                ws = tuple(q.waiters)
            for h in ws:
                try:
                    h(raw, t)
                except Exception:
                    self._failed(h)

        def on_reply(reply):
            ok = reply.ok
            if ok is not None:
                post(deliver, ok.payload.to_bytes(), mono())

        def finished() -> None:
            with lock:
                if self._fetches.get(fk) is q:
                    del self._fetches[fk]

        try:
            session.get(key, zenoh.handlers.Callback(on_reply, drop=lambda: post(finished), indirect=False),
                        timeout=timeout)
        except Exception:
            finished()
            raise

    # ------------------------------------------------------------------ shared-session liveliness
    def watch_alive(self, agent, fleet: str, n: str) -> None:
        """Deliver the liveliness of agent ``n`` of ``fleet`` to ``agent._on_alive`` (shared sessions).

        The first call per fleet declares one ``alive/*`` liveliness subscriber (with history) on
        the shared session; tokens are fanned out to the worker's agents that watch them, on the
        scheduler thread. A token already seen present is delivered at once, as history would."""
        with self._fan_lock:
            if fleet not in self._alive_subs:
                import zenoh

                from tclbase import keyexpr

                def on_alive(sample):
                    nid = keyexpr.agent_of(str(sample.key_expr), fleet, "alive")
                    if nid is not None:
                        self.post(self._alive_event, (fleet, nid), sample.kind == zenoh.SampleKind.PUT)
                self._alive_subs[fleet] = self.session().liveliness().declare_subscriber(
                    keyexpr.alive_all(fleet), zenoh.handlers.Callback(on_alive, indirect=False), history=True)
        self.post(self._watch, agent, (fleet, n))

    def unwatch_alive(self, agent, fleet: str, n: str) -> None:
        self.post(lambda: self._alive_watch.get((fleet, n), set()).discard(agent))

    def _watch(self, agent, key: tuple[str, str]) -> None:
        self._alive_watch.setdefault(key, set()).add(agent)
        if self._alive_state.get(key):
            agent._on_alive(key[1], True)

    def _alive_event(self, key: tuple[str, str], present: bool) -> None:
        self._alive_state[key] = present
        for a in list(self._alive_watch.get(key, ())):
            a._on_alive(key[1], present)

    def _drop_subscriptions(self) -> None:
        """Forget every subscription without undeclaring it: the sessions closing undeclare them."""
        self._alive_subs.clear()
        with self._fan_lock:
            for e in self._fanouts.values():
                e.sub = None
            self._fanouts.clear()
            self._fetches.clear()
            self.zenoh_subscribers = 0
