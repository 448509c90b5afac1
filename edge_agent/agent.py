"""One edge agent: a TCL that gossips with its neighbours over Zenoh and runs the law.

Per agent, on the worker's scheduler thread:

* **gossip timer** (``gossip_period_s``, wall time): one round of ratio consensus with running
  sums (or plain Laplacian averaging, eq. (10)) — absorb what arrived, publish the new sums;
* **control tick** (``h = m · dt`` on the fleet clock, i.e. ``h / speedup`` wall seconds): the
  law of ``edge_agent.law`` via :class:`~edge_agent.lawpath.LawRunner` — eq. (1) thermal model,
  eq. (11) switching at the consensus frequency, comfort guard (overrides counted);
* **telemetry timer** (``telemetry_hz``): publishes s, T, f, P, consensus state and counters.

Receive path: Zenoh callback → deque → validation (``wire``) → fault layer (``faults``) → now
or at its due time → consensus. Every invalid frame is counted under ``drop_<reason>`` and
discarded before it can touch any state.

Commands: the only entry point is :meth:`Agent.handle_command`, which calls
``edge_agent.verifier.CommandVerifier.verify``; only verified commands change α, slot, clock or mode.
Before any command the agent runs in its ``initial_mode`` with α = 0, slot 0; when the last valid
command expires it falls back to its local thermostat (comfort first).
"""

from __future__ import annotations

import itertools
import logging
import math
import time
import zlib
from collections import defaultdict, deque
from collections.abc import Callable
from functools import partial
from typing import Any

import zenoh

from tclbase import keyexpr
from tclbase.schema.coordinator import CommandsTable
from tclbase.schema.types import MAX_SUM

from . import wire
from .config import AgentConfig
from .defences import VIOLATIONS, Screen, next_round
from .faults import INJECT_COUNTERS, FaultInjector, FaultSpec, FaultSpecError
from .gossip import GAP_PERIODS, LaplaceConsensus, RatioConsensus
from .host import COALESCE_S, Host
from .law.regulation import fill_level_grid
from .lawpath import FleetClock, LawRunner

# how long an agent with a command key runs its initial mode without a valid command: the
# coordinator's default command TTL (tclbase.schema.coordinator.CommandsTable.ttl_s)
FIRST_COMMAND_TTL_S = CommandsTable().ttl_s
log = logging.getLogger("edge_agent.agent")

CTL_SEQ_AHEAD_S = 30.0    # a ctl seq (Unix ns at the sender) may lead this agent's wall clock by this much
MAX_CATCHUP_TICKS = 100   # a stalled scheduler catches up at most this many control ticks, then skips
LAG_WINDOW = 256   # gossip frames the telemetry's lag percentiles are taken over

# Regulation totals gossiped with the frequency (running sums, same denominator): an indicator
# that is 1 at slot 0 only (its mean is 1/N), Σ P, Σ P d, and on a grid of duty levels λ_g the
# water-filling sums Σ P min(λ_g, up_i) and Σ P min(λ_g, down_i) (edge_agent.law.regulation)
REG_GRID = (0.002, 0.005, 0.01, 0.015, 0.02, 0.03, 0.04, 0.05, 0.07, 0.1)
N_TOTALS = 3 + 2 * len(REG_GRID)


