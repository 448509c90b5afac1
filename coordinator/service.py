"""The networked coordinator: membership, phase slots, signed α commands, telemetry.

It never averages frequencies (the agents do, eq. (10)); it decides α and the slots, signs
commands and records what the fleet did.

* **Membership** — the liveliness tokens ``tclfleet/<fleet>/alive/<id>`` (a SIGKILLed agent's
  token vanishes within milliseconds, a stopped one after the link lease).
* **Slots** — :class:`coordinator.slots.SlotBook` on every membership change (debounced): an
  absent agent's slot is held ``slot_hold_s`` fleet s (a partition that heals moves nobody;
  fleet time: the hold weighs the same against a TCL cycle at any speedup), then it compacts
  (:func:`coordinator.slots.assign_slots`); α = 2π/(slots in the layout) (``alpha = "flat"``), a fixed α, or the α a delay calculator picks for a requested P_norm.
* **Commands** — signed by :class:`edge_agent.auth.CommandSigner`, put on
  ``tclfleet/<fleet>/cmd/state`` on every change and re-signed before they expire (an agent
  that stops hearing the coordinator keeps the last command until it expires, then falls back to
  its thermostat); a queryable on ``tclfleet/<fleet>/cmd/current`` answers joining agents at once.
* **Telemetry** — taken in by :class:`coordinator.intake.Intake` (shared with the fleet harness's
  observer): frames validated by :func:`edge_agent.wire.decode_telemetry` (bad ones dropped and
  counted) update a latest-state table; P_agg (eq. (2), the live agents that are ON) is sampled
  every ``sample_period_s`` into the optional sink (e.g. the SQLite store).

Zenoh callbacks only enqueue (the intake's bounded inbox); one coordinator thread does the rest.
Its settings are :class:`coordinator.service_config.CoordinatorConfig`, what it keeps across a
restart :class:`coordinator.restart_state.RestartState`, its view of the fleet
:class:`coordinator.fleet_view.FleetView`.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from edge_agent.envelope import CommandSigner
from tclbase import keyexpr
from tclbase.modes import MODES

from .baseline import fleet_power, reference_frequency, signal_record
from .fleet_view import FleetView
from .intake import Intake
from .restart_state import RestartState
from .service_config import CoordinatorConfig
from .slots import SlotBook, balanced_slots, moved

log = logging.getLogger("coordinator.service")


class Coordinator:
    """Run with :meth:`start` / :meth:`stop` (or as a context manager).

    Parameters
    ----------
    cfg : CoordinatorConfig
    zenoh_config : callable
        Returns a fresh ``zenoh.Config``.
    sink : callable, optional
        ``sink(kind, record)`` for history (records as :data:`coordinator.store_records.RECORD_KINDS`):
        ``"membership"``, ``"command"``, ``"sample"``, ``"signal"``, ``"telemetry"``; exceptions in
        the sink are counted, never fatal.
    alpha_for : callable, optional
        ``alpha_for(view) -> float`` overriding ``cfg.alpha``.
    follower : coordinator.follow.LiveFollower, optional
        Live load following: a new α every ``follower.window_s`` from the delay calculator.
    operators : sequence of FleetKey, optional
        Operator public keys: serve signed requests on ``tclfleet/<fleet>/coord/request``
        (:mod:`coordinator.requests`); without any, no request channel is declared.
    """

    def __init__(self, cfg: CoordinatorConfig, zenoh_config: Callable[[], Any],
                 sink: Callable[[str, dict], None] | None = None,
                 alpha_for: Callable[[FleetView], float] | None = None, follower: Any = None,
                 regulator: Any = None, operators: Any = ()) -> None:
        self.cfg = cfg
        self.follower = follower
        self.regulator = regulator   # coordinator.regulate.LiveRegulator: signal frames in "regulate" mode
        # coordinator.dispatch.Dispatch (set before start; needs a regulator): while one of a utility's
        # set points is active the fleet regulates at its r, then returns to self.mode (coordinator.openadr_ven)
        self.dispatch: Any = None
        self._dispatching = False
        self._follow_alpha: float | None = None
        self._samples: list[tuple[float, float]] = []
        self._zcfg = zenoh_config
        self.alpha_for = alpha_for
        # bounded: a flood of telemetry/hello/liveliness is shed (counted inbox_shed_<kind>), never queued
        self.intake = Intake(cfg.fleet, sink, inbox_items=cfg.inbox_items, inbox_bytes=cfg.inbox_bytes)
        self.view: FleetView = self.intake.view
        self.lock = self.intake.lock
        self._q = self.intake.inbox
        self.count = self.intake.count
        self._emit = self.intake.emit
        # the fleet clock's epoch and the signal's start outlive a restart (next to the sequence file)
        self._restart = RestartState(cfg.seq_file)
        state = self._restart.loaded
        self.epoch = cfg.epoch if cfg.epoch is not None else state.get("epoch", time.time())
        if regulator is not None and regulator.t_start is None and "reg_t_start" in state:
            regulator.t_start = float(state["reg_t_start"])
        self._write_state()
        self.signer = CommandSigner(cfg.key, cfg.kid, cfg.fleet, seq_file=cfg.seq_file)
        # signal frames carry their own sequence (agents verify each kind with its own last_seq)
        self.sig_signer = CommandSigner(cfg.key, cfg.kid, cfg.fleet,
                                        seq_file=None if cfg.seq_file is None else cfg.seq_file + ".sig")
        self._current: bytes | None = None
        self._thread: threading.Thread | None = None
        self._running = False
        self._session = None
        self._decls: list[Any] = []
        self.mode = cfg.mode
        self.alpha_override: float | None = None
        self._balanced = False
        self.slot_book = SlotBook(cfg.slot_hold_s)   # absent agents' slots held through short absences
        self.publish_failing_since: float | None = None   # monotonic s of the first failed command in a row
        self.requests = None
        if operators:
            from .requests import OperatorRequests

            self.requests = OperatorRequests(self, operators, state_dir_prefix=cfg.seq_file)

    # ------------------------------------------------------------------ helpers
    def _write_state(self) -> None:
        self._restart.write(self.epoch, self.regulator)

    @property
    def sink(self) -> Callable[[str, dict], Any] | None:
        return self.intake.sink

    def p_agg(self) -> float:
        """Aggregate power of the live agents, kW (eq. (2): the latest P of those that are ON)."""
        return self.intake.p_agg()

    def fleet_time(self, now: float | None = None) -> float:
        return ((time.time() if now is None else now) - self.epoch) * self.cfg.speedup

    def commanded_mode(self) -> str:
        """The mode the command carries: ``regulate`` while a dispatch set point is active, else :attr:`mode`."""
        return "regulate" if self._dispatching else self.mode

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> Coordinator:
        import zenoh

        from tclbase.zsession import open_session

        if self.dispatch is not None and self.regulator is None:
            raise ValueError("a dispatch needs a regulator (its capacity and frame period)")
        self._session = s = open_session(self._zcfg)
        f = self.cfg.fleet

        def on_query(query):
            cur = self._current
            try:
                if cur is not None:
                    query.reply(keyexpr.cmd_current(f), cur)
            except Exception:
                pass

        self._decls += self.intake.subscribe(s)
        self._decls.append(s.declare_queryable(keyexpr.cmd_current(f), zenoh.handlers.Callback(on_query, indirect=False)))
        self._pub_cmd = s.declare_publisher(keyexpr.cmd_state(f))
        self._pub_sig = s.declare_publisher(keyexpr.cmd_signal(f))
        if self.requests is not None:
            self._decls.append(self.requests.declare(s))
        self._running = True
        self._thread = threading.Thread(target=self._loop, name="coordinator", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._running = False
        self._q.put(("stop",))
        if self._thread is not None:
            self._thread.join(5.0)
        from tclbase.zsession import close_session

        close_session(self._session, self._decls)
        self._session = None

    def healthy(self) -> bool:
        """False once the coordinator thread of a running coordinator has ended (its loop recovers from
        errors, so only something that escapes the guard ends it): the caller should exit non-zero."""
        return not self._running or (self._thread is not None and self._thread.is_alive())

    def __enter__(self) -> Coordinator:
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()

    # ------------------------------------------------------------------ control API (any thread)
    def set_mode(self, mode: str, alpha: float | None = None) -> None:
        """Change the commanded mode (and optionally pin α); publishes a new command."""
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}")
        if alpha is not None and not (math.isfinite(alpha) and 0 <= alpha <= 2 * math.pi):
            raise ValueError("alpha must lie in [0, 2π]")
        self._q.put(("mode", mode, alpha))

    def rotate_key(self, key: Any, kid: str | None = None) -> str:
        """Sign every command and signal frame from now on with ``key`` (a key file, a
        :class:`~edge_agent.fleetkeys.FleetKey` or an HMAC secret with ``kid``): the key rotation.
        Agents provisioned with it (``[command] next_key_file``) obey it at once, under its own
        key id's last seq, so a fleet the old key held back (a leaked key's far-future seq) is
        recovered. The sequence files carry on (seq stays monotonic across keys); the new command
        goes out at once. Returns the new key id; a key that cannot sign is a ``ValueError`` and
        changes nothing."""
        signer = CommandSigner(key, kid, self.cfg.fleet, seq_file=self.cfg.seq_file)
        sig_signer = CommandSigner(key, kid, self.cfg.fleet,
                                   seq_file=None if self.cfg.seq_file is None else self.cfg.seq_file + ".sig")
        # a signer without a seq file starts from 0: never below what the old key issued
        signer.last_seq = max(signer.last_seq, self.signer.last_seq)
        sig_signer.last_seq = max(sig_signer.last_seq, self.sig_signer.last_seq)
        self._q.put(("rotate", signer, sig_signer))
        return signer.kid

    # ------------------------------------------------------------------ the loop
    def _loop(self) -> None:
        # never half-dead: an unexpected error anywhere in one pass is counted, logged and the loop
        # restarted (its first command goes out after learn_s, as at start)
        while self._running:
            try:
                self._run_loop()
                return
            except Exception:
                self.count("loop_errors")
                log.exception("coordinator loop failed; restarting it in %g s", self.cfg.retry_s)
                time.sleep(self.cfg.retry_s)

    def _try_publish(self) -> bool:
        """:meth:`_publish`; a failure (e.g. ``OSError(ENOSPC)`` writing the sequence file) is counted
        ``publish_errors``, logged, and False returned: the caller retries after ``retry_s``."""
        try:
            self._publish()
        except Exception as e:
            self.count("publish_errors")
            if self.publish_failing_since is None:
                self.publish_failing_since = time.monotonic()
            log.error("command not published (%s: %s); retrying every %g s (publish_errors %d)",
                      e.__class__.__name__, e, self.cfg.retry_s, self.view.counters.get("publish_errors", 0))
            return False
        if self.publish_failing_since is not None:
            log.warning("commands published again after %.1f s of failures",
                        time.monotonic() - self.publish_failing_since)
            self.publish_failing_since = None
        return True

    def _run_loop(self) -> None:
        # the first command after listening to the fleet for learn_s (telemetry tells the slots in force)
        dirty_at: float | None = time.monotonic() + self.cfg.learn_s
        next_resign = time.monotonic() + self.cfg.resign_every_s
        next_sample = time.monotonic() + self.cfg.sample_period_s
        next_window = time.monotonic() + (self.follower.window_s if self.follower is not None else math.inf)
        next_signal = time.monotonic()
        while self._running:
            now = time.monotonic()
            timeout = max(0.0, min(next_resign, next_sample, dirty_at if dirty_at is not None else math.inf) - now)
            try:
                ev = self._q.get(timeout=min(timeout, 0.5))
            except queue.Empty:
                ev = None
            if ev is not None:
                kind = ev[0]
                if kind == "stop":
                    break
                if kind in Intake.KINDS:
                    if self.intake.handle(ev):     # the live set changed: new slots, after the debounce
                        dirty_at = dirty_at or (time.monotonic() + self.cfg.debounce_s)
                elif kind == "mode":
                    self.mode = ev[1]
                    self.alpha_override = ev[2]
                    dirty_at = time.monotonic()
                elif kind == "rotate":
                    old = self.signer.kid
                    self.signer, self.sig_signer = ev[1], ev[2]
                    self.count("key_rotations")
                    log.warning("signing key rotated: %s -> %s", old, self.signer.kid)
                    self._emit("event", {"ts": time.time(), "kind": "key_rotated", "agent": None,
                                         "detail": {"from": old, "to": self.signer.kid}})
                    dirty_at = next_signal = time.monotonic()
            # a set point starting or ending changes the commanded mode at once (a ("wake",) item
            # from the protocol thread gets here without waiting for the queue timeout)
            if self.dispatch is not None and (self.dispatch.active(time.time()) is not None) != self._dispatching:
                self._dispatching = not self._dispatching
                self.count("dispatch_started" if self._dispatching else "dispatch_ended")
                dirty_at = next_signal = time.monotonic()
            now = time.monotonic()
            if dirty_at is not None and now >= dirty_at:
                if self._try_publish():
                    dirty_at = None
                    next_resign = now + self.cfg.resign_every_s
                else:
                    dirty_at = now + self.cfg.retry_s
            elif now >= next_resign:
                next_resign = now + (self.cfg.resign_every_s if self._try_publish() else self.cfg.retry_s)
            if self.follower is not None and now >= next_window:
                next_window = now + self.follower.window_s
                try:
                    stepped = self._follow_step()
                except Exception:  # a failed policy step must not stop the coordinator
                    self.count("follow_errors")
                    log.exception("load-following step failed")
                    stepped = False
                if stepped:
                    if self._try_publish():
                        next_resign = now + self.cfg.resign_every_s
                    else:
                        dirty_at = now + self.cfg.retry_s
            if self.regulator is not None and self.commanded_mode() == "regulate" and now >= next_signal:
                period = max(self.regulator.period_s / self.cfg.speedup, 0.05)
                next_signal = now + period
                try:
                    self._publish_signal(period)
                except Exception as e:
                    self.count("signal_errors")
                    # a full disk fails every frame, several a second: the first ones with their
                    # traceback, then one line per hundred (the counter has them all)
                    k = self.view.counters.get("signal_errors", 0)
                    if k <= 3:
                        log.exception("signal frame failed")
                    elif k % 100 == 0:
                        log.error("signal frames failing (%d so far): %s", k, e)
            if now >= next_sample:
                next_sample = now + self.cfg.sample_period_s
                rec = self.intake.sample()
                self._samples.append((rec["ts"], rec["p_agg"]))
                del self._samples[:-2000]
                self._emit("sample", {**rec, "t": self.fleet_time(rec["ts"]), "alpha": self.view.alpha})

    def _follow_step(self) -> bool:
        """Close the last follow window, open the next with a new α; False if the fleet is unknown."""
        from .delay_calculator import DelayCalculator

        with self.lock:
            slots = dict(self.view.slots)
            info = {a: self.view.info[a] for a in slots if a in self.view.info}
        fn = [v["fnat"] for v in info.values()]
        period = 1.0 / (sum(fn) / len(fn) * self.cfg.speedup) if fn else None  # wall s per TCL cycle
        self.follower.close(list(self._samples), period)
        if len(info) < len(slots) or len(slots) < 2:
            self.count("follow_skipped_unknown_agents")
            return False
        calc = DelayCalculator.from_slots(slots, {a: v["P"] for a, v in info.items()},
                                          {a: v["d"] for a, v in info.items()})
        alpha, target = self.follower.choose(time.time(), calc)
        self.follower.open(time.time(), alpha, target, calc.rms0)
        self._follow_alpha = alpha
        return True

    def baseline_kW(self) -> float:
        """Σ P d of the live agents from their hellos (telemetry's rated P and own d as fallback), kW."""
        return self.fleet_power()[0]

    def fleet_power(self) -> tuple[float, float]:
        """(Σ P d, Σ P) of the live agents, kW: the baseline and the rated power a signal frame
        carries (from the hellos, or the fleet's own estimate under weather: :mod:`coordinator.baseline`)."""
        with self.lock:
            return fleet_power(self.view, self.cfg.baseline)

    def reference_frequency(self) -> float | None:
        """The consensus anchor the commands carry (``fref``, Hz; ``None`` until at least half the
        live agents are known): :meth:`coordinator.fleet_view.FleetView.reference_frequency`."""
        with self.lock:
            return reference_frequency(self.view, self.cfg.baseline)

    def _publish_signal(self, period: float) -> None:
        reg = self.regulator
        base, rated = self.fleet_power()
        first = reg.t_start is None
        body = reg.body(self.fleet_time(), base)
        if rated > 0:
            body["rated"] = rated   # the agents check the gossiped totals' mean duty against base / rated
        sp = self.dispatch.active(time.time()) if self._dispatching else None
        if sp is not None:           # a utility's set point replaces the signal's r while it is active
            body["r"] = sp.r(base, body["cap"])
        if first:
            self._write_state()      # a restart resumes the signal where it is, not from its start
        raw = self.sig_signer.sign(body, ttl=max(period * reg.ttl_periods, reg.min_ttl_s), kind="sig")
        self._pub_sig.put(raw)
        reg.frames += 1
        with self.lock:
            offers = [tm["offer"] for a, tm in self.view.latest.items() if a in self.view.live and "offer" in tm]
            extra = signal_record(self.view, self.cfg.baseline)   # the gossiped cross-check (coordinator.baseline)
        offer = reg.offer(offers)
        if offer is not None and body["cap"] > min(offer):
            self.count("capacity_over_offer")
        rec = {"ts": time.time(), "t": self.fleet_time(), "r": body["r"], "cap": body["cap"], "base": base,
               "offer_up": None if offer is None else offer[0], "offer_down": None if offer is None else offer[1], **extra}
        self._emit("signal", rec)

    def _publish(self) -> None:
        with self.lock:
            live = set(self.view.live)
            old = dict(self.view.slots)
            if not old and self.view.commands == 0:
                # a coordinator restarted over a running fleet adopts the layout the agents report
                old = self.view.slots_in_force(live)
                if old:
                    self.view.counters["slots_adopted"] = self.view.counters.get("slots_adopted", 0) + 1
                    self._balanced = True       # whatever layout was in force stays (balanced or contiguous)
                    self.slot_book.reset(old)
            # own duty cycles from the hellos, or from telemetry (dnat) for agents whose hello this
            # coordinator missed (it started after them)
            duties = {a: v["dnat"] for a, v in self.view.latest.items() if a in live and "dnat" in v}
            duties.update({a: v["d"] for a, v in self.view.info.items() if a in live})
        mode = self.commanded_mode()
        layout = mode == "regulate" or (mode == "desync" and self.regulator is not None)
        if layout and not self._balanced and len(duties) == len(live) and live:
            # both ON-arc edges evenly spread: pair long arcs with short ones (balanced slots),
            # laid out once: at the first desync of a coordinator that will regulate (the phases
            # have settled on it when the first signal frame goes out; moving every phase target
            # at regulate start would cost minutes of response while the phases re-lock), else
            # when regulation starts. Later membership changes keep the survivors' slots.
            self._balanced = True
            order = sorted(live)
            k = balanced_slots(np.array([duties[a] for a in order]))
            slots = {a: int(x) for a, x in zip(order, k)}
            self.slot_book.reset(slots)
        else:
            slots = self.slot_book.update(live, self.fleet_time())   # held slot_hold_s fleet s, then compacted
        n, n_layout = max(len(slots), 1), max(self.slot_book.n_layout, len(slots), 1)   # live; slots α tiles
        if self.alpha_override is not None:
            alpha = self.alpha_override
        elif self._follow_alpha is not None:
            alpha = self._follow_alpha
        elif self.alpha_for is not None:
            alpha = float(self.alpha_for(self.view))
        elif self.cfg.alpha == "flat":
            alpha = 2 * math.pi / n_layout
        else:
            alpha = float(self.cfg.alpha)
        body = {"epoch": float(self.epoch), "speedup": float(self.cfg.speedup), "alpha": float(alpha),
                "mode": mode, "n": int(n), "slots": slots, **({"layout": int(n_layout)} if n_layout > n else {})}
        fref = self.reference_frequency()
        if fref is not None:
            body["fref"] = fref
        raw = self.signer.sign(body, ttl=self.cfg.ttl_s)
        self._current = raw
        try:
            self._pub_cmd.put(raw)
        except Exception:
            self.count("cmd_put_errors")
        with self.lock:
            self.view.slots = slots
            self.view.alpha = alpha
            self.view.commands += 1
        self._emit("command", {"ts": time.time(), "n": n, "n_layout": n_layout, "alpha": alpha, "mode": mode,
                               "moved": moved(old, slots), "bytes": len(raw)})
