"""An agent's control ticks: the law of ``edge_agent.law`` run on the fleet clock.

Every ``h = m · dt`` of fleet time (``h / speedup`` wall seconds) the agent's control timer
queues the ticks that fell due with its worker, which runs the ticks of agents due together in
one vectorised law call (``edge_agent.lawpath.tick_many``): eq. (1) thermal model, eq. (11)
switching at the consensus frequency, comfort guard (overrides counted).

A mixin of :class:`edge_agent.agent.Agent`: its methods run on the agent's scheduler thread and
use the agent's state.
"""

from __future__ import annotations

import math
import time

from .runtime import COALESCE_S

MAX_CATCHUP_TICKS = 100   # a stalled scheduler catches up at most this many control ticks, then skips


class ControlLoop:
    """The control timer of one agent and the frequency its law runs at."""

    def _schedule_control(self) -> None:
        wall_due = self.clock.wall_at(self.next_tick * self.cfg.law.h)
        delay = min(max(wall_due - time.time(), 0.0), 3600.0)
        self.worker.call_at(time.monotonic() + delay, self._control_timer)

    def _control_timer(self) -> None:
        if self.closed:
            return
        if not self.held:
            now = time.time()
            self._check_expiry(now)
            h = self.cfg.law.h
            # the worker may run this timer up to COALESCE_S early; the tick times themselves are n·h
            due = math.floor(self.clock.fleet(now + 2 * COALESCE_S) / h)
            done = 0
            ts = []
            while self.next_tick <= due and done < MAX_CATCHUP_TICKS:
                ts.append(self.next_tick * h)
                self.next_tick += 1
                done += 1
            if ts:
                # the worker ticks agents due together in one vectorised call (lawpath.tick_many)
                self.worker.enqueue_ticks(self, ts)
            if self.next_tick <= due:
                self.count("ticks_skipped", due + 1 - self.next_tick)
                self.next_tick = due + 1
        else:
            self.next_tick = math.floor(self.clock.fleet(time.time()) / self.cfg.law.h) + 1
        self._schedule_control()

    def control_step(self, t: float) -> None:
        """One control tick at fleet time ``t``, alone: the law with the current consensus frequency."""
        self.pre_tick(t)   # phase clock and weather (edge_agent.agent_weather)
        before = self.law.overrides
        self.law.tick(self.tick_mode(), t, self.law_frequency(), self.alpha, self.slot, self.law_fn())
        self.ticked(t, before)

    def law_frequency(self) -> float:
        """The consensus frequency the law runs at this tick, kept inside the plausible band
        (each tick it had to be clamped counts in ``f_clamped``) and, with the defences on and a
        signed reference in force, within ``anchor_tol`` of it (``f_anchored``): whatever the
        neighbours gossip, the law never runs further than that from the fleet's reference."""
        f = self.cons.estimate
        lo, hi = self.f_band
        if not lo <= f <= hi:
            self.count("f_clamped")
            f = lo if f < lo else hi
        if self.fref is not None:
            tol = self.cfg.defences.anchor_tol * self.fref
            if abs(f - self.fref) > tol:
                self.count("f_anchored")
                f = self.fref + math.copysign(tol, f - self.fref)
        self.f_law = f
        return f

    def tick_group(self, t: float) -> tuple:
        """Agents whose ticks at ``t`` may share one vectorised law call have equal keys."""
        self.pre_tick(t)   # called once per tick before it runs: phase clock and weather (edge_agent.agent_weather)
        mode = self.tick_mode()
        return (t, mode, self.alpha if mode in ("desync", "regulate") else 0.0, self.law.cfg_key)

    # The mode a tick runs in: the commanded one, unless this agent's clock is too far from the
    # fleet's to lock phases on it ([io] max_clock_offset_s, measured from the coordinator's signed
    # timestamps): then its local thermostat (counted). One place, so that a later input to the
    # tick's mode (weather, say) joins here.
    def tick_mode(self) -> str:
        bound = self.cfg.io.clock_bound_s
        if bound and self.mode in ("desync", "regulate", "sync") and self.clock_offset.beyond(
                bound, self.clock.local(time.time())):
            self.count("clock_unsynced_ticks")
            return "thermostat"
        return self.mode

    def clock_sample(self, issued: float, now: float) -> None:
        """A verified signed frame's ``issued`` (coordinator's clock) against this agent's clock."""
        self.clock_offset.add(issued, self.clock.local(now))

    def ticked(self, t: float, overrides_before: int) -> None:
        self.last_t = t
        self.counters["ticks"] += 1
        if self.law.overrides != overrides_before:
            self.count("guard_overrides", self.law.overrides - overrides_before)

