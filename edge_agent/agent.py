"""One edge agent: a TCL that gossips with its neighbours over Zenoh and runs the law.

Per agent, on its worker's scheduler thread:

* **gossip timer** (``gossip_period_s``, wall time): one round of ratio consensus with running
  sums (or plain Laplacian averaging, eq. (10)) — absorb what arrived, publish the new sums
  (:mod:`edge_agent.agent_gossip`);
* **control tick** (``h = m · dt`` on the fleet clock, i.e. ``h / speedup`` wall seconds): the
  law of ``edge_agent.law`` via :class:`~edge_agent.lawpath.LawRunner`
  (:mod:`edge_agent.agent_control`, its regulation share :mod:`edge_agent.agent_regulation`);
* **telemetry timer** (``telemetry_hz``): publishes s, T, f, P, consensus state and counters
  (:mod:`edge_agent.agent_telemetry`).

Commands, regulation signals and harness control frames come in through
:mod:`edge_agent.agent_intake`; only verified commands change α, slot, clock or mode. Before any
command the agent runs in its ``initial_mode`` with α = 0, slot 0.

This module holds the agent itself: its state, the key expressions, token and timers it declares
and withdraws, and the consensus and law it is made with.
"""

from __future__ import annotations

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

from . import wire
from .agent_control import ControlLoop
from .agent_gossip import GossipRound
from .agent_intake import CommandIntake
from .agent_regulation import REG_GRID, Regulation
from .agent_telemetry import Reporting
from .agent_weather import AgentWeather
from .config import AgentConfig
from .defences import Screen
from .faults import FaultInjector, FaultSpec
from .gossip import LaplaceConsensus, RatioConsensus
from .io.timesync import ClockOffset
from .lawpath import FleetClock, LawRunner
from .runtime import Runtime

# how long an agent with a command key runs its initial mode without a valid command: the
# coordinator's default command TTL (tclbase.schema.coordinator.CommandsTable.ttl_s)
FIRST_COMMAND_TTL_S = CommandsTable().ttl_s


