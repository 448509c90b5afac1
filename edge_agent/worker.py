"""A worker process hosts one or many agents: Zenoh sessions and one scheduler thread.

Threads. Zenoh callbacks (``zenoh.handlers.Callback(cb, indirect=False)``) run on Zenoh's own
receive threads holding the GIL, so they only append ``(function, args)`` to a deque and, if the
scheduler sleeps, set an event — they never block, never decode, never touch agent state. The
scheduler thread does everything else: validation, fault injection, consensus, law ticks,
telemetry. Agent state therefore has a single writer and needs no locks.

Time. Timers and delayed deliveries sit in one heap keyed on ``time.monotonic()``.

Sessions. ``session_mode = "shared"``: all agents of the worker use one session (deliveries
between them stay inside the process); ``"per_agent"``: each agent opens its own session, so each
is a separate Zenoh node. Session opens are paced and retried (a burst of opens against one
router fails some of them: Zenoh accepts ``transport/unicast/accept_pending`` handshakes at a time,
100 by default, and a router refuses sessions beyond ``max_sessions``; ``benchmarks/bench_zenoh_limits.py``).

Subscriptions. Agents never declare Zenoh subscribers themselves: :meth:`Worker.subscribe`
declares **one subscriber per (session, key expression)** and fans each sample out to every hosted
agent listening to that key, decoding the frame once. With a session per agent this is exactly one
subscriber per listener; on a shared session it turns the 1,000 ``cmd/state`` and ``ctl``
subscribers of 1,000 agents into one each, and the four gossip subscribers to a neighbour held by
its four neighbours in the same worker into one — a router propagates, and a session matches,
every declared subscriber, and each delivery is a Zenoh-to-Python callback. Likewise
:meth:`Worker.fetch` runs one ``get`` for all agents asking the same question at once.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

from tclbase.zsession import open_session

from .host import COALESCE_S
from .wire import Drop

log = logging.getLogger("edge_agent.worker")

SESSION_MODES = ("shared", "per_agent")
TRANSPORTS = ("agent", "host")   # per-agent keys, or per-host keys on a shared session (edge_agent.hostlink)
FRAME_OVERHEAD = 200          # bytes charged per queued frame besides its payload (tuples, float)
SHED_REASONS = ("backlog", "key_backlog", "bytes")


class Listener:
    """One hosted agent's interest in a key expression (:meth:`Worker.subscribe`); ``undeclare()`` ends it."""

    __slots__ = ("worker", "entry", "handler")

    def __init__(self, worker: Worker, entry: _Fanout, handler: Callable) -> None:
        self.worker, self.entry, self.handler = worker, entry, handler

    def undeclare(self) -> None:
        self.worker._unlisten(self)


