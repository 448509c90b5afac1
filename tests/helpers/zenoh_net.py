"""Loopback networking for the tests: free ports and a real Zenoh router opened in this process.

The fixtures of ``tests/conftest.py`` (``router``, ``fresh_router``) build on :class:`LoopbackRouter`;
tests that manage a router themselves use the class directly."""

from __future__ import annotations

import socket
from collections.abc import Callable

import zenoh

from tclbase.zsession import open_session, zenoh_config

# A worker of per-agent sessions opens one session per agent: the agent tests run hundreds of them
# against one router, past Zenoh's default cap of 1000 sessions.
MAX_SESSIONS = 4000


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port free on ``host`` right now (the OS picks it; a later bind may still race)."""
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def loopback_endpoint() -> str:
    """A Zenoh TCP endpoint on a free loopback port."""
    return f"tcp/127.0.0.1:{free_port()}"


def router_factory(endpoint: str) -> Callable[[], zenoh.Config]:
    """The config of a router listening on ``endpoint`` (a factory, as ``open_session`` takes it)."""
    def cfg() -> zenoh.Config:
        c = zenoh_config(mode="router", listen=[endpoint])
        c.insert_json5("transport/unicast/max_sessions", str(MAX_SESSIONS))
        return c
    return cfg


def client_factory(endpoint: str) -> Callable[[], zenoh.Config]:
    """The config of a client of the router at ``endpoint`` (a factory: workers open a session per agent)."""
    return lambda: zenoh_config(mode="client", connect=[endpoint])


class LoopbackRouter:
    """A Zenoh router session on a free loopback TCP port; ``endpoint`` is where clients connect."""

    def __init__(self) -> None:
        self.endpoint = loopback_endpoint()
        self.session = open_session(router_factory(self.endpoint))

    def close(self) -> None:
        self.session.close()

    def __enter__(self) -> LoopbackRouter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
