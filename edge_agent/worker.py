"""A worker process runs one or many agents: their Zenoh sessions, one scheduler thread
(:mod:`edge_agent.scheduler`) and the subscriptions they share (:mod:`edge_agent.fanout`).

Sessions. ``session_mode = "shared"``: all agents of the worker use one session (deliveries
between them stay inside the process); ``"per_agent"``: each agent opens its own session, so each
is a separate Zenoh node. Session opens are paced and retried (a burst of opens against one
router fails some of them: Zenoh accepts ``transport/unicast/accept_pending`` handshakes at a time,
100 by default, and a router refuses sessions beyond ``max_sessions``; ``benchmarks/bench_zenoh_limits.py``).

Transports. With ``transport = "host"`` the agents of a shared session gossip and announce their
membership per worker (:mod:`edge_agent.host_transport`); the worker is then a *host* of that
transport, named by ``host_name``.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

from tclbase.zsession import open_session

from .fanout import SubscriptionFanout
from .scheduler import Scheduler

SESSION_MODES = ("shared", "per_agent")
TRANSPORTS = ("agent", "host")   # per-agent keys, or per-host keys on a shared session (edge_agent.host_transport)


class Worker(Scheduler, SubscriptionFanout):
    """Scheduler and sessions for a set of agents in this process.

    Parameters
    ----------
    config_factory : callable
        Returns a fresh ``zenoh.Config`` (see :func:`tclbase.zsession.zenoh_config`).
    session_mode : ``"shared"`` or ``"per_agent"``
    open_pace_s : float
        Pause between two session opens.
    transport : ``"agent"`` or ``"host"``
        How the worker's agents gossip and learn their neighbours' membership: each on its own keys
        (``"agent"``, PROTOCOL.md §1), or per host on the shared session (``"host"``,
        :mod:`edge_agent.host_transport`: a few declarations per worker instead of thousands).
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
        Scheduler.__init__(self)
        SubscriptionFanout.__init__(self)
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
        self.epoch = time.time()   # default fleet-clock zero of the agents it runs
        self._seq_stores: dict[str, Any] = {}
        self._auth_caches: dict[tuple, Any] = {}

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
        """The :class:`edge_agent.host_transport.HostLink` of ``fleet`` on ``session`` (made on first use)."""
        from .host_transport import HostLink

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

    def stop(self) -> None:
        """Stop the scheduler, then leave: undeclare every agent and close the sessions.

        The scheduler goes first so nothing runs against entities being undeclared; sessions are
        closed from a few threads at once (closing thousands one by one takes minutes)."""
        self._stop_thread()
        agents = list(self.agents.values())
        self.agents.clear()
        for a in agents:
            a.closed = True   # closing the sessions below undeclares their entities at once
        sessions, self._sessions, self._shared = list(self._sessions), [], None
        for link in list(self._links.values()):
            link.flush()
        self._links.clear()           # their entities go with the session
        self._drop_subscriptions()    # undeclared with their sessions below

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