class Agent:
    """An addressable node of the fleet (keys in :mod:`tclbase.keyexpr`, schemas in :mod:`edge_agent.wire`).

    Create agents through :meth:`edge_agent.worker.Worker.add_agent`; read-only attributes
    (:attr:`estimate`, :attr:`counters`, ...) may be read from any thread.

    Parameters
    ----------
    cfg : AgentConfig
    worker : Host
        What hosts the agent (:mod:`edge_agent.host`): its scheduler, subscriptions, caches.
    session
        The Zenoh session the agent declares its publishers, token and subscriptions on.
    make_law : callable, optional
        ``make_law(count)`` returns the law the agent ticks, given the agent's :meth:`count` (for
        counters of its own). It has :class:`~edge_agent.lawpath.LawRunner`'s ``tick`` and state
        properties and a ``cfg_key`` (agents with equal keys are ticked in one vectorised call).
        Default: :func:`make_law_runner` — the law in this process. A host whose law runs
        elsewhere passes its own (``tclfleet.firmware.bridge``: the law on a board).
    consensus : optional
        The consensus object (``receive``, ``step``, ``estimate``, ``restart``, ``forget``, ``y``,
        ``z``, ``round``; see :mod:`edge_agent.gossip`). Default: :func:`make_consensus`, the one
        ``cfg.algorithm`` names. Its frames go out in the gossip mode of ``cfg.algorithm``.
    """

    def __init__(self, cfg: AgentConfig, worker: Host, session, make_law: Callable[..., Any] | None = None,
                 consensus: Any = None) -> None:
        self.cfg = cfg
        self.id, self.fleet = cfg.id, cfg.fleet
        self.worker = worker
        self.session = session
        self.owns_session = worker.session_mode == "per_agent"
        self.neighbours: list[str] = list(cfg.neighbours)
        self.live: set[str] = set()
        self.gone: set[str] = set()    # neighbours whose liveliness token was seen to vanish
        self.counters: defaultdict[str, int] = defaultdict(int)
        self.cons = consensus if consensus is not None else make_consensus(cfg)
        # the regulation totals ride the gossip when configured and the consensus can carry them
        # (running sums: ratio consensus); decided once, here
        self.gossips_totals = bool(cfg.totals and hasattr(self.cons, "inject"))
        self.gossip_mode = wire.GOSSIP_RATIO if cfg.algorithm == "ratio" else wire.GOSSIP_LAPLACE
        # the plausible frequency band ([consensus] f_band × own f): gossip outside it is dropped
        # ("implausible"), and the law never runs at a consensus frequency outside it (f_clamped)
        self.f_band = (cfg.f_band[0] * cfg.f, cfg.f_band[1] * cfg.f)
        if cfg.algorithm == "ratio":
            self.cons.band = self.f_band
        # [consensus.defences] (edge_agent.defences): bounds on what one neighbour adds, rounds
        # stamped by the wall clock, quarantine of repeat offenders, the signed anchors
        self.screen: Screen | None = None
        if cfg.defences.enabled and isinstance(self.cons, RatioConsensus):
            self.screen = Screen(cfg.defences, cfg.gossip_period_s)
            self.cons.screen = self.screen
        self.fref: float | None = None        # the coordinator's signed reference frequency (anchor)
        self.f_law = float(cfg.f)             # the frequency of the last control tick (telemetry fl)
        self.n_signed: int | None = None      # the fleet size of the command in force
        self.silent: set[str] = set()         # live neighbours out of the round for silence
        self.hostile = None                   # the Byzantine nemesis' forger (edge_agent.byzantine), harness only
        self.law = make_law(self.count) if make_law is not None else make_law_runner(cfg)
        now = time.time()
        # without a configured epoch the agents of one worker share the worker's start time as fleet
        # clock zero (until a command sets the fleet's epoch), so their ticks coincide and batch
        self.clock = FleetClock(cfg.epoch if cfg.epoch is not None else getattr(worker, "epoch", now), cfg.speedup)
        self.mode, self.alpha, self.slot = cfg.initial_mode, 0.0, 0
        self.cmd_expires: float | None = None
        if cfg.command_key_file or cfg.command_key is not None:
            # commanded by a coordinator: the initial mode holds as long as one command would
            # (the coordinator's default TTL), then the local thermostat until a valid command
            # comes — an agent whose commands are all rejected (a torn state file, a wrong key)
            # is not left in its initial mode for good
            self.cmd_expires = now + FIRST_COMMAND_TTL_S
        self.cmd_seq = -1
        self._verifier = None
        self._sig_verifier = None
        self._next_kid: str | None = None   # the kid of [command] next_key_file (a rotation provisioned ahead)
        self._ctl_verifier = None
        self.reg: dict | None = None     # the regulation signal in force: r, cap, base, seq, expires
        self._dd_fn = self._regulation_offset
        self.faults = FaultInjector(self.id, FaultSpec(), now)
        self._ctl_seq = -1
        self.install_faults(cfg.faults)
        self.held = False
        self.closed = False
        self.lags: deque[float] = deque(maxlen=8192)
        self.next_tick = 0
        self.last_t = float("nan")
        self._subs: dict[str, list[Any]] = {}
        self._other: list[Any] = []
        self._token = None
        self._link = None   # the host transport's link (edge_agent.hostlink), if the worker uses it

    # ------------------------------------------------------------------ helpers
    def count(self, key: str, n: int = 1) -> None:
        self.counters[key] += n

    @property
    def estimate(self) -> float:
        """Current consensus frequency (Hz): ``y/z`` (ratio) or ``f`` (Laplace)."""
        return self.cons.estimate

    @property
    def degree(self) -> int:
        return len(self.live)

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        """Declare the agent's key expressions, token and timers (called once by the worker)."""
        s, f, me, w = self.session, self.fleet, self.id, self.worker
        best_effort = self.cfg.gossip_reliability == "best_effort"  # over UDP a lost frame is lost (ratio consensus copes)
        if self._link is None and getattr(w, "transport", "agent") == "host":
            # the host transport (edge_agent.hostlink): gossip, membership and ctl per worker
            self._link = w.host_link(s, f, best_effort)
        if self._link is not None:
            self._pub_gossip = self._link.gossip_out(me)
            self._link.join(me, self._rx_ctl)
        elif best_effort:
            # only a declared publisher carries a reliability (Session.put has none)
            self._pub_gossip = s.declare_publisher(keyexpr.gossip(f, me), reliability=zenoh.Reliability.BEST_EFFORT)
        else:
            self._pub_gossip = KeyPut(s, keyexpr.gossip(f, me))
        self._pub_tm = KeyPut(s, keyexpr.telemetry(f, me))
        for n in self.neighbours:
            self._subscribe_neighbour(n)
        # through the worker: agents of a shared session listening to one key share one subscriber
        for key in ((keyexpr.fleet_ctl(f),) if self._link is not None else (keyexpr.agent_ctl(f, me), keyexpr.fleet_ctl(f))):
            self._other.append(w.subscribe(s, key, self._rx_ctl))
        self._other.append(w.subscribe(s, keyexpr.cmd_state(f), self._rx_cmd))
        self._other.append(w.subscribe(s, keyexpr.cmd_signal(f), self._rx_signal))
        self._token = s.liveliness().declare_token(keyexpr.alive(f, me))
        self._send_hello()
        # the command in force, from the coordinator's queryable (agents joining together share the get)
        w.fetch(s, keyexpr.cmd_current(f), self._rx_cmd, timeout=5.0)
        self.worker.post(self._schedule_timers)

    def _subscribe_neighbour(self, n: str) -> None:
        s, f, w = self.session, self.fleet, self.worker
        if self._link is not None:   # frames and presence of n through the host transport
            self._subs[n] = [self._link.listen(self, n, partial(self._rx_gossip, n))]
            return
        # decoded once per frame for every hosted agent listening to n; shed while overloaded
        self._subs[n] = [w.subscribe(s, keyexpr.gossip(f, n), partial(self._rx_gossip, n),
                                     decode=wire.decode_gossip, shed=True)]
        if w.session_mode == "shared":
            # one fleet-wide liveliness subscriber per shared session (Worker.watch_alive): a router
            # answers each history=True subscriber by matching every token, and 40,000 of them
            # (10,000 agents × 4 neighbours) took it minutes at start-up
            w.watch_alive(self, f, n)
            return

        post = w.post

        def on_alive(sample, n=n):
            post(self._on_alive, n, sample.kind == zenoh.SampleKind.PUT)
        self._subs[n].append(
            s.liveliness().declare_subscriber(keyexpr.alive(f, n), zenoh.handlers.Callback(on_alive, indirect=False),
                                              history=True))

    def _unsubscribe_neighbour(self, n: str) -> None:
        if self.worker.session_mode == "shared" and self._link is None:
            self.worker.unwatch_alive(self, self.fleet, n)
        for sub in self._subs.pop(n, []):
            try:
                sub.undeclare()
            except Exception:
                pass

    def _schedule_timers(self) -> None:
        mono = time.monotonic()
        # spread the rounds of co-hosted agents over the period (seeded per agent)
        phase = (zlib.crc32(f"{self.cfg.seed}:{self.id}".encode()) % 1000) / 1000.0
        self.worker.call_at(mono + phase * self.cfg.gossip_period_s, self._gossip_timer)
        h = self.cfg.law.h
        self.next_tick = math.floor(self.clock.fleet(time.time()) / h) + 1
        self._schedule_control()
        self.worker.call_at(mono + phase / self.cfg.telemetry_hz, self._telemetry_timer)
        if self.cfg.hello_period_s > 0:
            self.worker.call_at(mono + (1.0 + phase) * self.cfg.hello_period_s, self._hello_timer)

    def _send_hello(self) -> None:
        try:
            self.session.put(keyexpr.hello(self.fleet, self.id),
                             wire.encode_hello(self.id, time.time(), self.cfg.f, self.cfg.d, self.cfg.P,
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

    def close(self, close_session: bool = True) -> None:
        """Withdraw the token and undeclare everything (graceful leave; SIGKILL skips this)."""
        if self.closed:
            return
        self.closed = True
        if self.owns_session and not close_session:
            return   # the worker closes the session, which undeclares everything at once
        if self._link is not None:
            self._link.leave(self.id)
        for n in list(self._subs):
            self._unsubscribe_neighbour(n)
        for obj in (*self._other, getattr(self, "_pub_gossip", None), getattr(self, "_pub_tm", None), self._token):
            if obj is None:
                continue
            try:
                obj.undeclare()
            except Exception:
                pass
        if self.owns_session:
            try:
                self.session.close()
            except Exception:
                pass

    def hold(self, on: bool = True) -> None:
        """Stop (``on``) or resume gossip rounds and control ticks; receiving continues (tests)."""
        self.held = on

    # ------------------------------------------------------------------ membership
    def _on_alive(self, n: str, present: bool) -> None:
        if self.closed or n not in self._subs:
            return
        if not present:
            self.gone.add(n)
            self.silent.discard(n)
        elif self.screen is not None and self.screen.quarantined(n, time.time()):
            return      # a quarantined neighbour stays out until its time is up, token or not
        was = n in self.live
        if present == was:
            return
        if present:
            self.live.add(n)
            self.gone.discard(n)
            self.count("nbr_joined")
        else:
            self.live.discard(n)
            self.gone.add(n)
            self.count("nbr_left")
        self._new_round("membership")

    def _new_round(self, why: str) -> None:
        """Restart consensus in a fresh round: the live set (hence the out-degree) changed. With
        the defences on, rounds are wall-clock stamps (``edge_agent.defences.next_round``)."""
        self.cons.restart(next_round(self.cons.round) if self.screen is not None else self.cons.round + 1)
        self.count("round_restart")

    def _quarantine(self, n: str, reason: str) -> None:
        """``n`` broke the bounds too often: out of the in-neighbour set, and a new round (which
        discards whatever it injected, fleet-wide as the round floods)."""
        self.count("nbr_quarantined")
        log.warning("%s: neighbour %s quarantined for %.0f s (%s)", self.id, n, self.cfg.defences.quarantine_s, reason)
        if n in self.live:
            self.live.discard(n)
            self.count("nbr_left")
        self.cons.forget(n)
        self._new_round("quarantine")

    def set_neighbours(self, nbrs: list[str]) -> None:
        """Replace the neighbour list at run time (scheduler thread)."""
        nbrs = [n for n in nbrs if n != self.id]
        old = set(self.neighbours)
        for n in old - set(nbrs):
            self._unsubscribe_neighbour(n)
            self.live.discard(n)
            self.cons.forget(n)
        for n in nbrs:
            if n not in old:
                self._subscribe_neighbour(n)
        self.neighbours = list(nbrs)
        self.count("nbr_list_changes")
        self._new_round("neighbours")

    # ------------------------------------------------------------------ gossip
    def _drop(self, reason: str) -> None:
        self.count("rx_dropped")
        self.count("drop_" + reason)

    def _rx_gossip(self, n: str, msg, t_arr: float) -> None:
        """A gossip frame from neighbour ``n``: decoded by the worker, or the wire.Drop it raised."""
        self.counters["rx_gossip"] += 1
        if isinstance(msg, wire.Drop):
            self._drop(msg.reason)
            return
        src, r, q, m, y, z, ts, w = msg
        if src != n:
            self._drop("src_mismatch")
            return
        if m != self.gossip_mode:
            self._drop("algorithm_mismatch")
            return
        delays = self.faults.decide(n, t_arr)
        for d in delays:
            if d <= 0.0:
                self._deliver(n, r, q, y, z, ts, w)
            else:
                self.worker.call_at(t_arr + d, self._deliver, n, r, q, y, z, ts, w)

    def _deliver(self, n: str, r: int, q: int, y: float, z: float, ts: float, w=None) -> None:
        if self.closed:
            return
        sc = self.screen
        now = time.time()
        if sc is not None and sc.quarantined(n, now):
            self._drop("quarantined")
            return
        if n in self.silent and r >= self.cons.round:
            self.silent.discard(n)          # it speaks again: back in the round (a new one)
            self.count("nbr_spoke")
        if n not in self.live:
            if n not in self._subs or n in self.gone or r < self.cons.round:
                # delayed frames of a neighbour whose token vanished must not bring it back
                self._drop("not_live")
                return
            # A current frame from a configured neighbour proves it is alive even if its liveliness
            # PUT has not reached us (seen: a history=True subscriber can miss a token declared
            # at the same time). Its departure is still detected by the token's DELETE.
            self.count("live_by_gossip")
            self._on_alive(n, True)
        if self.gossip_mode == wire.GOSSIP_RATIO:
            reason = self.cons.receive(n, r, q, y, z, w, now) if sc is not None else self.cons.receive(n, r, q, y, z, w)
        elif not (self.f_band[0] <= y <= self.f_band[1]):
            reason = "implausible"      # a value-gossip frame carries the sender's frequency itself
        else:
            reason = self.cons.receive(n, r, q, y, z)
        if self.cons.restarted:
            self.count("round_adopted")
        if reason is not None:
            self._drop(reason)
            if sc is not None and reason in VIOLATIONS and sc.violation(n, now):
                self._quarantine(n, reason)
            return
        self.counters["gossip_accepted"] += 1
        self.lags.append(time.time() - ts)

    def _gossip_timer(self) -> None:
        if self.closed:
            return
        self.worker.call_at(time.monotonic() + self.cfg.gossip_period_s, self._gossip_timer)
        if self.held:
            return
        if self.screen is not None:
            self._ticks_gossip = getattr(self, "_ticks_gossip", 0) + 1
            if self._ticks_gossip % 4 == 0:
                self._check_disturbed(time.time())
            if self.cfg.defences.silence_s > 0:
                self._check_silence(time.time())
        if not self.live:
            return
        seq, y, z = self.cons.step(len(self.live))
        w = getattr(self.cons, "sw", None) or None
        r = self.cons.round
        if self.hostile is not None:
            forged = self.hostile.forge(self.cfg.f, r, seq, y, z, w)
            self.count("byz_frames")
            self._hostile_extras(r, seq, y, z, w)
            if forged is None:
                return
            r, seq, y, z, w = forged
        try:
            self._pub_gossip.put(wire.encode_gossip(self.id, r, seq, self.gossip_mode, y, z,
                                                    time.time(), w))
            self.counters["tx_gossip"] += 1
        except Exception:
            self.count("tx_error")

    def _hostile_extras(self, r: int, seq: int, y: float, z: float, w) -> None:
        """The Byzantine nemesis' replay and impersonation (edge_agent.byzantine), harness only."""
        h = self.hostile
        rp = h.replay_due()
        if rp is not None:
            try:
                self.session.put(keyexpr.cmd_state(self.fleet) if rp[0] == "cmd" else keyexpr.cmd_signal(self.fleet), rp[1])
                self.count("byz_replayed")
            except Exception:
                self.count("tx_error")
        if h.attack != "impersonate":
            return
        link = self._link
        if link is None:
            self.count("byz_impersonate_no_host")   # the agent transport: another's key is the ACL's to refuse
            return
        if h.victims is None:
            h.victims = [n for n in self.neighbours if n not in link.members]
            link.claim(h.victims)           # its host's roster lists them: present, also once dead
        victims = h.victims
        r2, q2, y2, z2, w2 = h.impersonated(self.cfg.f, r, seq, y, z, w)
        for v in victims:
            link.gossip_put(v, wire.encode_gossip(v, r2, q2, self.gossip_mode, y2, z2, time.time(), w2))
            self.count("byz_impersonated")

    def _check_disturbed(self, now: float) -> None:
        """A live neighbour not heard for ``GAP_PERIODS`` gossip periods (a partition, a burst of
        loss, a router restart) means the round is not converging as a whole: the drift bound,
        which judges a converged neighbourhood, waits until the round has settled again (a side
        of a partition is not a drift: without this, honest neighbours were quarantined)."""
        lim = GAP_PERIODS * self.cfg.gossip_period_s
        cons = self.cons
        heard = getattr(cons, "heard", None)
        if heard is None:
            return          # value gossip (Laplace, W-MSR): no drift bound to hold back
        for n in self.live:
            h = heard.get(n)
            if h is None or now - h[0] > lim:
                cons.undisturbed_at = max(cons.undisturbed_at, now)
                return

    def _check_silence(self, now: float) -> None:
        """A live neighbour that sent nothing of the round for ``silence_s`` holds mass it never
        returns (a sink): it leaves the round until its next frame (``nbr_silent``)."""
        lim = self.cfg.defences.silence_s
        since = self.cons.undisturbed_at
        out = [n for n in self.live if now - max(self.cons.heard.get(n, (since, 0))[0], since) > lim]
        if not out:
            return
        for n in out:
            self.live.discard(n)
            self.silent.add(n)
            self.cons.forget(n)
            self.count("nbr_silent")
        self._new_round("silence")

    # ------------------------------------------------------------------ control ticks (the law)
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
        before = self.law.overrides
        self.law.tick(self.mode, t, self.law_frequency(), self.alpha, self.slot, self.law_fn())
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

    # ------------------------------------------------------------------ regulation
    def law_fn(self):
        """What the law calls each tick with this TCL's flexibility: the duty offset in
        ``regulate``; in ``desync`` (with ``[consensus] totals``) the totals only, so they are
        converged before the first signal frame; nothing otherwise."""
        if self.mode == "regulate":
            return self._dd_fn
        if self.mode == "desync" and self.gossips_totals:
            return self._totals_only
        return None

    def _fleet_totals(self, up: float, down: float) -> list[float]:
        """This TCL's terms of the gossiped sums (slot-0 indicator, P, P d, the duty grids) —
        joined to the running-sum consensus when it carries totals."""
        P = self.cfg.P
        iota = 1.0 if (self.cmd_seq >= 0 and self.slot == 0) else 0.0
        vals = [iota, P, P * self.cfg.d] + [P * min(g, up) for g in REG_GRID] + [P * min(g, down) for g in REG_GRID]
        if self.gossips_totals:
            self.cons.inject(vals)
        return vals

    def _totals_only(self, up: float, down: float) -> float:
        self._fleet_totals(up, down)
        return 0.0

    def _regulation_offset(self, up: float, down: float) -> float:
        """This TCL's duty offset for the tick, from its flexibility and the fleet totals.

        Called by the law in ``regulate`` mode with this TCL's flexibility (duty it can add /
        shed and hold within comfort, :func:`edge_agent.law.regulation_state`). Its totals join
        the gossiped running sums; the fleet's come back as consensus estimates. No signal in
        force (none yet, or expired): Δd = 0, plain desynchronisation."""
        vals = self._fleet_totals(up, down)
        reg = self.reg
        if reg is None:
            self.count("reg_no_signal")
            return 0.0
        if time.time() > reg["expires"]:
            self.reg = None
            self.count("sig_expired")
            return 0.0
        est = self.cons.extra_estimate if self.gossips_totals else vals
        req = reg["r"] * reg["cap"]
        own = up if req >= 0 else down
        guarded = self.screen is not None and bool(self.n_signed)
        if guarded:
            # the signed live n is the fleet size: the gossiped slot-0 indicator, which one
            # neighbour can poison (N -> 1: an N-fold share), only has to agree with it
            n = float(self.n_signed)
            if getattr(self, "_indicator_exact", False) and not (est[0] > 1e-9 and abs(1.0 / (est[0] * n) - 1.0) <= self.cfg.defences.totals_tol):
                self.count("reg_n_mismatch")
        elif est[0] > 1e-9:
            n = 1.0 / est[0]
        elif est[2] > 0:
            n = reg["base"] / est[2]        # no slot-0 indicator heard yet: N from the baseline
            self.count("reg_n_from_baseline")
        else:
            return 0.0
        self.count("reg_ticks")
        if req == 0:
            return 0.0
        g = len(REG_GRID)
        scale = n
        if guarded:
            # allocation safety. The gossiped totals share one denominator, so mass pumped into it
            # (a stubborn neighbour inside the per-frame bound, or the shares of agents that just
            # died) dilutes every estimate alike: their shape, each sum over Σ P d, holds, and the
            # scale comes from the signed base. The shape must agree with the signed frame (mean
            # duty Σ P d / Σ P against base / rated) and be physical, else the share that needs
            # no gossip; and never more than share_cap times the request spread evenly over the
            # signed fleet.
            dfc = self.cfg.defences
            cap_dd = dfc.share_cap * abs(req) / (n * self.cfg.P)
            base = reg["base"]
            if not self._totals_agree(est, base, reg.get("rated"), dfc.totals_tol):
                self.count("reg_fallback")
                dd = self.cfg.d * abs(req) / base if base > 0 else 0.0
                return math.copysign(min(dd, own, cap_dd), req)
            if abs(n * est[2] / base - 1.0) > dfc.totals_tol:
                self.count("reg_base_diluted")   # scaled back to the signed base (counted, harmless)
            scale = base / est[2]
        else:
            cap_dd = math.inf
        sums = [scale * e for e in (est[3:3 + g] if req >= 0 else est[3 + g:3 + 2 * g])]
        if abs(req) > sums[-1]:
            self.count("reg_saturated")      # the fleet cannot deliver this much (counted per tick)
        lam = fill_level_grid(abs(req), REG_GRID, sums)
        if lam > cap_dd:
            self.count("reg_share_capped")
        return math.copysign(min(lam, own, cap_dd), req)

    @staticmethod
    def _totals_agree(est: list[float], base: float, rated: float | None, tol: float) -> bool:
        """Whether the gossiped totals ``est`` (per-agent means of ``[1, P, P d, up grid, down
        grid]``) have a shape the signed frame allows: Σ P d and Σ P positive and finite, the mean
        duty Σ P d / Σ P within ``tol`` (relative) of the signed ``base / rated`` (when the frame
        carries ``rated``), and no flexibility sum above what the fleet physically has (adding
        λ of duty to every TCL adds at most λ Σ P; shedding at most Σ P d)."""
        g = len(REG_GRID)
        vals = est[1:3 + 2 * g]
        if not (base > 0 and all(math.isfinite(v) for v in vals) and est[2] > 0 and est[1] >= est[2]):
            return False
        if rated and rated > 0 and abs((est[2] / est[1]) / (base / rated) - 1.0) > tol:
            return False
        slack = 1.0 + tol
        return all(est[3 + k] <= lam * est[1] * slack and est[3 + g + k] <= min(lam * est[1], est[2]) * slack
                   for k, lam in enumerate(REG_GRID))

    def offer(self) -> list[float]:
        """This agent's estimate of what the fleet can add / shed and hold (kW), from the gossiped
        totals at the top of the duty grid; ``[-1, -1]`` when it carries no totals or N is unknown."""
        if not self.gossips_totals:
            return [-1.0, -1.0]
        est = self.cons.extra_estimate
        if not est[0] > 1e-9:
            return [-1.0, -1.0]
        g = len(REG_GRID)
        out = [est[2 + g] / est[0], est[2 + 2 * g] / est[0]]
        if not all(math.isfinite(v) and v < MAX_SUM for v in out):
            self.count("offer_unknown")      # a vanishing indicator estimate: no honest offer to make
            return [-1.0, -1.0]
        return [max(v, 0.0) for v in out]

    def _rx_signal(self, raw: bytes, t_arr: float) -> None:
        if self.hostile is not None:
            self.hostile.capture("sig", raw)
        self.handle_signal(raw, time.time())

    def handle_signal(self, raw: bytes, now: float) -> bool:
        """A regulation signal frame: verified like a command (signed, fresh, never replayed),
        with its own sequence; counted ``sig_applied`` or ``sig_rejected_<reason>``."""
        payload = self._verified(raw, now, "sig")
        if payload is None:
            return False
        b = payload["body"]
        first = self.reg is None
        self.reg = {"r": b["r"], "cap": b["cap"], "base": b["base"], "rated": b.get("rated"),
                    "seq": payload["seq"], "expires": payload["expires"]}
        if self.screen is not None and first:
            self._set_anchors(self.fref)
        self.count("sig_applied")
        return True

    def tick_group(self, t: float) -> tuple:
        """Agents whose ticks at ``t`` may share one vectorised law call have equal keys."""
        return (t, self.mode, self.alpha if self.mode in ("desync", "regulate") else 0.0, self.law.cfg_key)

    def ticked(self, t: float, overrides_before: int) -> None:
        self.last_t = t
        self.counters["ticks"] += 1
        if self.law.overrides != overrides_before:
            self.count("guard_overrides", self.law.overrides - overrides_before)

    # ------------------------------------------------------------------ telemetry
    def telemetry(self) -> dict:
        s = self.law.s
        cnt = dict(self.counters)
        for k in INJECT_COUNTERS:
            cnt[k] = self.faults.counts[k]
        cnt["worker_rx_overload"] = self.worker.overload
        if self.lags:   # gauges: the gossip lag (sender's clock to delivery) of the last frames, ms
            recent = sorted(itertools.islice(reversed(self.lags), LAG_WINDOW))
            cnt["lag_p50_ms"] = int(recent[len(recent) // 2] * 1000)
            cnt["lag_p99_ms"] = int(recent[min(len(recent) - 1, (99 * len(recent)) // 100)] * 1000)
        return {"src": self.id, "ts": time.time(), "t": self.last_t if self.last_t == self.last_t else 0.0,
                "s": s, "T": self.law.T, "f": self.cons.estimate, "fl": self.f_law, "fnat": self.cfg.f, "P": s * self.cfg.P,
                "mode": self.mode, "alpha": self.alpha, "slot": self.slot, "guard": self.law.guard,
                "ovr": self.law.overrides, "duty": self.law.duty, "dnat": self.cfg.d, "Prated": self.cfg.P,
                "lock": self.law.lockouts, "offer": self.offer(), "E": self.law.energy, "Ts": self.cfg.Ts,
                "cons": {"y": float(self.cons.y), "z": float(self.cons.z), "r": self.cons.round,
                         "D": len(self.live), "est": self.cons.estimate},
                "cnt": cnt}

    def _telemetry_timer(self) -> None:
        if self.closed:
            return
        self.worker.call_at(time.monotonic() + 1.0 / self.cfg.telemetry_hz, self._telemetry_timer)
        try:
            self._pub_tm.put(wire.encode_telemetry(self.telemetry()))
            self.count("tx_telemetry")
        except Exception:
            self.count("tx_error")

    # ------------------------------------------------------------------ ctl (faults, neighbours)
    def install_faults(self, spec: FaultSpec, installed: float | None = None) -> None:
        """Replace the fault spec; its intervals count from ``installed`` (monotonic s; default now).
        A ctl frame's spec counts from the frame's arrival: every gossip frame that arrived after it
        is judged by it, however long a backlog kept the scheduler from handling it."""
        now = time.time()
        old = self.faults.counts
        self.faults = FaultInjector(self.id, spec, time.monotonic() if installed is None else installed)
        for k in INJECT_COUNTERS:   # counters are cumulative over spec changes
            self.faults.counts[k] += old[k]
        cf = spec.clock_for(self.id)
        self.clock.fault(cf.offset_s, cf.skew_ppm, now)

    def _rx_ctl(self, raw: bytes, t_arr: float) -> None:
        """A harness control frame, obeyed only as ``[harness] control`` allows (``AgentConfig.harness_control``):

        * ``"off"`` (the default of ``tclfleet agent``): dropped, ``drop_ctl_disabled``;
        * ``"open"`` (the fleet harness, the emulator): a plain ctl frame (``wire.decode_ctl``);
        * ``"signed"``: an ``edge_agent.envelope`` envelope of kind ``"ctl"`` signed with the harness key
          (its own ``last_seq``; ``ctl_rejected_<reason>`` and ``drop_ctl_rejected`` otherwise) whose
          body carries the plain frame.

        The plain frame's ``seq`` must exceed the last accepted one (``stale_seq``) and may not lie
        more than :data:`CTL_SEQ_AHEAD_S` ahead of this agent's wall clock read as Unix
        nanoseconds (``ctl_seq_future``): the harness numbers its frames ``max(last + 1,
        time_ns())``, and a frame with ``seq = 2**62`` cannot lock it out (the most any one
        frame can do is to hold back the next ones for ``CTL_SEQ_AHEAD_S``). Clock faults beyond
        ``max_clock_offset_s`` / ``max_clock_skew_ppm`` reject the whole frame
        (``ctl_clock_bound``)."""
        self.count("rx_ctl")
        mode = self.cfg.harness_control
        if mode == "off":
            self._drop("ctl_disabled")
            return
        if mode == "signed":
            payload = self._verified(raw, time.time(), "ctl")
            if payload is None:
                self._drop("ctl_rejected")
                return
            raw = payload["body"]["frame"]
        try:
            o = wire.decode_ctl(raw)
            if o["seq"] <= self._ctl_seq:
                raise wire.Drop("stale_seq")
            if o["seq"] > time.time_ns() + int(CTL_SEQ_AHEAD_S * 1e9):
                raise wire.Drop("ctl_seq_future", f"seq {o['seq']} is more than {CTL_SEQ_AHEAD_S:g} s ahead")
            spec = None
            if o["op"] == "faults":
                try:
                    spec = FaultSpec.from_dict(o["faults"])
                except FaultSpecError as e:
                    raise wire.Drop("ctl_faults", str(e)) from None
                self._check_clock_bounds(spec)
        except wire.Drop as e:
            self._drop(e.reason)
            log.debug("%s: ctl frame dropped: %s", self.id, e)   # the detail names the field
            return
        self._ctl_seq = o["seq"]
        if o["op"] == "byzantine":
            from .byzantine import Hostile
            self.hostile = None if o["attack"] == "honest" else Hostile(o["attack"])
            self.count("ctl_byzantine")
            log.info("%s: harness turned this agent %s", self.id, o["attack"])
        elif spec is not None:
            self.install_faults(spec, t_arr)
            self.count("ctl_faults")
            # not a counter: the seq of the fault spec in force, read back by the nemesis (telemetry)
            self.counters["ctl_faults_seq"] = o["seq"]
        else:
            self.set_neighbours(o["nbrs"])

    def _check_clock_bounds(self, spec: FaultSpec) -> None:
        lim_off, lim_skew = self.cfg.max_clock_offset_s, self.cfg.max_clock_skew_ppm
        for where, cf in spec.clock_faults():
            if abs(cf.offset_s) > lim_off:
                raise wire.Drop("ctl_clock_bound", f"{where}.offset_s = {cf.offset_s:g} beyond ±{lim_off:g} s")
            if abs(cf.skew_ppm) > lim_skew:
                raise wire.Drop("ctl_clock_bound", f"{where}.skew_ppm = {cf.skew_ppm:g} beyond ±{lim_skew:g} ppm")

    # ------------------------------------------------------------------ commands
    def _rx_cmd(self, raw: bytes, t_arr: float) -> None:
        if self.hostile is not None:
            self.hostile.capture("cmd", raw)
        self.handle_command(raw, time.time())

    def _get_verifier(self, kind: str = "cmd"):
        attr = {"cmd": "_verifier", "sig": "_sig_verifier", "ctl": "_ctl_verifier"}[kind]
        if getattr(self, attr) is None:
            from .fleetkeys import FleetKey, load_key
            from .verifier import CommandVerifier

            if kind == "ctl":   # harness control frames: the harness's key, never the coordinator's
                if not self.cfg.harness_key_file:
                    return None
                key = load_key(self.cfg.harness_key_file)
            elif self.cfg.command_key_file:
                key = load_key(self.cfg.command_key_file)
                if self.cfg.command_next_key_file:   # a rotation provisioned ahead: both keys verify
                    nxt = load_key(self.cfg.command_next_key_file)
                    self._next_kid = nxt.kid
                    key = [key, nxt]
            elif self.cfg.command_key is not None:
                key = FleetKey(alg="hmac-sha256", kid=self.cfg.command_kid or "default", secret=self.cfg.command_key)
            else:
                return None
            # the last accepted seq per kind survives restarts (one file per worker and fleet)
            store = self.worker.seq_store(self.cfg.state_dir, self.fleet) if self.cfg.state_dir else None
            v = CommandVerifier(key, self.fleet, kind=kind, seq_store=store)
            # agents of this worker with the same key authenticate each command once between them
            v.use_cache(self.worker.auth_cache(v.profile))
            setattr(self, attr, v)
        return getattr(self, attr)

    def _verified(self, raw: bytes, now: float, kind: str) -> dict | None:
        """The one verification path of a signed envelope (``kind`` "cmd" or "sig"): its payload,
        or ``None`` with the rejection counted as ``<kind>_rejected_<reason>``."""
        from .envelope import CommandRejected

        self.count(f"{kind}_rx")
        try:
            v = self._get_verifier(kind)
        except Exception:
            v = None
            self.count("cmd_key_error")
        if v is None:
            self.count(f"{kind}_rejected_no_key")
            return None
        try:
            payload = v.verify(raw, now)
        except CommandRejected as e:
            self.count(f"{kind}_rejected_{e.reason}")
            return None
        if v.last_kid is not None and v.last_kid == self._next_kid:
            self.count(f"{kind}_next_key")     # verified by the key a rotation moved to
        return payload

    def handle_command(self, raw: bytes, now: float) -> bool:
        """The single path of a coordinator command: verify (``edge_agent.verifier``), then apply.

        Returns True if the command was applied. Rejections are counted as
        ``cmd_rejected_<reason>`` and leave the agent untouched."""
        payload = self._verified(raw, now, "cmd")
        if payload is None:
            return False
        b = payload["body"]
        clock_before = (self.clock.epoch, self.clock.speedup)
        try:
            self.clock.set(b["epoch"], b["speedup"])
        except ValueError:
            self.count("cmd_rejected_out_of_range")
            return False
        layout_before = (self.mode, self.slot, self.n_signed)
        self.alpha = float(b["alpha"])
        self.mode = b["mode"]
        self.slot = int(b["slots"].get(self.id, 0))
        self.cmd_seq, self.cmd_expires = payload["seq"], payload["expires"]
        self.n_signed = int(b["n"])
        if self.screen is not None:
            # one slot-0 indicator in the fleet only when every agent has its own slot
            self._indicator_exact = len(b["slots"]) == self.n_signed
            if (self.mode, self.slot, self.n_signed) != layout_before:
                # every agent's totals move at once (a new slot-0 agent, a new mode): the
                # neighbours' increments are not judged until the round has settled again
                self.cons.undisturbed_at = max(self.cons.undisturbed_at, now)
            self._set_anchors(b.get("fref"))
        self.count("cmd_applied")
        if (self.clock.epoch, self.clock.speedup) != clock_before:
            # the fleet clock jumped: re-aim the next control tick. Only then: a re-signed command
            # (every few seconds) must not move it, or an agent running late would drop the ticks
            # it still owes, and with them the energy its TCL draws in them
            self.next_tick = math.floor(self.clock.fleet(now) / self.cfg.law.h) + 1
            self.count("clock_reset")
        return True

    def _set_anchors(self, fref: float | None) -> None:
        """What the signed frames say the fleet is (``edge_agent.defences``): the reference
        frequency, and with the totals the slot-0 indicator's mean 1/n and Σ P d / n."""
        cons, n = self.cons, self.n_signed
        self.fref = fref
        cons.mass_cap = float(n) if n else None
        anchors: dict[int, float] = {}
        if fref is not None:
            anchors[-1] = float(fref)
        if self.gossips_totals and n and getattr(self, "_indicator_exact", False):
            anchors[0] = 1.0 / n
            if self.reg is not None and self.reg["base"] > 0:
                anchors[2] = self.reg["base"] / n
        cons.anchors = anchors

    def _check_expiry(self, now: float) -> None:
        if self.cmd_expires is not None and now > self.cmd_expires:
            self.cmd_expires = None
            self.mode = "thermostat"   # comfort first: the local thermostat until a new command
            self.count("cmd_expired" if self.cmd_seq >= 0 else "cmd_never_fallback")


class KeyPut:
    """Puts on one key expression through ``Session.put`` and a declared key expression, without
    declaring a publisher.

    Why no publisher: in zenoh 1.10 a declared publisher declares an interest in its key's
    subscribers, so the router sends the session every matching subscriber declaration, and each
    of the session's later declarations is matched against all it knows. Measured with 10 raw
    sessions × 1,000 agents (2 keys put each, 4 neighbours' gossip subscribed, exact-key
    liveliness): up in 25 s with puts against 68 s with a publisher per key. Why a declared key
    expression: a put on an undeclared one computes its route anew against every resource the
    session knows; declared, the route is cached."""

    __slots__ = ("session", "key")

    def __init__(self, session, key: str) -> None:
        self.session, self.key = session, session.declare_keyexpr(key)

    def put(self, payload: bytes) -> None:
        self.session.put(self.key, payload)

    def undeclare(self) -> None:
        try:
            self.session.undeclare(self.key)
        except Exception:   # the session may already be closed
            pass


def make_consensus(cfg: AgentConfig):
    """The consensus ``cfg.algorithm`` names: ratio consensus (running sums, carrying the regulation
    totals with ``cfg.totals``), Laplacian averaging, or W-MSR against Byzantine neighbours."""
    if cfg.algorithm == "ratio":
        return RatioConsensus(cfg.f, extra=[0.0, cfg.P, cfg.P * cfg.d] + [0.0] * (2 * len(REG_GRID))
                              if cfg.totals else None)
    if cfg.algorithm == "laplace":
        return LaplaceConsensus(cfg.f, cfg.laplace_step)
    # W-MSR against Byzantine neighbours: values on Laplace-mode frames, not exact
    from .resilient import ResilientConsensus
    return ResilientConsensus(cfg.f, F=cfg.f_byzantine)


def make_law_runner(cfg: AgentConfig) -> LawRunner:
    """The law of ``edge_agent.law`` for the TCL ``cfg`` describes, run in this process."""
    return LawRunner(cfg.P, cfg.R, cfg.C, cfg.Ta, cfg.Ts, cfg.delta, cfg.d, cfg.f, cfg.T0, cfg.theta0, cfg.law)


def _version() -> str:
    try:
        from tclbase import __version__
        return __version__
    except Exception:
        return "0"
