"""Fixtures for the agent tests: a real Zenoh router on loopback, workers cleaned up after use."""

from __future__ import annotations

import pytest
from agent_helpers import client_factory, free_port, router_factory

from edge_agent.worker import Worker
from tclbase.zsession import open_session


@pytest.fixture(scope="module")
def router():
    """A Zenoh router opened from Python on a free loopback port; yields its endpoint."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    r = open_session(router_factory(ep))
    yield ep
    r.close()


@pytest.fixture
def worker_factory():
    made: list[Worker] = []

    def make(endpoint: str, session_mode: str = "per_agent") -> Worker:
        w = Worker(client_factory(endpoint), session_mode=session_mode).start()
        made.append(w)
        return w
    yield make
    for w in made:
        w.stop()
