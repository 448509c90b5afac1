"""The scheduler thread of a worker: every agent it runs lives on this one thread.

Threads. Zenoh callbacks (``zenoh.handlers.Callback(cb, indirect=False)``) run on Zenoh's own
receive threads holding the GIL, so they only append ``(function, args)`` to a deque
(:meth:`Scheduler.post`) and, if the scheduler sleeps, set an event — they never block, never
decode, never touch agent state. The scheduler thread does everything else: validation, fault
injection, consensus, law ticks, telemetry. Agent state therefore has a single writer and needs
no locks.

Time. Timers and delayed deliveries sit in one heap keyed on ``time.monotonic()``
(:meth:`Scheduler.call_at`); timers due within :data:`~edge_agent.runtime.COALESCE_S` of each
other run in one pass, and the control ticks queued in a pass (:meth:`Scheduler.enqueue_ticks`)
run at its end, one vectorised law call per group of agents due together.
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

from .runtime import COALESCE_S

log = logging.getLogger("edge_agent.worker")


class Scheduler:
    """The deque, the timer heap and the thread that runs them (a base of :class:`edge_agent.worker.Worker`)."""

    def __init__(self) -> None:
        self._dq: deque = deque()
        self._heap: list = []
        self._tie = itertools.count()
        self._wake = threading.Event()
        self._sleeping = False
        self._running = False
        self._thread: threading.Thread | None = None
        self.errors = 0
        self._law_pending: list[tuple[Any, list[float]]] = []
        self._law_cache: dict = {}
        self.law_calls = 0

    def post(self, fn: Callable, *args: Any) -> None:
        """Run ``fn(*args)`` on the scheduler thread as soon as possible (any thread; never blocks)."""
        self._dq.append((fn, args))
        if self._sleeping:
            self._wake.set()

    def call_at(self, due: float, fn: Callable, *args: Any) -> None:
        """Run ``fn(*args)`` at monotonic time ``due`` (scheduler thread only)."""
        heapq.heappush(self._heap, (due, next(self._tie), fn, args))

    def start(self) -> Scheduler:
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

    def _stop_thread(self) -> None:
        """Stop the scheduler thread (waits up to 10 s for its pass to end)."""
        self._running = False
        self._wake.set()
        if self._thread is not None:
            self._thread.join(10.0)
            self._thread = None


def _law_fns(agents) -> list | None:
    """The per-agent functions the law calls with each TCL's flexibility (``Agent.law_fn``); the
    agents of one tick group share a mode, so these are all set or all ``None``."""
    fns = [a.law_fn() for a in agents]
    return None if any(f is None for f in fns) else fns
