"""10⁵ fuzzed frames at a live agent over Zenoh: no crash, state unchanged, every drop counted.

A seeded mutator derives each frame from a *valid* template (gossip from a live neighbour,
ctl, a command envelope) and applies at least one violation that the protocol defines as
invalid — wrong type, NaN/inf, out of range, unknown version or kind, missing/extra key, bad
name, oversize, truncation, trailing bytes, spoofed source, stale round or sequence, duplicate,
non-monotone running sum, wrong algorithm, unsigned or badly signed command — or is plain
random bytes. The agent's rounds and ticks are held so its state can only change through a
received frame; it is digested before and after. A final valid frame shows that the digest
does move when a frame is accepted.

The agent runs with ``[consensus.defences]`` off: with them on, a neighbour that keeps sending
frames that break the bounds (non-monotone sums, stale rounds from the future) is quarantined —
a state change by design, tested in ``tests/agent/test_byzantine.py``.
"""

from __future__ import annotations

import math
import random
import threading
import time

import msgpack
import pytest
import zenoh
from agent_helpers import wait_for
from helpers.zenoh_net import client_factory

from edge_agent import wire
from edge_agent.config import AgentConfig
from tclbase import keyexpr
from tclbase.zsession import open_session

N_FRAMES = 100_000
FLEET = "fz"
KEY = bytes(range(32))


def digest(agent) -> tuple:
    c = agent.cons
    return (c.round, c.y, c.z, c.sigma, c.tau, c.seq, tuple(sorted(c.rho.items())), tuple(sorted(c.inbox.items())),
            tuple(sorted(agent.live)), tuple(sorted(agent.gone)), tuple(agent.neighbours), repr(agent.faults.spec),
            agent.mode, agent.alpha, agent.slot, agent.clock.epoch, agent.clock.speedup, agent.clock.offset,
            agent.clock.skew, agent.cmd_seq, agent.cmd_expires, agent._ctl_seq, agent.law.T, agent.law.theta,
            agent.law.s, agent.law.guard)


def on_scheduler(worker, fn):
    """Run ``fn`` on the worker's scheduler thread and return its result (a consistent snapshot)."""
    box, done = [], threading.Event()
    worker.post(lambda: (box.append(fn()), done.set()))
    assert done.wait(10)
    return box[0]


BAD_TYPES = [None, True, False, "x", b"x", [1], {"a": 1}]
BAD_NAMES = ["", "a/b", "*", "**", "$x", "a b", "x" * 65, "é"]


