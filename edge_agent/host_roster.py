"""Membership on the host transport (:mod:`edge_agent.host_transport`): which agents each host
carries, and which of them it may speak for.

A neighbour is *present* while some host whose liveliness token is present lists it in its
roster; it leaves when the roster drops it or the token vanishes (a killed worker: all its agents
at once), exactly when the agent transport would see its own token vanish. A host puts its roster
on change and serves it from a queryable; a host that joins is asked for its roster (a ``get`` on
its queryable) when its token appears.

What a host may say inside its keys is bound by its **grant** (:mod:`edge_agent.grants`): the
ids it may speak for, signed with the fleet key and carried in its roster. A link given the
fleet's verifying key (``keyring``) drops, and counts, rosters without a valid grant
(``drop_roster_grant_<reason>``), the roster ids a grant does not name
(``roster_claims_refused``), batches of a host whose grant it has not verified yet
(``drop_batch_ungranted``) and batch entries for ids not granted to their host
(``drop_batch_not_granted``): a compromised worker can speak for no agent of another host, nor
keep one present after its own host's token vanished.
"""

from __future__ import annotations

import logging
import time

from tclbase import keyexpr

from . import wire
from .wire import Drop

log = logging.getLogger("edge_agent.host_transport")


class RosterMembership:
    """The rosters, grants and host tokens of one fleet's host transport (a base of
    :class:`edge_agent.host_transport.HostLink`, whose state it keeps: ``members``, ``rosters``,
    ``hosts_of``, ``host_state``, ``present``, ``granted``)."""

    # ------------------------------------------------------------------ this host's roster
    def _roster_changed(self) -> None:
        if not self._roster_due:
            self._roster_due = True
            self.worker.post(self._put_roster)

    def _announce(self) -> None:
        if self._token is not None:
            return
        self._put_roster()
        self._token = self.session.liveliness().declare_token(keyexpr.host_alive(self.fleet, self.host))
        self._decls.append(self._token)

    def _put_roster(self) -> None:
        self._roster_due = False
        self._roster_n = max(self._roster_n + 1, time.time_ns())   # grows across restarts too
        ids = sorted(self.members)
        self._roster_frame = wire.encode_roster(self.host, ids, self._roster_n, self.grant)
        if self.keyring is not None:
            extra = [i for i in ids if i not in self.granted.get(self.host, ())]
            if extra and not self.counters.get("own_ids_not_granted"):
                log.warning("host %s carries %d agents its grant does not name (e.g. %s): other hosts drop them",
                            self.host, len(extra), extra[0])
            self.counters["own_ids_not_granted"] = len(extra)
        # our own roster applies here at once: co-hosted agents are neighbours of each other too
        self.host_state[self.host] = True
        self._apply_roster(self.host, self._roster_n, ids)
        try:
            self.session.put(keyexpr.host_roster(self.fleet, self.host), self._roster_frame)
            self.count("roster_puts")
        except Exception:
            self.count("tx_error")

    # ------------------------------------------------------------------ other hosts
    def _host_event(self, h: str, present: bool) -> None:
        if h == self.host:
            return
        was = self.host_state.get(h)
        self.host_state[h] = present
        if present:
            if not was:
                self.count("host_joins")
                self._ask_roster(h)   # the roster it has now (a put may have come before its token)
            _, ids = self.rosters.get(h, (0, frozenset()))
            for src in ids:
                self._recompute(src)
            return
        self.count("host_leaves")
        # its roster goes with it (a host back under the same name is asked anew): what a fleet
        # with churn keeps is one flag per host that ever left, not every roster it ever saw
        _, ids = self.rosters.pop(h, (0, frozenset()))
        self._unlist(h, ids)

    def _unlist(self, h: str, ids) -> None:
        """``ids`` are no longer listed by host ``h``: tell whom it concerns."""
        for src in ids:
            hs = self.hosts_of.get(src)
            if hs is not None:
                hs.discard(h)
                if not hs:
                    del self.hosts_of[src]
            self._recompute(src)

    def _ask_roster(self, h: str) -> None:
        import zenoh

        post, mono = self.worker.post, time.monotonic

        def on_reply(reply):
            ok = reply.ok
            if ok is not None:
                post(self._on_roster, ok.payload.to_bytes(), mono(), str(ok.key_expr))
        try:
            self.session.get(keyexpr.host_roster(self.fleet, h), zenoh.handlers.Callback(on_reply, indirect=False),
                             timeout=10.0)
            self.count("roster_gets")
        except Exception:
            self.count("tx_error")

    def _on_roster(self, raw: bytes, t_arr: float, key: str) -> None:
        h = keyexpr.host_of(key, self.fleet, "roster")
        try:
            host, ids, n, grant = wire.decode_roster(raw)
        except Drop as e:
            self._dropped("roster", e.reason, key, str(e))
            return
        if host != h:
            self._dropped("roster", "host_mismatch", key)
            return
        if h == self.host:
            return   # our own put, already applied
        if self.keyring is not None:
            allowed = self._grant_of(h, grant, key)
            if allowed is None:
                return
            refused = [i for i in ids if i not in allowed]
            if refused:
                n_ref = self.counters.get("roster_claims_refused", 0) + len(refused)
                self.counters["roster_claims_refused"] = n_ref
                if n_ref <= 10 * len(refused) or n_ref % 1000 < len(refused):
                    log.warning("host %s: roster of host %s claims %d agents its grant does not name (e.g. %s): refused",
                                self.host, h, len(refused), refused[0])
                ids = [i for i in ids if i in allowed]
        self.count("rx_rosters")
        self._apply_roster(h, n, ids)

    def _grant_of(self, h: str, grant: bytes | None, key: str) -> frozenset[str] | None:
        """The ids host ``h`` may speak for, from the grant of its roster (None: dropped, counted)."""
        from .grants import GrantError, verify_grant

        if grant is None:
            self._dropped("roster", "grant_missing", key)
            return None
        ids = self._grants_seen.get(grant)
        if ids is None:
            try:
                ids = verify_grant(grant, self.keyring, self.fleet, h)
            except GrantError as e:
                self._dropped("roster", f"grant_{e.reason}", key, str(e))
                return None
            if len(self._grants_seen) > 4096:
                self._grants_seen.clear()
            self._grants_seen[grant] = ids
        if self.granted.get(h) != ids:
            self.granted[h] = ids
            self.count("grants_verified")
        return ids

    def _apply_roster(self, h: str, n: int, ids: list[str]) -> None:
        old_n, old = self.rosters.get(h, (-1, frozenset()))
        if n <= old_n:
            self.count("roster_stale")
            return
        new = frozenset(ids)
        self.rosters[h] = (n, new)
        self._unlist(h, old - new)
        for src in new - old:
            self.hosts_of.setdefault(src, set()).add(h)
            self._recompute(src)

    def _recompute(self, src: str) -> None:
        """``src`` is present while a host whose token is present lists it; tell its listeners."""
        now = any(self.host_state.get(h) for h in self.hosts_of.get(src, ()))
        if now == (src in self.present):
            return
        if now:
            self.present.add(src)
        else:
            self.present.discard(src)
        for li in self.listeners.get(src, ()):
            li.agent._on_alive(src, now)

