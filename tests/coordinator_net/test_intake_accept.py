"""The intake's ``accept`` filter over a real Zenoh session (the emulated hosts' observer).

With one client session per host, the observer takes each agent's tokens, telemetry and hellos
only from its own host's session. The agent is read from the key through ``keys.agent_of``. When
telemetry moved to ``telemetry/<id>``, a positional read of the id (``split("/")[-2]``, right for
the old ``agent/<id>/telemetry``) took the last part of the new key instead of the id. The filter
then refused every frame, and the hosts' checkers found no telemetry at all.
"""

from __future__ import annotations

import queue
import time

from coordinator.intake import Intake
from edge_agent import wire
from tclbase import keyexpr
from tclbase.zsession import close_session, open_session, zenoh_config

FLEET = "acc"


def tm(agent: str) -> bytes:
    return wire.encode_telemetry({
        "src": agent, "ts": 1.7e9, "t": 1.0, "s": 1, "T": 25.0, "f": 0.003, "fnat": 0.003, "P": 1.0, "mode": "desync",
        "alpha": 0.5, "slot": 0, "guard": 0, "ovr": 0, "cons": {"y": 0.003, "z": 1.0, "r": 1, "D": 2, "est": 0.003},
        "cnt": {}, "duty": 0.5, "dnat": 0.5, "Prated": 1.66, "lock": 0, "offer": [0.0, 0.0], "E": 0.0})


def test_accept_takes_only_the_accepted_agents_telemetry_and_hellos():
    s = open_session(lambda: zenoh_config(mode="peer"))
    intake = Intake(FLEET)
    decls = intake.subscribe(s, accept=lambda a: a in ("a1", "a3"))
    try:
        time.sleep(0.3)
        for a in ("a1", "a2", "a3"):
            s.put(keyexpr.telemetry(FLEET, a), tm(a))
            s.put(keyexpr.hello(FLEET, a), wire.encode_hello(a, 1.7e9, 0.003, 0.5, 2.0, [], "t"))
        s.put(keyexpr.telemetry("other", "a1"), tm("a1"))      # another fleet's key: not subscribed
        got: list[tuple] = []
        end = time.monotonic() + 5.0
        while time.monotonic() < end:   # until 0.5 s after the fourth item (a fifth would be wrong)
            if len(got) == 4:
                end = min(end, time.monotonic() + 0.5)
            try:
                got.append(intake.get(timeout=0.1))
            except queue.Empty:
                pass
    finally:
        close_session(s, decls)
    heard = sorted((ev[0], keyexpr.agent_of(ev[1], FLEET, "telemetry" if ev[0] == "tm" else "hello")) for ev in got)
    assert heard == [("hello", "a1"), ("hello", "a3"), ("tm", "a1"), ("tm", "a3")], got