class Mutator:
    def __init__(self, seed: int, round_: int, last_seq: int, last_y: float, last_z: float) -> None:
        self.rng = random.Random(seed)
        self.round, self.last_seq, self.last_y, self.last_z = round_, last_seq, last_y, last_z

    def gossip_template(self) -> dict:
        return {"k": "g", "v": 1, "src": "fzsrc", "r": self.round, "q": self.last_seq + 1 + self.rng.randrange(100),
                "m": 0, "y": self.last_y + self.rng.random(), "z": self.last_z + self.rng.random(), "ts": time.time()}

    def gossip(self) -> bytes:
        r = self.rng
        t = self.gossip_template()
        kind = r.randrange(16)
        if kind == 0:
            return r.randbytes(r.randrange(0, 300))
        if kind == 1:
            b = msgpack.packb(t)
            return b[:r.randrange(0, len(b))]
        if kind == 2:
            return msgpack.packb(t) + r.randbytes(r.randrange(1, 20))
        if kind == 3:   # wrong type in one field (int is a valid number, so never int for floats)
            k = r.choice(sorted(t))
            t[k] = r.choice(BAD_TYPES + ([1.5] if k in ("v", "r", "q", "m") else []))
            if k == "k" and t[k] is None:
                t[k] = "tm"
        elif kind == 4:   # non-finite / out of range numbers
            k = r.choice(["y", "z", "ts", "r", "q", "m"])
            t[k] = {"y": [math.nan, math.inf, -math.inf, -1.0, 1e16], "z": [math.nan, -math.inf, -0.5, 2e15],
                    "ts": [math.nan, -1.0, 1e12, math.inf], "r": [-1, 2**63], "q": [-5, 2**62 + 1],
                    "m": [2, -1, 7]}[k][r.randrange(4 if k == "ts" else 2 if k in ("r", "q") else 3)]
        elif kind == 5:   # version
            t["v"] = r.choice([0, 2, 3, 99, -1, 2**40, "1", 1.0])
        elif kind == 6:   # missing key
            del t[r.choice(sorted(t))]
        elif kind == 7:   # extra key
            t[r.choice(["x", "pad", "sig", "V"])] = r.choice([0, "x", 1.0])
        elif kind == 8:   # invalid name / spoofed (valid but different) source
            t["src"] = r.choice(BAD_NAMES + ["fz", "other", "fzsrc2"])
        elif kind == 9:   # oversize
            t["src"] = "x" * r.randrange(300, 2000)
        elif kind == 10:  # stale round
            t["r"] = r.randrange(0, self.round) if self.round > 0 else -1
        elif kind == 11:  # duplicate / overtaken (seq not newer)
            t["q"] = r.randrange(0, self.last_seq + 1)
        elif kind == 12:  # non-monotone running sum
            t["y" if r.random() < 0.5 else "z"] = r.uniform(0, min(self.last_y, self.last_z)) * 0.99
        elif kind == 13:  # wrong algorithm (Laplace frame to a ratio agent)
            t["m"], t["z"], t["y"] = 1, 1.0, 0.003
        elif kind == 14:  # not a map at all / unknown kind
            return msgpack.packb(r.choice([[1, 2, 3], 17, "g", None, 1.5, {"k": "hello", "v": 1},
                                           {"k": "zz", "v": 1}, list(range(5000))]))
        else:             # first byte flipped: map header no longer matches
            b = bytearray(msgpack.packb(t))
            b[0] ^= 1 << r.randrange(0, 4)
            return bytes(b)
        return msgpack.packb(t)

    def ctl(self) -> bytes:
        r = self.rng
        kind = r.randrange(6)
        if kind == 0:
            return r.randbytes(r.randrange(0, 200))
        if kind == 1:
            return wire.encode_ctl("faults", r.randrange(1, 10), faults={"default": {"drop": r.choice([1.5, -0.1,
                                                                          math.nan, "x"])}})
        if kind == 2:
            return wire.encode_ctl("faults", r.randrange(1, 10), faults={"bogus": 1})
        if kind == 3:
            return wire.encode_ctl("neighbours", r.randrange(1, 10), nbrs=[r.choice(BAD_NAMES)])
        if kind == 4:
            return wire.encode_ctl(r.choice(["reboot", "", "FAULTS"]), 1, faults={})
        return msgpack.packb({"k": "ctl", "v": r.choice([0, 2]), "op": "neighbours", "seq": 1, "nbrs": []})

    def cmd(self) -> bytes:
        r = self.rng
        payload = msgpack.packb({"kind": "cmd", "fleet": FLEET, "seq": 10**12, "issued": time.time(),
                                 "expires": time.time() + 60, "body": {"epoch": 0.0, "speedup": 1.0, "alpha": 0.5,
                                                                        "mode": "desync", "n": 2, "slots": {}}})
        kind = r.randrange(4)
        if kind == 0:
            return r.randbytes(r.randrange(0, 200))
        if kind == 1:   # unsigned
            return msgpack.packb({"v": 1, "alg": "hmac-sha256", "kid": "k1", "p": payload})
        if kind == 2:   # forged signature
            return msgpack.packb({"v": 1, "alg": "hmac-sha256", "kid": "k1", "p": payload, "sig": r.randbytes(32)})
        return msgpack.packb({"v": 1, "alg": "hmac-sha256", "kid": "nokey", "p": payload, "sig": r.randbytes(32)})


