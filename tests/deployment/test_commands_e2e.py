"""Signed commands end to end: coordinator → TLS router (ACL) → real agents verifying with the
installed public key. Good commands apply; wrong key, replay and expiry are rejected and leave
the agents' state as it was."""

from __future__ import annotations

import time

import pytest

from edge_agent.config import AgentConfig
from edge_agent.envelope import CommandSigner
from edge_agent.fleetkeys import generate_key
from edge_agent.worker import Worker
from tclbase import keyexpr

from .conftest import FLEET, wait_for

IDS = ["h0", "h1", "h2"]


@pytest.fixture(scope="module")
def agents(fleet):
    w = Worker(lambda: fleet.zconfig("worker-w1"), session_mode="per_agent").start()
    ags = [w.add_agent(AgentConfig(id=i, fleet=FLEET, neighbours=[j for j in IDS if j != i], f=0.003, d=0.45,
                                   command_key_file=str(fleet.pub_key))) for i in IDS]
    co = fleet.open("coordinator")
    time.sleep(1.0)
    yield ags, co
    co.close()
    w.stop()


def body(alpha: float, mode: str = "desync") -> dict:
    return {"epoch": time.time(), "speedup": 10.0, "alpha": alpha, "mode": mode, "n": len(IDS),
            "slots": {i: k for k, i in enumerate(IDS)}}


def counts(ags, key: str) -> list[int]:
    return [a.counters.get(key, 0) for a in ags]


def test_commands_end_to_end(fleet, agents):
    ags, co = agents
    signer = CommandSigner(fleet.cmd_key, None, FLEET)
    good = signer.sign(body(0.5), ttl=60)
    co.put(keyexpr.cmd_state(FLEET), good)
    assert wait_for(lambda: counts(ags, "cmd_applied") == [1, 1, 1], 5.0), [a.counters for a in ags]
    assert [a.alpha for a in ags] == [0.5] * 3 and [a.slot for a in ags] == [0, 1, 2]
    state = [(a.alpha, a.mode, a.slot, a.cmd_seq) for a in ags]

    attacks = {
        # same kid, another key: the signature does not verify
        "bad_signature": CommandSigner(generate_key("ed25519", kid=fleet.cmd_key.kid), None, FLEET).sign(body(2.0), 60),
        # a key the agents do not know
        "unknown_key": CommandSigner(generate_key("ed25519", kid="rogue"), None, FLEET).sign(body(2.0), 60),
        # the very bytes accepted above, published again
        "replayed": good,
        # validly signed, but expired 60 s ago
        "expired": signer.sign(body(2.0), ttl=10, now=time.time() - 70),
    }
    for reason, raw in attacks.items():
        co.put(keyexpr.cmd_state(FLEET), raw)
        assert wait_for(lambda r=reason: counts(ags, f"cmd_rejected_{r}") == [1, 1, 1], 5.0), \
            (reason, [a.counters for a in ags])
    assert [(a.alpha, a.mode, a.slot, a.cmd_seq) for a in ags] == state
    assert counts(ags, "cmd_applied") == [1, 1, 1]
    # and a fresh good command still applies afterwards
    co.put(keyexpr.cmd_state(FLEET), signer.sign(body(1.0), ttl=60))
    assert wait_for(lambda: [a.alpha for a in ags] == [1.0] * 3, 5.0)
