"""Coordinator commands reach the agent only through edge_agent.verifier, over real Zenoh.

The joining agent fetches the command in force from the ``cmd/current`` queryable, then obeys
``cmd/state`` puts; forged, replayed and foreign-fleet commands are rejected and counted without
changing anything; when the last valid command expires the agent falls back to its thermostat.
Telemetry, read by a subscriber as the coordinator would, reflects all of it.
"""

from __future__ import annotations

import math
import time

import pytest
import zenoh
from agent_helpers import wait_for
from helpers.zenoh_net import client_factory

from edge_agent import wire
from edge_agent.config import AgentConfig
from edge_agent.envelope import CommandSigner
from tclbase import keyexpr
from tclbase.zsession import open_session

FLEET = "cmdt"
KEY = bytes(range(1, 33))


@pytest.mark.timeout(90)
def test_commands_current_state_rejections_expiry(router, worker_factory):
    zs = open_session(client_factory(router))
    signer = CommandSigner(KEY, "k1", FLEET)
    epoch = time.time() - 5.0
    body = {"epoch": epoch, "speedup": 50.0, "alpha": math.pi / 3, "mode": "desync", "n": 3,
            "slots": {"ag": 2, "other": 1}}
    current = signer.sign(body, ttl=60.0)

    def serve(query):
        query.reply(keyexpr.cmd_current(FLEET), current)
    qbl = zs.declare_queryable(keyexpr.cmd_current(FLEET), zenoh.handlers.Callback(serve, indirect=False))
    tms: list[dict] = []
    bad_tm = []

    def on_tm(sample):
        try:
            tms.append(wire.decode_telemetry(sample.payload.to_bytes()))
        except wire.Drop as e:
            bad_tm.append(e)
    tsub = zs.declare_subscriber(keyexpr.telemetry_all(FLEET), zenoh.handlers.Callback(on_tm, indirect=False))
    try:
        w = worker_factory(router, "shared")
        a = w.add_agent(AgentConfig(id="ag", fleet=FLEET, neighbours=[], command_key=KEY, command_kid="k1",
                                    initial_mode="free", speedup=10.0, telemetry_hz=10.0))
        assert wait_for(lambda: a.counters.get("cmd_applied", 0) == 1, 10.0), a.counters
        assert (a.mode, a.alpha, a.slot, a.clock.epoch, a.clock.speedup) == ("desync", math.pi / 3, 2, epoch, 50.0)
        ticks = a.counters.get("ticks", 0)
        assert wait_for(lambda: a.counters.get("ticks", 0) > ticks + 2, 10.0)  # the law runs on the new clock
        state = lambda: (a.mode, a.alpha, a.slot, a.clock.epoch, a.clock.speedup, a.cmd_seq)  # noqa: E731
        s0 = state()

        pub = lambda raw: zs.put(keyexpr.cmd_state(FLEET), raw)  # noqa: E731
        forged = CommandSigner(bytes(32), "k1", FLEET).sign({**body, "alpha": 1.0}, ttl=60.0)
        foreign = CommandSigner(KEY, "k1", "otherfleet").sign({**body, "alpha": 1.0}, ttl=60.0)
        for raw in (forged, foreign, current, b"\x00garbage"):   # current again: a replay
            pub(raw)
        assert wait_for(lambda: a.counters.get("cmd_rx", 0) >= 5, 10.0)
        time.sleep(0.2)
        c = a.counters
        assert c.get("cmd_rejected_bad_signature") == 1 and c.get("cmd_rejected_wrong_fleet") == 1
        assert c.get("cmd_rejected_replayed") == 1 and c.get("cmd_rejected_malformed") == 1
        assert state() == s0

        # a valid short-lived command: applied, then expiry → local thermostat (comfort first)
        pub(signer.sign({**body, "mode": "sync", "alpha": 0.0, "slots": {}}, ttl=1.5))
        assert wait_for(lambda: a.counters.get("cmd_applied", 0) == 2, 10.0)
        assert a.mode == "sync" and a.slot == 0
        assert wait_for(lambda: a.mode == "thermostat", 10.0)
        assert a.counters.get("cmd_expired") == 1
        assert wait_for(lambda: tms[-1]["mode"] == "thermostat", 5.0)
        last = tms[-1]
        assert last["cnt"]["cmd_rejected_bad_signature"] == 1 and last["src"] == "ag"
        assert last["P"] == last["s"] * 1.66
        assert not bad_tm
    finally:
        tsub.undeclare()
        qbl.undeclare()
        zs.close()


