"""What an agent takes in from outside its neighbourhood, and how it checks it: harness control
frames (fault specs, neighbour lists, the Byzantine nemesis), coordinator commands and regulation
signals.

The only entry points are :meth:`CommandIntake.handle_command` and
:meth:`CommandIntake.handle_signal`; both go through :meth:`CommandIntake._verified`, the one call
of ``edge_agent.verifier.CommandVerifier.verify``, so only verified envelopes change α, slot,
clock, mode or the regulation signal in force. When the last valid command expires the agent
falls back to its local thermostat (comfort first).

A mixin of :class:`edge_agent.agent.Agent`: its methods run on the agent's scheduler thread and
use the agent's state.
"""

from __future__ import annotations

import logging
import math
import time

from . import wire
from .faults import INJECT_COUNTERS, FaultInjector, FaultSpec, FaultSpecError

log = logging.getLogger("edge_agent.agent")

CTL_SEQ_AHEAD_S = 30.0    # a ctl seq (Unix ns at the sender) may lead this agent's wall clock by this much


class CommandIntake:
    """Harness control frames, coordinator commands and regulation signals of one agent."""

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

    # ------------------------------------------------------------------ commands and signals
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
        if kind != "ctl":
            self.clock_sample(payload["issued"], now)   # the clock offset from the coordinator's (tick_mode)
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
        # the slot-0 indicator of the gossiped totals: the lowest slot in force (slot 0's holder
        # may be away while the coordinator holds its slot: coordinator.slots.SlotBook)
        self.indicator = self.id in b["slots"] and self.slot == min(b["slots"].values())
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

    def _check_expiry(self, now: float) -> None:
        if self.cmd_expires is not None and now > self.cmd_expires:
            self.cmd_expires = None
            self.mode = "thermostat"   # comfort first: the local thermostat until a new command
            self.count("cmd_expired" if self.cmd_seq >= 0 else "cmd_never_fallback")
