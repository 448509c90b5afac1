"""Fixtures every test folder shares (a real Zenoh router on loopback) and the marks that make the fast lane.

Each test gets the marks ``net``, ``root``, ``browser``, ``avr`` from its folder and from the fixtures it
uses, so a new test is sorted without decorating it; modules mark what those rules cannot see
(tests/README.md). ``make test-fast`` runs what carries none of them and no ``slow`` either."""

from __future__ import annotations

from pathlib import Path

import pytest
from helpers.zenoh_net import LoopbackRouter

TESTS = Path(__file__).resolve().parent

# Every test of these folders opens sockets, Zenoh sessions or starts services, unless its module
# says ``pytestmark = pytest.mark.offline``.
FOLDER_MARKS: dict[str, tuple[str, ...]] = {
    "coordinator_net": ("net",),
    "dashboard": ("net",),
    "deployment": ("net",),
    "fleet": ("net",),
    "gateway": ("net",),
}

# A fixture that needs a resource marks every test using it, directly or through another fixture.
FIXTURE_MARKS: dict[str, tuple[str, ...]] = {
    "router": ("net",),
    "fresh_router": ("net",),
    "worker_factory": ("net",),
    "broker": ("net",),
    "toolchain": ("avr",),
}


@pytest.fixture(scope="module")
def router():
    """A Zenoh router on a free loopback port, shared by the tests of one module; yields its endpoint."""
    with LoopbackRouter() as r:
        yield r.endpoint


@pytest.fixture
def fresh_router():
    """A Zenoh router of this test alone on a free loopback port; yields its endpoint."""
    with LoopbackRouter() as r:
        yield r.endpoint


@pytest.hookimpl(tryfirst=True)   # before ``-m`` deselects by these marks
def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        try:
            rel = item.path.relative_to(TESTS)
        except ValueError:      # collected from outside tests/: only its fixtures say what it needs
            rel = Path(item.path.name)
        marks = set(FOLDER_MARKS.get(rel.parts[0], ())) if len(rel.parts) > 1 else set()
        if item.get_closest_marker("offline") is not None:
            marks.clear()
        for name in getattr(item, "fixturenames", ()):
            marks.update(FIXTURE_MARKS.get(name, ()))
        for m in sorted(marks):
            if item.get_closest_marker(m) is None:
                item.add_marker(m)
