"""The host transport: the agents of one shared-session worker (a *host*) gossip and announce
themselves per host, not per agent.

Why. With the agent transport every agent declares its own keys: a worker of 1,000 agents
declares ~5,000 subscribers (its agents' neighbours' gossip keys and ctl keys), and watches every
agent's liveliness token to learn when a neighbour leaves. A Zenoh router matches each new
declaration against every existing one, and a session taking in N liveliness tokens spends time
growing as N² (zenoh 1.10; ``benchmarks/bench_bringup.py``, docs/benchmarks.md "Fleet bring-up": 10 sessions
watching 10,000 tokens 115 s, one session 5.6 s). The host transport keeps a worker's declarations
constant in the number of agents it hosts:

=====================================================  =========  =====================================
key expression                                         kind       what
=====================================================  =========  =====================================
``tclfleet/<fleet>/host/<host>/gossip``                ``gb``     the gossip frames the host's agents
                                                                  sent within one batching window
``tclfleet/<fleet>/host/<host>/roster``                ``roster`` the agents the host carries: put on
                                                                  change, and served by its queryable
``tclfleet/<fleet>/host/<host>/alive``                 token      the host's liveliness
``tclfleet/<fleet>/agent/*/ctl``                       ``ctl``    one wildcard subscriber; each frame
                                                                  goes to the agent its key names
=====================================================  =========  =====================================

Every host subscribes ``host/*/gossip`` and keeps the frames its agents listen to (a batch is
decoded once and only the frames of listened-to senders are decoded further), so each frame still
goes from one agent to its neighbours, sender id inside and checked, through the same per-agent
fault injection and consensus as with the agent transport. Which neighbours are present follows
the hosts' rosters and tokens (:mod:`edge_agent.host_roster`). Each agent still declares its own
``alive/<id>`` token and puts its own telemetry and hello, so the coordinator, the harness and
the gateways see the fleet as with the agent transport.

The deploy ACL of this transport is at host granularity: host ``<host>`` may put
``host/<host>/*`` and declare its token, and one agent of a host can put gossip in another's name
within the host (``deploy/README.md``). What a host may say *inside* its keys is bound by its
grant (:mod:`edge_agent.host_roster`). Devices that run one agent per session keep the agent
transport and its per-agent ACL.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Any

from tclbase import keyexpr
from tclbase.schema.frames import MAX_BATCH_FRAMES

from . import wire
from .host_roster import RosterMembership
from .wire import Drop

log = logging.getLogger("edge_agent.host_transport")

BATCH_WINDOW_S = 0.05   # a frame waits at most this long for others to share its put


class _Listening:
    """One agent listening to one sender through the link (``undeclare()`` ends it)."""

    __slots__ = ("link", "agent", "src", "handler")

    def __init__(self, link: HostLink, agent: Any, src: str, handler: Callable) -> None:
        self.link, self.agent, self.src, self.handler = link, agent, src, handler

    def undeclare(self) -> None:
        self.link.worker.post(self.link._unlisten, self)


class _BatchPut:
    """What an agent of the host transport puts its gossip through (``put(frame)``)."""

    __slots__ = ("link", "src")

    def __init__(self, link: HostLink, src: str) -> None:
        self.link, self.src = link, src

    def put(self, frame: bytes) -> None:
        self.link.gossip_put(self.src, frame)

    def undeclare(self) -> None:
        pass


class HostLink(RosterMembership):
    """The host transport of one fleet on a worker's shared session.

    Parameters
    ----------
    worker : edge_agent.worker.Worker
        Its scheduler (every method below but the Zenoh callbacks runs on the scheduler thread)
        and subscriptions.
    session
        The worker's shared Zenoh session.
    fleet, host : str
        The fleet, and this host's name (unique in the fleet: the harness names its workers).
    best_effort : bool
        Put batches best-effort (a declared publisher: only a publisher carries a reliability).
    window_s : float
        Batching window, s.
    grant : bytes, optional
        This host's grant (:func:`edge_agent.grants.sign_grant`), sent with its roster.
    keyring : dict, optional
        ``{kid: FleetKey}`` verifying other hosts' grants; without it membership is not
        authenticated (every host may list any id: a warning at start).
    """

    def __init__(self, worker: Any, session: Any, fleet: str, host: str, best_effort: bool = False,
                 window_s: float = BATCH_WINDOW_S, grant: bytes | None = None,
                 keyring: dict | None = None) -> None:
        import zenoh

        from .agent import KeyPut

        self.worker, self.session, self.fleet, self.host = worker, session, fleet, keyexpr.check_name(host, "host")
        self.window_s = window_s
        self.grant, self.keyring = grant, keyring
        self.granted: dict[str, frozenset[str]] = {}             # host -> the ids its verified grant names
        self._grants_seen: dict[bytes, frozenset[str]] = {}      # grant bytes -> ids (verified once)
        if keyring is None:
            log.warning("host %s: host transport without grants: any host may speak for any agent id", host)
        elif grant is not None:
            from .grants import GrantError, verify_grant
            try:
                self.granted[self.host] = verify_grant(grant, keyring, fleet, self.host)
            except GrantError as e:
                raise ValueError(f"host {host}: its own grant does not verify ({e})") from None
        self.counters: dict[str, int] = {}
        self.listeners: dict[str, tuple[_Listening, ...]] = {}   # sender id -> agents listening
        self.ctl_handlers: dict[str, Callable] = {}              # hosted agent id -> its ctl handler
        self.members: set[str] = set()                           # agents this host carries
        self.host_state: dict[str, bool] = {}                    # host -> its token present
        self.rosters: dict[str, tuple[int, frozenset[str]]] = {}  # host -> (n, ids)
        self.hosts_of: dict[str, set[str]] = {}                  # sender id -> hosts listing it
        self.present: set[str] = set()                           # listed by a live host
        self._outbox: list[tuple[str, bytes]] = []
        self._roster_n = 0
        self._roster_frame: bytes | None = None                  # replied by the queryable
        self._roster_due = False
        self._token = None
        f = fleet
        self._decls: list[Any] = []
        if best_effort:
            self._pub = session.declare_publisher(keyexpr.host_gossip(f, host), reliability=zenoh.Reliability.BEST_EFFORT)
        else:
            self._pub = KeyPut(session, keyexpr.host_gossip(f, host), block=True)   # a worker's gossip: never dropped unseen
        self._decls.append(self._pub)
        # subscriptions first, token last: a host that sees ours may already be answered
        self._decls.append(worker.subscribe(session, keyexpr.host_gossip(f, "*"), self._on_batch, decode=wire.decode_batch,
                                            shed=True, keyed=True, max_items=4096, max_bytes=32 << 20))
        self._decls.append(worker.subscribe(session, keyexpr.host_roster(f, "*"), self._on_roster, keyed=True))
        self._decls.append(worker.subscribe(session, keyexpr.agent_ctl(f, "*"), self._on_ctl, keyed=True))

        def serve(query):
            frame = self._roster_frame
            if frame is not None:
                try:
                    query.reply(keyexpr.host_roster(f, self.host), frame)
                except Exception:
                    pass
        self._decls.append(session.declare_queryable(keyexpr.host_roster(f, host),
                                                     zenoh.handlers.Callback(serve, indirect=False)))
        post, PUT = worker.post, zenoh.SampleKind.PUT

        def on_host(sample):
            h = keyexpr.host_of(str(sample.key_expr), f, "alive")
            if h is not None:
                post(self._host_event, h, sample.kind == PUT)
        self._decls.append(session.liveliness().declare_subscriber(
            keyexpr.host_alive(f, "*"), zenoh.handlers.Callback(on_host, indirect=False), history=True))
        # the token and the first roster wait for the scheduler: a worker adds its agents before it
        # starts it, so its first roster lists them all (one put, not one per agent)
        worker.post(self._announce)

    # ------------------------------------------------------------------ counters
    def count(self, key: str, n: int = 1) -> None:
        self.counters[key] = self.counters.get(key, 0) + n

    # ------------------------------------------------------------------ this host's agents
    def join(self, agent_id: str, ctl_handler: Callable) -> None:
        """A hosted agent: listed in this host's roster, its ctl frames delivered to ``ctl_handler``."""
        self.members.add(agent_id)
        self.ctl_handlers[agent_id] = ctl_handler
        self._roster_changed()

    def leave(self, agent_id: str) -> None:
        self.members.discard(agent_id)
        self.ctl_handlers.pop(agent_id, None)
        self._roster_changed()

    def claim(self, ids) -> None:
        """List ``ids`` in this host's roster without hosting them: what a compromised worker does
        (the Byzantine nemesis' ``impersonate``); receivers that verify grants refuse the claim."""
        self.members.update(ids)
        self._roster_changed()

    def gossip_out(self, agent_id: str) -> _BatchPut:
        return _BatchPut(self, agent_id)

    # ------------------------------------------------------------------ gossip out
    def gossip_put(self, src: str, frame: bytes) -> None:
        self._outbox.append((src, frame))
        if len(self._outbox) >= MAX_BATCH_FRAMES:
            self.flush()
        elif len(self._outbox) == 1:
            self.worker.call_at(time.monotonic() + self.window_s, self.flush)

    def flush(self) -> None:
        """Put the frames waiting in the outbox as one batch (scheduler thread)."""
        out, self._outbox = self._outbox, []
        if not out:
            return
        try:
            self._pub.put(wire.encode_batch(self.host, out))
            self.count("tx_batches")
            self.count("tx_batch_frames", len(out))
        except Exception:
            self.count("tx_error")

    # ------------------------------------------------------------------ gossip in
    def _on_batch(self, msg: Any, t_arr: float, key: str) -> None:
        h = keyexpr.host_of(key, self.fleet, "gossip")
        if isinstance(msg, Drop):
            self._dropped("batch", msg.reason, key, str(msg))
            return
        host, frames = msg
        if host != h:
            self._dropped("batch", "host_mismatch", key)
            return
        self.count("rx_batches")
        if self.host_state.get(h) is False:
            # a batch of a host whose token vanished: its agents have left (delayed frames must
            # not bring them back); counted here, once per batch
            self.count("rx_batch_dead_host")
            return
        listeners = self.listeners
        granted = None
        if self.keyring is not None and h != self.host:
            granted = self.granted.get(h)
            if granted is None:
                self.count("drop_batch_ungranted")   # no verified grant of that host yet: nobody it may speak for
                return
        for src, raw in frames:
            if granted is not None and src not in granted:
                self.count("drop_batch_not_granted")  # an entry in the name of an agent of another host
                for li in listeners.get(src, ()):
                    li.agent.count("drop_impersonated")   # aimed at this agent: in its telemetry
                continue
            ls = listeners.get(src)
            if not ls:
                continue
            try:
                m: Any = wire.decode_gossip(raw)
            except Drop as e:   # each listener counts it under its own drop_<reason>
                m = e
            for li in ls:
                try:
                    li.handler(m, t_arr)
                except Exception:
                    self.worker._failed(li.handler)

    def _on_ctl(self, raw: bytes, t_arr: float, key: str) -> None:
        a = keyexpr.agent_of(key, self.fleet, "ctl")
        h = self.ctl_handlers.get(a) if a is not None else None
        if h is not None:   # a frame for an agent hosted elsewhere is not ours to count
            h(raw, t_arr)

    def _dropped(self, what: str, reason: str, key: str, detail: str = "") -> None:
        self.count(f"drop_{what}_{reason}")
        n = self.counters.get(f"drop_{what}", 0) + 1
        self.counters[f"drop_{what}"] = n
        if n <= 10 or n % 1000 == 0:
            log.warning("host %s dropped a %s frame on %s (%s; %d so far) %s", self.host, what, key, reason, n, detail)

    # ------------------------------------------------------------------ listeners
    def listen(self, agent: Any, src: str, handler: Callable) -> _Listening:
        """Deliver the gossip of ``src`` to ``handler(msg, t_arrival)`` (``msg``: the decoded
        frame or its :class:`~edge_agent.wire.Drop`) and its presence to ``agent._on_alive``."""
        li = _Listening(self, agent, src, handler)
        self.worker.post(self._listen, li)
        return li

    def _listen(self, li: _Listening) -> None:
        self.listeners[li.src] = self.listeners.get(li.src, ()) + (li,)
        if li.src in self.present:
            li.agent._on_alive(li.src, True)

    def _unlisten(self, li: _Listening) -> None:
        ls = tuple(x for x in self.listeners.get(li.src, ()) if x is not li)
        if ls:
            self.listeners[li.src] = ls
        else:
            self.listeners.pop(li.src, None)

    def stats(self) -> dict[str, int]:
        return {**self.counters, "hosts_live": sum(1 for v in self.host_state.values() if v),
                "present": len(self.present), "members": len(self.members)}

    def close(self) -> None:
        """Undeclare the link's entities (the session may already be closed)."""
        self.flush()
        for d in self._decls:
            try:
                d.undeclare()
            except Exception:
                pass
        self._decls.clear()
