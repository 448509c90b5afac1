"""Fixtures every test folder shares (a real Zenoh router on loopback) and the marks that make the fast lane.

Each test gets the marks ``net``, ``root``, ``browser``, ``avr`` from its folder and from the fixtures it
uses, so a new test is sorted without decorating it; modules mark what those rules cannot see
(tests/README.md). ``make test-fast`` runs what carries none of them and no ``slow`` either.

``make test`` runs in two lanes (pytest-xdist, ``-n 2 --dist loadgroup``): :func:`lane_group` puts tests
that must not run beside each other, or that share an expensive fixture, in one ``xdist_group`` (one lane
runs them one after the other), and the groups with a long test start first."""

from __future__ import annotations

import json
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


#: each test's last measured time (call + setup + teardown, s), to start the longest lane groups first;
#: ``pytest --record-durations tests/durations.json`` (tests/README.md) rewrites it
DURATIONS = TESTS / "durations.json"
#: the time assumed for a test the table does not know: a slow or root one, any other
UNKNOWN_SLOW_S, UNKNOWN_S = 30.0, 0.5


def _durations() -> dict[str, float]:
    try:
        return {str(k): float(v) for k, v in json.loads(DURATIONS.read_text())["seconds"].items()}
    except (OSError, ValueError, KeyError, TypeError, AttributeError):   # no table, or not one: marks only
        return {}


def _lanes(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Under pytest-xdist: mark each item's lane group, and start the longest groups first — by the
    measured times of :data:`DURATIONS` (a lane that takes a 150-s group last runs on alone), a test
    it does not know taking 30 s if ``slow`` or ``root``, else 0.5 s. Items keep their order within a
    group; the order is the same in every process (xdist compares the collections)."""
    if not (getattr(config.option, "numprocesses", None) or hasattr(config, "workerinput")):   # controller, workers
        return
    table = _durations()
    groups, est, first = {}, {}, {}
    for n, item in enumerate(items):
        g = lane_group(item)
        if g is not None:
            item.add_marker(pytest.mark.xdist_group(g))
        key = groups[item] = g or item.nodeid
        long_ = item.get_closest_marker("slow") or item.get_closest_marker("root")
        est[key] = est.get(key, 0.0) + table.get(item.nodeid, UNKNOWN_SLOW_S if long_ else UNKNOWN_S)
        first.setdefault(key, n)
    items.sort(key=lambda i: (-round(est[groups[i]], 1), first[groups[i]]))


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--record-durations", metavar="PATH", default=None,
                     help="write each test's time (setup + call + teardown, s) to PATH as JSON, the table "
                          "tests/conftest.py orders the lanes by (tests/durations.json)")


_recorded: dict[str, float] = {}


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    """Sums each test's phases (on the controller too: xdist forwards the workers' reports)."""
    _recorded[report.nodeid] = _recorded.get(report.nodeid, 0.0) + float(report.duration)


def pytest_sessionfinish(session: pytest.Session) -> None:
    path = session.config.getoption("--record-durations")
    if not path or hasattr(session.config, "workerinput") or not _recorded:   # the controller writes it
        return
    doc = {"about": "each test's time (s) in the run that wrote it: tests/conftest.py starts the longest "
                    "lane groups first by it; rewrite with pytest --record-durations tests/durations.json",
           "seconds": {k: round(v, 2) for k, v in sorted(_recorded.items())}}
    tmp = Path(path).with_suffix(".tmp")
    tmp.write_text(json.dumps(doc, indent=0) + "\n")
    tmp.replace(path)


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