def test_command_path_is_the_auth_verifier():
    """Without a key the agent obeys nothing (and says so in its counters)."""
    from edge_agent.agent import Agent
    from edge_agent.worker import Worker

    # the command path needs no network: a worker that never opens a session, an agent never started
    a = Agent(AgentConfig(id="nokey", initial_mode="free"), Worker(lambda: None), session=None)
    assert (a.mode, a.alpha, a.slot) == ("free", 0.0, 0)   # before any command
    raw = CommandSigner(KEY, "k1", "default").sign({"epoch": 0.0, "speedup": 1.0, "alpha": 0.1, "mode": "desync",
                                                   "n": 1, "slots": {}}, ttl=10)
    assert a.handle_command(raw, time.time()) is False
    assert a.counters["cmd_rejected_no_key"] == 1 and a.mode == "free"
    a.cfg.command_key, a.cfg.command_kid = KEY, "k1"
    assert a.handle_command(raw, time.time()) is True and a.mode == "desync" and a.alpha == 0.1


@pytest.mark.timeout(60)
def test_resigned_command_keeps_the_ticks_a_late_agent_owes(router, worker_factory):
    """A coordinator re-signs its command every few seconds. An agent running late (its
    scheduler stalled) must still run every control tick it owes when such a command arrives:
    only a real clock change re-aims the next tick. Dropped ticks are energy the TCL never drew
    (the live regulation response dipped by up to 2x capacity when they were dropped)."""
    signer = CommandSigner(KEY, "k1", FLEET)
    epoch = time.time() - 5.0
    body = {"epoch": epoch, "speedup": 500.0, "alpha": 0.5, "mode": "desync", "n": 2, "slots": {"late": 1}}
    w = worker_factory(router, "shared")
    a = w.add_agent(AgentConfig(id="late", fleet=FLEET, neighbours=[], command_key=KEY, command_kid="k1",
                                initial_mode="free", speedup=10.0, telemetry_hz=2.0))
    w.post(a.handle_command, signer.sign(body, ttl=60.0), time.time())
    assert wait_for(lambda: a.counters.get("cmd_applied", 0) == 1, 10.0), a.counters
    assert a.counters.get("clock_reset") == 1          # the first command moved the clock
    assert wait_for(lambda: a.counters.get("ticks", 0) > 5, 10.0)
    seen: dict = {}

    def stall_then_resign():
        seen["ticks"], seen["next"] = a.counters["ticks"], a.next_tick
        time.sleep(0.6)                                # 300 fleet s late: ~30 control ticks (h = 10 s) owed
        a.handle_command(signer.sign(body, ttl=60.0), time.time())
    w.post(stall_then_resign)
    assert wait_for(lambda: a.counters.get("cmd_applied", 0) == 2, 10.0)
    time.sleep(0.5)
    done = {}

    def read():
        done["ticks"], done["next"] = a.counters["ticks"], a.next_tick
    w.post(read)
    assert wait_for(lambda: "ticks" in done, 5.0)
    ran, scheduled = done["ticks"] - seen["ticks"], done["next"] - seen["next"]
    assert scheduled >= 40                             # 1.1 s wall = 550 fleet s
    assert ran == scheduled, (ran, scheduled)          # every tick scheduled ran: none dropped
    assert a.counters.get("clock_reset") == 1 and not a.counters.get("ticks_skipped")
