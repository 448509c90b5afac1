"""Fixtures for the agent tests: workers cleaned up after use (the router is tests/conftest.py's)."""

from __future__ import annotations

import pytest
from helpers.zenoh_net import client_factory

from edge_agent.worker import Worker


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
