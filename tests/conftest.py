"""Fixtures every test folder shares (a real Zenoh router on loopback) and the marks that make the fast lane.

Each test gets the marks ``net``, ``root``, ``browser``, ``avr`` from its folder and from the fixtures it
uses, so a new test is sorted without decorating it; modules mark what those rules cannot see
(tests/README.md). ``make test-fast`` runs what carries none of them and no ``slow`` either.

``make test`` runs in two lanes (pytest-xdist, ``-n 2 --dist loadgroup``): :func:`lane_group` puts tests
that must not run beside each other, or that share an expensive fixture, in one ``xdist_group`` (one lane
runs them one after the other), and the groups with a long test start first."""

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


# Tests that must not run beside each other share a lane (pytest-xdist ``xdist_group``), by mark:
# root: network namespaces with fixed names, nftables, another user (and test_hosts compares the
# namespaces before and after); browser: Chromium, one at a time.
EXCLUSIVE_MARKS = ("root", "browser")


def lane_group(item: pytest.Item) -> str | None:
    """The ``xdist_group`` of ``item``: its exclusive mark; else the test module, or the conftest
    folder, of a module-, package- or session-scoped fixture of the project that it uses (one lane
    sets it up once, and its tests keep their order); else ``None`` (any lane)."""
    for m in EXCLUSIVE_MARKS:
        if item.get_closest_marker(m) is not None:
            return m
    info = getattr(item, "_fixtureinfo", None)
    group = None
    for name in getattr(item, "fixturenames", ()):
        defs = info.name2fixturedefs.get(name) if info is not None else None
        if not defs or defs[-1].scope == "function" or not defs[-1].baseid:   # baseid "": pytest's or a plugin's
            continue
        if defs[-1].scope in ("session", "package"):
            return f"shared:{defs[-1].baseid}"
        group = item.nodeid.split("::")[0]
    return group


def _lanes(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Under pytest-xdist: mark each item's lane group, and start the groups holding a slow test first
    (they set the length of a two-lane run). Items keep their order within a group."""
    if not (getattr(config.option, "numprocesses", None) or hasattr(config, "workerinput")):   # controller, workers
        return
    groups = {}
    for item in items:
        g = lane_group(item)
        if g is not None:
            item.add_marker(pytest.mark.xdist_group(g))
        groups[item] = g or item.nodeid
    long_ = {groups[i] for i in items if i.get_closest_marker("slow") or i.get_closest_marker("root")}
    items.sort(key=lambda i: groups[i] not in long_)    # stable: the rest keep their order


@pytest.hookimpl(tryfirst=True)   # before ``-m`` deselects by these marks
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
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
    _lanes(config, items)
