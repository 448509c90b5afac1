"""The MQTT gateway's Zenoh principal behind a real TLS router with the deploy ACL: it reads the
fleet (telemetry, liveliness), may ask only the coordinator's request queryable, and can put nothing."""

from __future__ import annotations

import time

import pytest
import zenoh

from tclbase import keyexpr

from .conftest import FLEET, wait_for

F = FLEET


@pytest.fixture(scope="module")
def sessions(fleet):
    names = ["gateway-ha", "coordinator", "agent-a1", "agent-a2", "agent-x"]
    ss = {n: fleet.open(n) for n in names}
    yield ss
    for s in ss.values():
        s.close()


def _replies(session, key):
    return [r.ok.payload.to_bytes() for r in session.get(key, payload=b"req", timeout=2.0) if r.ok is not None]


def test_the_gateway_reads_the_fleet_and_puts_nothing(fleet, sessions):
    gw, a1, a2, co = sessions["gateway-ha"], sessions["agent-a1"], sessions["agent-a2"], sessions["coordinator"]
    heard: list[bytes] = []
    sub = gw.declare_subscriber(keyexpr.telemetry_all(F), zenoh.handlers.Callback(
        lambda s: heard.append(s.payload.to_bytes()), indirect=False))
    cmd_seen: list[bytes] = []
    tm_seen: list[bytes] = []
    p1 = a2.declare_subscriber(keyexpr.cmd_state(F), zenoh.handlers.Callback(
        lambda s: cmd_seen.append(s.payload.to_bytes()), indirect=False))
    p2 = co.declare_subscriber(keyexpr.telemetry_all(F), zenoh.handlers.Callback(
        lambda s: tm_seen.append(s.payload.to_bytes()), indirect=False))
    token = a1.liveliness().declare_token(keyexpr.alive(F, "a1"))
    try:
        time.sleep(0.5)
        a1.put(keyexpr.telemetry(F, "a1"), b"a1-tm")
        assert wait_for(lambda: b"a1-tm" in heard, 5.0)
        alive = [str(r.ok.key_expr) for r in gw.liveliness().get(keyexpr.alive_all(F), timeout=2.0) if r.ok]
        assert keyexpr.alive(F, "a1") in alive
        gw.put(keyexpr.cmd_state(F), b"gw-cmd")           # the command key: coordinator only
        gw.put(keyexpr.telemetry(F, "a1"), b"gw-tm")      # no device's telemetry either
        co.put(keyexpr.cmd_state(F), b"coord-cmd")        # positive control
        assert wait_for(lambda: b"coord-cmd" in cmd_seen, 5.0)
        time.sleep(0.5)
        assert b"gw-cmd" not in cmd_seen and b"gw-tm" not in tm_seen
    finally:
        token.undeclare()
        for d in (sub, p1, p2):
            d.undeclare()


def test_only_the_gateway_reaches_only_the_coordinators_request_queryable(fleet, sessions):
    gw, co, x, a2 = sessions["gateway-ha"], sessions["coordinator"], sessions["agent-x"], sessions["agent-a2"]
    key = keyexpr.coord_request(F)
    q_ok = co.declare_queryable(key, lambda q: q.reply(key, b"coordinator"))
    q_bad = x.declare_queryable(key, lambda q: q.reply(key, b"rogue"))   # an agent may not serve it
    try:
        time.sleep(0.5)
        assert _replies(gw, key) == [b"coordinator"]
        assert _replies(a2, key) == []                 # an agent may not ask it either
        assert _replies(gw, keyexpr.cmd_current(F)) == []  # the gateway has no business there
    finally:
        q_ok.undeclare()
        q_bad.undeclare()