class Agent(CommandIntake, GossipRound, ControlLoop, Regulation, Reporting, AgentWeather):
    """An addressable node of the fleet (keys in :mod:`tclbase.keyexpr`, schemas in :mod:`edge_agent.wire`).

    Create agents through :meth:`edge_agent.worker.Worker.add_agent`; read-only attributes
    (:attr:`estimate`, :attr:`counters`, ...) may be read from any thread.

    Parameters
    ----------
    cfg : AgentConfig
    worker : Runtime
        What runs the agent (:mod:`edge_agent.runtime`): its scheduler, subscriptions, caches.
    session
        The Zenoh session the agent declares its publishers, token and subscriptions on.
    make_law : callable, optional
        ``make_law(count)`` returns the law the agent ticks, given the agent's :meth:`count` (for
        counters of its own). It has :class:`~edge_agent.lawpath.LawRunner`'s ``tick`` and state
        properties and a ``cfg_key`` (agents with equal keys are ticked in one vectorised call).
        Default: :func:`make_law_runner` — the law in this process. A runtime whose law runs
        elsewhere passes its own (``tclfleet.firmware.bridge``: the law on a board).
    consensus : optional
        The consensus object (``receive``, ``step``, ``estimate``, ``restart``, ``forget``, ``y``,
        ``z``, ``round``; see :mod:`edge_agent.gossip`). Default: :func:`make_consensus`, the one
        ``cfg.algorithm`` names. Its frames go out in the gossip mode of ``cfg.algorithm``.
    """

    def __init__(self, cfg: AgentConfig, worker: Runtime, session, make_law: Callable[..., Any] | None = None,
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
        if make_law is None and cfg.io.device:
            # [io] backend = "device" (edge_agent.io): the law runs on the measured temperature and its
            # samples drive a relay through the driver's safety layer; the runner is the estimator
            from .io import make_io_law
            self.law = make_io_law(cfg, self.law, self.count, self.counters, lambda t: self.clock.wall_at(t),
                                   lambda: self.clock.speedup)
        self.clock_offset = ClockOffset()   # measured from the coordinator's signed timestamps (edge_agent.io.timesync)
        self.mode, self.alpha, self.slot = cfg.initial_mode, 0.0, 0
        self.indicator = False            # this agent holds the lowest slot in force (the totals' slot-0 indicator)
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
        self._link = None   # the host transport's link (edge_agent.host_transport), if the worker uses it
        self._weather_init()   # natural cycle, phase clock and weather (edge_agent.agent_weather)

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
            # the host transport (edge_agent.host_transport): gossip, membership and ctl per worker
            self._link = w.host_link(s, f, best_effort)
        if self._link is not None:
            self._pub_gossip = self._link.gossip_out(me)
            self._link.join(me, self._rx_ctl)
        elif best_effort:
            # only a declared publisher carries a reliability (Session.put has none)
            self._pub_gossip = s.declare_publisher(keyexpr.gossip(f, me), reliability=zenoh.Reliability.BEST_EFFORT)
        else:
            self._pub_gossip = KeyPut(s, keyexpr.gossip(f, me))
        self._pub_tm = KeyPut(s, keyexpr.telemetry(f, me), block=True)   # the meter: never dropped unseen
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
        # decoded once per frame for every agent of the worker listening to n; shed while overloaded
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
        # spread the rounds of one worker's agents over the period (seeded per agent)
        phase = (zlib.crc32(f"{self.cfg.seed}:{self.id}".encode()) % 1000) / 1000.0
        self.worker.call_at(mono + phase * self.cfg.gossip_period_s, self._gossip_timer)
        h = self.cfg.law.h
        self.next_tick = math.floor(self.clock.fleet(time.time()) / h) + 1
        self._schedule_control()
        self.worker.call_at(mono + phase / self.cfg.telemetry_hz, self._telemetry_timer)
        if self.cfg.hello_period_s > 0:
            self.worker.call_at(mono + (1.0 + phase) * self.cfg.hello_period_s, self._hello_timer)

    def close(self, close_session: bool = True) -> None:
        """Withdraw the token and undeclare everything (graceful leave; SIGKILL skips this)."""
        if self.closed:
            return
        self.closed = True
        if hasattr(self.law, "close"):   # a device law (edge_agent.io): relay OFF, pin released
            self.law.close()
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


class KeyPut:
    """Puts on one key expression through ``Session.put`` and a declared key expression, without
    declaring a publisher.

    Why no publisher: in zenoh 1.10 a declared publisher declares an interest in its key's
    subscribers, so the router sends the session every matching subscriber declaration, and each
    of the session's later declarations is matched against all it knows. Measured with 10 raw
    sessions × 1,000 agents (2 keys put each, 4 neighbours' gossip subscribed, exact-key
    liveliness): up in 25 s with puts against 68 s with a publisher per key. Why a declared key
    expression: a put on an undeclared one computes its route anew against every resource the
    session knows; declared, the route is cached.

    ``block``: put with Zenoh's ``CongestionControl.BLOCK`` — a full transmit queue (on this
    session or a router on the way) holds the put back instead of dropping it, which Zenoh does
    silently to a default (``DROP``) put once a queue stays full for 1 ms. For what must not be
    lost unseen: the telemetry (the energy meter; silences fail liveness) and the host transport's
    batches (each carries a worker's gossip; a lost one is mass nobody counts). Measured on 2,000
    agents saturating 2 cores (``fleet_weather_hosts``, 5x): default puts lost 5.8 % of the
    telemetry frames and 0.8 % of the gossip."""

    __slots__ = ("session", "key", "_kw")

    def __init__(self, session, key: str, block: bool = False) -> None:
        self.session, self.key = session, session.declare_keyexpr(key)
        if block:
            import zenoh
            self._kw = {"congestion_control": zenoh.CongestionControl.BLOCK}
        else:
            self._kw = {}

    def put(self, payload: bytes) -> None:
        self.session.put(self.key, payload, **self._kw)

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


