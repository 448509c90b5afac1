"""The dashboard's server bounded (issue 26), over real loopback sockets: idle connections are dropped
after the socket timeout, connections beyond the cap get 503 at once (no thread each), the token never
reaches the log, the board keeps a bounded number of events, and a dead serving thread shows."""

from __future__ import annotations

import logging
import socket
import threading
import time
import urllib.error
import urllib.request

import pytest

from tclfleet.dashboard.board import Board
from tclfleet.dashboard.server import DashboardServer
from tclfleet.fleet.procs import wait_until


def _idle(port: int, n: int) -> list[socket.socket]:
    out = []
    for _ in range(n):
        s = socket.create_connection(("127.0.0.1", port), timeout=10)
        out.append(s)
    return out


def _get(url: str, timeout: float = 5.0) -> tuple[int, bytes]:
    try:
        with urllib.request.urlopen(url, timeout=timeout) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as e:
        return e.code, e.read()


@pytest.fixture
def server():
    made = []

    def make(**kw):
        srv = DashboardServer(Board("f"), "127.0.0.1", 0, **kw).start()
        made.append(srv)
        return srv
    yield make
    for s in made:
        s.stop()


def test_idle_sockets_are_dropped_after_the_timeout(server):
    srv = server(timeout_s=2.0, max_clients=64)
    base = threading.active_count()
    socks = _idle(srv.port, 40)           # connected, never sending a request
    try:
        assert wait_until(lambda: srv.httpd.active == 40, 5)
        t0 = time.monotonic()
        for s in socks:                   # the server closes each: EOF, not a 10-s client timeout
            assert s.recv(100) == b""
        assert time.monotonic() - t0 < 6
        assert wait_until(lambda: srv.httpd.active == 0 and threading.active_count() <= base + 1, 5), \
            (srv.httpd.active, threading.active_count(), base)
    finally:
        for s in socks:
            s.close()
    assert _get(f"http://127.0.0.1:{srv.port}/healthz")[0] == 200


def test_connections_beyond_the_cap_get_503_without_a_thread(server):
    srv = server(timeout_s=30.0, max_clients=8)
    base = threading.active_count()
    socks = _idle(srv.port, 8)
    try:
        assert wait_until(lambda: srv.httpd.active == 8, 5)
        codes = [_get(f"http://127.0.0.1:{srv.port}/healthz")[0] for _ in range(20)]
        assert codes == [503] * 20
        assert srv.httpd.refused == 20 and srv.stats()["refused"] == 20
        assert threading.active_count() <= base + 8 + 1
    finally:
        for s in socks:
            s.close()
    assert wait_until(lambda: srv.httpd.active == 0, 10)
    assert _get(f"http://127.0.0.1:{srv.port}/healthz")[0] == 200


def test_the_token_is_never_logged(server, caplog):
    caplog.set_level(logging.DEBUG, logger="tclfleet.dashboard")
    srv = server()
    assert _get(srv.url)[0] == 200
    assert _get(f"http://127.0.0.1:{srv.port}/api/meta?token={srv.token}")[0] == 200
    assert _get(f"http://127.0.0.1:{srv.port}/api/meta?token=wrong-{srv.token}")[0] == 403
    assert f"dashboard on http://127.0.0.1:{srv.port}/" in caplog.text
    assert "GET /api/meta?token=***" in caplog.text          # request lines are logged, masked
    assert srv.token not in caplog.text


def test_board_events_are_bounded_and_ids_keep_counting(server):
    b = Board("f", keep_events=100)
    for i in range(1000):
        b.verdicts([{"name": f"v{i}", "passed": True, "summary": "ok"}], ts=1000.0 + i)
    assert len(b.events) == 100 and b.events_dropped == 900
    evs = b.events_since(-1)
    assert [e["id"] for e in evs] == list(range(900, 1000))
    assert [e["id"] for e in b.events_since(949)] == list(range(950, 1000))
    assert b.events_since(999) == []
    default = Board("g")
    for i in range(12_000):
        default._event("verdict", 1.0 + i, name="x")
    assert len(default.events) == 10_000


def test_a_failing_frame_is_counted_and_a_dead_serving_thread_shows(server, monkeypatch):
    srv = server(period_s=0.05)
    real = srv.board.tick
    left = {"n": 3}

    def bad():
        if left["n"]:
            left["n"] -= 1
            raise ValueError("injected bad record")
        return real()
    monkeypatch.setattr(srv.board, "tick", bad)
    assert wait_until(lambda: srv.stats()["tick_errors"] == 3 and srv.seq > 0, 5)
    assert srv.healthy()
    srv.httpd.shutdown()                  # the serving thread ends while the server is meant to run
    assert wait_until(lambda: not srv.healthy(), 5)
