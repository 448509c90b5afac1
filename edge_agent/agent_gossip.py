"""An agent's gossip round: who its live neighbours are, what it accepts from them and what it
sends each gossip period.

Receive path: Zenoh callback → deque → validation (``wire``) → fault layer (``faults``) → now
or at its due time → consensus (:mod:`edge_agent.gossip`). Every invalid frame is counted under
``drop_<reason>`` and discarded before it can touch any state. Membership follows the
neighbours' liveliness tokens (or the host transport's rosters); every change of the live set
starts a new consensus round. With ``[consensus.defences]`` on, the agent also quarantines
repeat offenders (:mod:`edge_agent.defences`) and takes silent neighbours out of the round.

A mixin of :class:`edge_agent.agent.Agent`: its methods run on the agent's scheduler thread and
use the agent's state.
"""

from __future__ import annotations

import logging
import time

from tclbase import keyexpr

from . import wire
from .defences import VIOLATIONS, next_round
from .gossip import GAP_PERIODS

log = logging.getLogger("edge_agent.agent")


class GossipRound:
    """Membership, the receive path of gossip frames and the gossip timer of one agent."""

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
        faults = self.faults
        if not faults.enabled:      # no fault injected: decide() would deliver it once, now
            self._deliver(n, r, q, y, z, ts, w)
            return
        for d in faults.decide(n, t_arr):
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