@pytest.mark.timeout(200)
def test_hundred_thousand_fuzzed_frames(router, worker_factory):
    w = worker_factory(router, "shared")
    a = w.add_agent(AgentConfig(id="target", fleet=FLEET, neighbours=["fzsrc"], command_key=KEY, command_kid="k1",
                                harness_control="open", defences={"enabled": False},
                                gossip_period_s=0.05, speedup=100.0))
    zs = open_session(client_factory(router))
    try:
        tok = zs.liveliness().declare_token(keyexpr.alive(FLEET, "fzsrc"))
        assert wait_for(lambda: "fzsrc" in a.live, 10.0)
        a.hold(True)
        pubs = {k: zs.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK)
                for k in (keyexpr.gossip(FLEET, "fzsrc"), keyexpr.agent_ctl(FLEET, "target"), keyexpr.fleet_ctl(FLEET),
                          keyexpr.cmd_state(FLEET))}
        g_pub = pubs[keyexpr.gossip(FLEET, "fzsrc")]
        rnd = on_scheduler(w, lambda: a.cons.round)
        # two valid frames so that the agent holds sums from the fuzzer (a non-trivial state)
        for q, y in ((1, 0.001), (2, 0.002)):
            g_pub.put(wire.encode_gossip("fzsrc", rnd, q, 0, y, y * 300, time.time()))
        assert wait_for(lambda: a.counters.get("gossip_accepted", 0) == 2, 10.0)
        time.sleep(0.2)
        before = on_scheduler(w, lambda: (digest(a), dict(a.counters)))
        assert before[0][0] == rnd
        m = Mutator(20261213, rnd, 2, 0.002, 0.6)
        sent = {"g": 0, "ctl": 0, "cmd": 0}
        ctl_keys = [keyexpr.agent_ctl(FLEET, "target"), keyexpr.fleet_ctl(FLEET)]
        # the worker's per-key bounds may shed frames while the fuzzer outpaces the scheduler: each
        # is counted there (Worker.key_stats), and every other frame reaches the agent
        by_kind = {"g": [keyexpr.gossip(FLEET, "fzsrc")], "ctl": ctl_keys, "cmd": [keyexpr.cmd_state(FLEET)]}
        shed0 = {k: sum(w.key_stats(x)["shed"] for x in ks) for k, ks in by_kind.items()}

        def shed(k):
            return sum(w.key_stats(x)["shed"] for x in by_kind[k]) - shed0[k]
        for i in range(N_FRAMES):
            u = m.rng.random()
            if u < 0.8:
                g_pub.put(m.gossip())
                sent["g"] += 1
            elif u < 0.9:
                pubs[ctl_keys[i % 2]].put(m.ctl())
                sent["ctl"] += 1
            else:
                pubs[keyexpr.cmd_state(FLEET)].put(m.cmd())
                sent["cmd"] += 1
        c0 = before[1]

        def received():
            c = a.counters
            return (c.get("rx_gossip", 0) - c0.get("rx_gossip", 0) + c.get("rx_ctl", 0) - c0.get("rx_ctl", 0)
                    + c.get("cmd_rx", 0) - c0.get("cmd_rx", 0))
        assert wait_for(lambda: received() + sum(map(shed, sent)) >= N_FRAMES, 90.0, poll=0.2), (received(), sent)
        after = on_scheduler(w, lambda: (digest(a), dict(a.counters)))
        c1 = after[1]
        assert w.errors == 0
        assert after[0] == before[0], "a fuzzed frame changed the agent's state"
        d = lambda k: c1.get(k, 0) - c0.get(k, 0)  # noqa: E731
        got = {k: sent[k] - shed(k) for k in sent}
        assert d("rx_gossip") == got["g"] and d("rx_ctl") == got["ctl"] and d("cmd_rx") == got["cmd"]
        assert d("rx_dropped") == got["g"] + got["ctl"], "every invalid gossip/ctl frame is counted as a drop"
        rejected = sum(v - c0.get(k, 0) for k, v in c1.items() if k.startswith("cmd_rejected_"))
        assert rejected == got["cmd"] and d("cmd_applied") == 0
        assert d("gossip_accepted") == 0
        reasons = {k[5:]: d(k) for k in c1 if k.startswith("drop_") and d(k)}
        print("drop reasons:", reasons)
        for r in ("malformed", "schema", "version", "range", "nonfinite", "size", "src_mismatch", "stale_round",
                  "stale_seq", "non_monotone", "algorithm_mismatch", "kind"):
            assert reasons.get(r, 0) > 0, f"no frame exercised {r!r}: {reasons}"
        # the agent is alive and its state does respond to a valid frame
        g_pub.put(wire.encode_gossip("fzsrc", rnd, 1000, 0, 0.01, 3.0, time.time()))
        assert wait_for(lambda: a.counters.get("gossip_accepted", 0) == 3, 10.0)
        assert on_scheduler(w, lambda: digest(a)) != before[0]
        a.hold(False)
        tx = a.counters.get("tx_gossip", 0)
        assert wait_for(lambda: a.counters.get("tx_gossip", 0) > tx + 3, 10.0)
        tok.undeclare()
    finally:
        zs.close()
