"""Regulation signal frames reach the agent only through edge_agent.verifier, over real Zenoh.

A regulating agent applies signed frames, moves its duty channel with r, rejects (and counts)
unsigned, forged, replayed, expired and out-of-range frames without changing anything, and falls
back to its own duty (Δd = 0) when the signal expires. Its telemetry carries the duty, the
lock-out count and its energy counter.
"""

from __future__ import annotations

import math
import time

import msgpack
import pytest
import zenoh
from agent_helpers import wait_for
from helpers.zenoh_net import client_factory

from edge_agent import wire
from edge_agent.config import AgentConfig
from edge_agent.envelope import CommandSigner
from edge_agent.law import LawConfig
from tclbase import keyexpr
from tclbase.zsession import open_session

FLEET = "regt"
KEY = bytes(range(7, 39))


@pytest.mark.timeout(120)
def test_signal_frames_drive_the_duty_channel_and_bad_frames_are_rejected(router, worker_factory):
    zs = open_session(client_factory(router))
    signer = CommandSigner(KEY, "k1", FLEET)
    sig_signer = CommandSigner(KEY, "k1", FLEET)
    epoch = time.time() - 5.0
    body = {"epoch": epoch, "speedup": 50.0, "alpha": math.pi / 2, "mode": "regulate", "n": 4,
            "slots": {"rg": 0}}
    current = signer.sign(body, ttl=120.0)

    def serve(query):
        query.reply(keyexpr.cmd_current(FLEET), current)
    qbl = zs.declare_queryable(keyexpr.cmd_current(FLEET), zenoh.handlers.Callback(serve, indirect=False))
    tms: list[dict] = []
    tsub = zs.declare_subscriber(keyexpr.telemetry_all(FLEET),
                                 zenoh.handlers.Callback(lambda s: tms.append(wire.decode_telemetry(
                                     s.payload.to_bytes())), indirect=False))
    try:
        w = worker_factory(router, "shared")
        a = w.add_agent(AgentConfig(id="rg", fleet=FLEET, neighbours=[], command_key=KEY, command_kid="k1",
                                    initial_mode="free", speedup=50.0, telemetry_hz=10.0, totals=True,
                                    law=LawConfig(dt=1.0, samples_per_tick=2, arc_anchor="start")))
        assert wait_for(lambda: a.counters.get("cmd_applied", 0) == 1, 10.0), a.counters
        assert a.mode == "regulate" and a.law.cfg.min_on == 60.0   # lock-out "auto": 60 s for a real AC
        put = lambda raw: zs.put(keyexpr.cmd_signal(FLEET), raw)  # noqa: E731
        d0 = a.cfg.d
        # no signal yet: own duty
        assert wait_for(lambda: a.counters.get("reg_no_signal", 0) > 2, 10.0)
        assert abs(a.law.duty - d0) < 1e-12
        # r = +1: the duty rises (up to its flexibility), counted as applied
        put(sig_signer.sign({"r": 1.0, "cap": 0.2, "base": 0.75}, ttl=30.0, kind="sig"))
        assert wait_for(lambda: a.counters.get("sig_applied", 0) == 1, 10.0), a.counters
        assert wait_for(lambda: a.law.duty > d0 + 0.005, 10.0), (a.law.duty, d0, a.counters)
        seq = a.reg["seq"]
        before = dict(a.reg)
        # rejected, each counted, none changes the signal in force
        forged = CommandSigner(bytes(32), "k1", FLEET).sign({"r": -1.0, "cap": 0.2, "base": 0.75}, ttl=30.0,
                                                             kind="sig")
        replay_src = sig_signer.sign({"r": -1.0, "cap": 0.2, "base": 0.75}, ttl=30.0, kind="sig")
        env = msgpack.unpackb(replay_src)
        unsigned = msgpack.packb({k: v for k, v in env.items() if k != "sig"})
        as_command = signer.sign(body, ttl=30.0)                         # a command is not a signal
        expired = sig_signer.sign({"r": -1.0, "cap": 0.2, "base": 0.75}, ttl=1.0, now=time.time() - 60, kind="sig")
        for raw in (forged, unsigned, as_command, expired):
            put(raw)
        put(replay_src)
        assert wait_for(lambda: a.counters.get("sig_applied", 0) == 2, 10.0)
        put(replay_src)                                                  # replayed
        with pytest.raises(ValueError, match="body.r"):
            sig_signer.sign({"r": 1.5, "cap": 0.2, "base": 0.75}, ttl=30.0, kind="sig")
        assert wait_for(lambda: sum(v for k, v in a.counters.items() if k.startswith("sig_rejected_")) >= 5, 10.0)
        c = a.counters
        assert c["sig_rejected_bad_signature"] >= 1 and c["sig_rejected_unsigned"] >= 1
        assert c["sig_rejected_malformed"] >= 1 and c["sig_rejected_expired"] >= 1 and c["sig_rejected_replayed"] >= 1
        assert a.reg["seq"] > seq and a.reg["r"] == -1.0 and before["r"] == 1.0
        # r = -1 sheds duty below the own one
        assert wait_for(lambda: a.law.duty < d0 - 0.005, 10.0), (a.law.duty, d0)
        # the signal expires: back to the own duty, Δd = 0
        short = sig_signer.sign({"r": 1.0, "cap": 0.2, "base": 0.75}, ttl=0.5, kind="sig")
        put(short)
        assert wait_for(lambda: a.counters.get("sig_expired", 0) >= 1, 10.0)
        assert wait_for(lambda: abs(a.law.duty - d0) < 1e-12, 10.0), (a.law.duty, d0)
        tm = tms[-1]
        assert tm["mode"] == "regulate" and tm["E"] > 0 and tm["dnat"] == d0 and tm["Prated"] == a.cfg.P
        assert tm["offer"][0] >= 0.0      # a lone agent knows the fleet (itself, slot 0)
    finally:
        tsub.undeclare()
        qbl.undeclare()
        zs.close()


@pytest.mark.timeout(60)
def test_desync_agents_gossip_their_totals_before_any_signal(router, worker_factory):
    """With ``totals`` on, a desynchronised agent already joins its flexibility to the gossiped
    sums, so the fleet totals (and the offer the coordinator reads) are converged when the first
    signal frame arrives; its duty stays its own."""
    signer = CommandSigner(KEY, "k1", FLEET)
    body = {"epoch": time.time() - 5.0, "speedup": 50.0, "alpha": math.pi / 2, "mode": "desync", "n": 4,
            "slots": {"dz": 0}}
    w = worker_factory(router, "shared")
    a = w.add_agent(AgentConfig(id="dz", fleet=FLEET, neighbours=[], command_key=KEY, command_kid="k1",
                                initial_mode="free", speedup=50.0, telemetry_hz=10.0, totals=True,
                                law=LawConfig(dt=1.0, samples_per_tick=2, arc_anchor="start")))
    w.post(a.handle_command, signer.sign(body, ttl=60.0), time.time())
    assert wait_for(lambda: a.counters.get("cmd_applied", 0) == 1 and a.mode == "desync", 10.0), a.counters
    assert wait_for(lambda: a.offer()[0] > 0.0 and a.offer()[1] > 0.0, 10.0), a.offer()
    assert a.law.duty == a.cfg.d
    assert not a.counters.get("reg_ticks") and not a.counters.get("reg_no_signal")