class _Fanout:
    """The Zenoh subscriber of one (session, key) and the handlers of the agents listening to it.

    ``handlers`` is a tuple replaced whole (copy on write), so the scheduler thread iterates it
    without a lock while agents are added from another thread."""

    __slots__ = ("fk", "decode", "handlers", "sub", "worker", "pending", "pending_bytes", "max_items", "max_bytes",
                 "seen", "queued", "shed")

    def __init__(self, worker: Worker, fk: tuple[int, str], decode: Callable | None, max_items: int = 256,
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


class Worker:
    """Scheduler and sessions for a set of agents in this process.

    Parameters
    ----------
    config_factory : callable
        Returns a fresh ``zenoh.Config`` (see :func:`tclbase.zsession.zenoh_config`).
    session_mode : ``"shared"`` or ``"per_agent"``
    open_pace_s : float
        Pause between two session opens.
    transport : ``"agent"`` or ``"host"``
        How the hosted agents gossip and learn their neighbours' membership: each on its own keys
        (``"agent"``, PROTOCOL.md §1), or per host on the shared session (``"host"``,
        :mod:`edge_agent.hostlink`: a few declarations per worker instead of thousands).
    host_name : str, optional
        This worker's name in the host transport (unique in the fleet); default from the PID.
    host_grant : bytes, optional
        Its grant (:mod:`edge_agent.grants`): the agent ids it may speak for, sent with its roster.
    grant_keyring : dict, optional
        ``{kid: FleetKey}`` verifying the other hosts' grants (the fleet's public key): with it, a
        host's batches and roster count only for the ids its grant names.
    """

    def __init__(self, config_factory: Callable[[], Any], session_mode: str = "shared",
                 open_pace_s: float = 0.01, open_deadline_s: float = 0.0, transport: str = "agent",
                 host_name: str | None = None, host_grant: bytes | None = None,
                 grant_keyring: dict | None = None) -> None:
        if session_mode not in SESSION_MODES:
            raise ValueError(f"session_mode must be one of {SESSION_MODES}")
        if transport not in TRANSPORTS:
            raise ValueError(f"transport must be one of {TRANSPORTS}")
        if transport == "host" and session_mode != "shared":
            raise ValueError("the host transport needs session_mode 'shared' (one session for the host's agents)")
        import os
        import secrets

        from tclbase.keyexpr import check_name
        self.transport = transport
        self.host_grant, self.grant_keyring = host_grant, grant_keyring
        self.host_name = check_name(host_name or f"h{os.getpid()}-{secrets.token_hex(3)}", "host name")
        self._links: dict[tuple[int, str], Any] = {}
        self.config_factory = config_factory
        self.session_mode = session_mode
        self.open_pace_s = open_pace_s
        self.open_deadline_s = open_deadline_s
        self.agents: dict[str, Any] = {}
        self._sessions: list[Any] = []
        self._shared = None
        self._dq: deque = deque()
        self._heap: list = []
        self._tie = itertools.count()
        self._wake = threading.Event()
        self._sleeping = False
        self._running = False
        self._thread: threading.Thread | None = None
        self.epoch = time.time()   # default fleet-clock zero of the agents hosted here
        self.errors = 0
        self.loop_runs = 0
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
        self._seq_stores: dict[str, Any] = {}
        self._alive_subs: dict[str, Any] = {}                 # fleet -> its alive/* subscriber
        self._alive_watch: dict[tuple[str, str], set] = {}    # (fleet, neighbour) -> hosted agents watching
        self._alive_state: dict[tuple[str, str], bool] = {}   # (fleet, neighbour) -> last liveliness seen
        self._fan_lock = threading.Lock()   # guards the shared-subscription tables below
        self._fanouts: dict[tuple[int, str], _Fanout] = {}
        self._fetches: dict[tuple[int, str], _Fetch] = {}
        self._auth_caches: dict[tuple, Any] = {}
        self.zenoh_subscribers = 0   # declared through subscribe() and still live
        self._law_pending: list[tuple[Any, list[float]]] = []
        self._law_cache: dict = {}
        self.law_calls = 0

    # ------------------------------------------------------------------ sessions and agents
    def session(self):
        """The session for the next agent (opening one if needed)."""
        if self.session_mode == "shared":
            if self._shared is None:
                self._shared = open_session(self.config_factory, deadline_s=self.open_deadline_s)
                self._sessions.append(self._shared)
            return self._shared
        if self._sessions and self.open_pace_s:
            time.sleep(self.open_pace_s)
        s = open_session(self.config_factory, deadline_s=self.open_deadline_s)
        self._sessions.append(s)
        return s

    def add_agent(self, cfg, make_law: Callable | None = None, consensus: Any = None) -> Any:
        """Create, declare and schedule an agent (``cfg``: :class:`edge_agent.config.AgentConfig`).

        ``make_law`` and ``consensus`` go to :class:`edge_agent.agent.Agent`: a law run elsewhere
        (a board, ``tclfleet.firmware.bridge``) or a consensus of the caller's choosing; by default
        the agent builds both from ``cfg``."""
        from .agent import Agent

        if cfg.id in self.agents:
            raise ValueError(f"agent {cfg.id!r} already runs in this worker")
        a = Agent(cfg, self, self.session(), make_law=make_law, consensus=consensus)
        self.agents[cfg.id] = a
        a.start()
        return a

    def remove_agent(self, agent_id: str) -> None:
        """Stop an agent gracefully (its liveliness token is withdrawn)."""
        a = self.agents.pop(agent_id)
        done = threading.Event()
        self.post(lambda: (a.close(), done.set()))
        if self._running and threading.current_thread() is not self._thread:
            done.wait(5.0)
        else:
            a.close()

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

    def seq_store(self, state_dir: str, fleet: str):
        """The :class:`edge_agent.verifier.SeqStore` of ``fleet`` in ``state_dir``, shared by this
        worker's agents (one file and one write per new sequence number for all of them)."""
        from pathlib import Path

        from .verifier import SeqStore

        path = str(Path(state_dir) / f"{fleet}.lastseq.json")
        with self._fan_lock:
            st = self._seq_stores.get(path)
            if st is None:
                st = self._seq_stores[path] = SeqStore(path)
            return st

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

    def auth_cache(self, profile: tuple):
        """The :class:`edge_agent.verifier.AuthCache` shared by this worker's verifiers of ``profile``."""
        from .verifier import AuthCache

        with self._fan_lock:
            c = self._auth_caches.get(profile)
            if c is None:
                c = self._auth_caches[profile] = AuthCache(profile)
            return c

    # ------------------------------------------------------------------ host transport
    def host_link(self, session, fleet: str, best_effort: bool = False):
        """The :class:`edge_agent.hostlink.HostLink` of ``fleet`` on ``session`` (made on first use)."""
        from .hostlink import HostLink

        with self._fan_lock:
            link = self._links.get((id(session), fleet))
        if link is None:
            link = HostLink(self, session, fleet, self.host_name, best_effort=best_effort,
                            grant=self.host_grant, keyring=self.grant_keyring)
            with self._fan_lock:
                self._links[(id(session), fleet)] = link
        return link

    def host_stats(self) -> dict[str, dict[str, int]]:
        """The host transport's counters, per fleet."""
        with self._fan_lock:
            return {f: link.stats() for (_, f), link in self._links.items()}

    # ------------------------------------------------------------------ shared-session liveliness
    def watch_alive(self, agent, fleet: str, n: str) -> None:
        """Deliver the liveliness of agent ``n`` of ``fleet`` to ``agent._on_alive`` (shared sessions).

        The first call per fleet declares one ``alive/*`` liveliness subscriber (with history) on
        the shared session; tokens are fanned out to the hosted agents that watch them, on the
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

    # ------------------------------------------------------------------ scheduling
    def post(self, fn: Callable, *args: Any) -> None:
        """Run ``fn(*args)`` on the scheduler thread as soon as possible (any thread; never blocks)."""
        self._dq.append((fn, args))
        if self._sleeping:
            self._wake.set()

    def call_at(self, due: float, fn: Callable, *args: Any) -> None:
        """Run ``fn(*args)`` at monotonic time ``due`` (scheduler thread only)."""
        heapq.heappush(self._heap, (due, next(self._tie), fn, args))

    def start(self) -> Worker:
        if self._thread is None:
            self._running = True
            self._thread = threading.Thread(target=self._loop, name="edge-agent-scheduler", daemon=True)
            self._thread.start()
        return self

    def _failed(self, fn: Callable) -> None:
        self.errors += 1
        if self.errors <= 20:
            log.exception("handler %r failed", fn)

    def _loop(self) -> None:
        dq, heap, mono = self._dq, self._heap, time.monotonic
        while self._running:
            self.loop_runs += 1
            n = len(dq)
            for _ in range(n):
                fn, args = dq.popleft()
                try:
                    fn(*args)
                except Exception:  # one faulty handler must not stop every agent of the worker
                    self._failed(fn)
            # items due within the next COALESCE_S run in this pass: agents whose control ticks fall
            # due together then share one vectorised law call (their tick times are exact anyway)
            now = mono() + COALESCE_S
            while heap and heap[0][0] <= now:
                _, _, fn, args = heapq.heappop(heap)
                try:
                    fn(*args)
                except Exception:
                    self._failed(fn)
            if self._law_pending:
                self._flush_ticks()
            if dq:
                continue
            # sleep until the next timer: post() and stop() wake us, so no polling (2,000 agent
            # processes waking twice a second for nothing cost a tenth of a core)
            timeout = min(max(heap[0][0] - mono(), 0.0), 60.0) if heap else 60.0
            if timeout <= 0:
                continue
            self._sleeping = True
            if not dq:
                self._wake.wait(timeout)
            self._sleeping = False
            self._wake.clear()

    def enqueue_ticks(self, agent, ts: list[float]) -> None:
        """Control ticks of ``agent`` at fleet times ``ts`` (in order), run at the end of this loop pass."""
        self._law_pending.append((agent, ts))

    def _flush_ticks(self) -> None:
        """Run pending control ticks, one vectorised law call per group of agents due together."""
        from .lawpath import tick_many

        queues = [(a, list(ts)) for a, ts in self._law_pending]
        self._law_pending = []
        step = 0
        while queues:
            groups: dict[tuple, list] = {}
            for a, ts in queues:
                if not a.closed:
                    groups.setdefault(a.tick_group(ts[step]), []).append(a)
            for key, agents in groups.items():
                try:
                    before = [a.law.overrides for a in agents]
                    runners = [a.law for a in agents]
                    tick_many(runners, key[1], key[0], [a.law_frequency() for a in agents], key[2],
                              [a.slot for a in agents], self._law_cache, tuple(map(id, runners)),
                              _law_fns(agents))
                    self.law_calls += 1
                    for a, b in zip(agents, before):
                        a.ticked(key[0], b)
                except Exception:
                    self._failed(tick_many)
            step += 1
            queues = [(a, ts) for a, ts in queues if len(ts) > step]

    def stop(self) -> None:
        """Stop the scheduler, then leave: undeclare every agent and close the sessions.

        The scheduler goes first so nothing runs against entities being undeclared; sessions are
        closed from a few threads at once (closing thousands one by one takes minutes)."""
        self._running = False
        self._wake.set()
        if self._thread is not None:
            self._thread.join(10.0)
            self._thread = None
        agents = list(self.agents.values())
        self.agents.clear()
        for a in agents:
            a.closed = True   # closing the sessions below undeclares their entities at once
        sessions, self._sessions, self._shared = list(self._sessions), [], None
        self._alive_subs.clear()   # undeclared with the shared session
        for link in list(self._links.values()):
            link.flush()
        self._links.clear()           # their entities go with the session
        with self._fan_lock:
            for e in self._fanouts.values():
                e.sub = None            # undeclared with their sessions below
            self._fanouts.clear()
            self._fetches.clear()
            self.zenoh_subscribers = 0

        def close(s):
            try:
                s.close()
            except Exception:
                pass
        if len(sessions) > 1:
            from concurrent.futures import ThreadPoolExecutor
            with ThreadPoolExecutor(max_workers=8) as ex:
                list(ex.map(close, sessions))
        else:
            for s in sessions:
                close(s)

    def __enter__(self) -> Worker:
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()


def _law_fns(agents) -> list | None:
    """The per-agent functions the law calls with each TCL's flexibility (``Agent.law_fn``); the
    agents of one tick group share a mode, so these are all set or all ``None``."""
    fns = [a.law_fn() for a in agents]
    return None if any(f is None for f in fns) else fns
