"""Security acceptance against a real router on loopback: TLS, user/password, mutual TLS, ACL."""

from __future__ import annotations

import time

import pytest
import zenoh

from edge_agent import wire
from tclbase import keyexpr

from .conftest import FLEET, wait_for

F = FLEET


def refused(fleet, user, **over) -> tuple[bool, str]:
    t = time.monotonic()
    try:
        s = fleet.open(user, **over)
    except Exception as e:
        return True, f"{type(e).__name__} after {time.monotonic() - t:.1f} s: {str(e)[:80]}"
    s.close()
    return False, "connected"


def test_authenticated_agent_connects(fleet):
    s = fleet.open("agent-a0")
    try:
        assert s.zid() is not None
    finally:
        s.close()


@pytest.mark.parametrize("case, over", [
    ("no credentials", {"transport/auth/usrpwd": None}),
    ("wrong password", {"transport/auth/usrpwd/password": "not-the-password"}),
    ("unknown user", {"transport/auth/usrpwd/user": "agent-zz"}),
    ("no CA (WebPKI roots only)", {"transport/link/tls/root_ca_certificate": None}),
    ("no client certificate (mTLS)", {"transport/link/tls/connect_certificate": None,
                                      "transport/link/tls/connect_private_key": None,
                                      "transport/link/tls/enable_mtls": None}),
])
def test_refused(fleet, case, over):
    ok, why = refused(fleet, "agent-a0", **over)
    assert ok, f"{case}: a client was let in ({why})"


def test_plain_tcp_refused(fleet):
    """A non-TLS client on the TLS port gets no session (the router only speaks TLS)."""
    ok, why = refused(fleet, "agent-a0", **{"connect/endpoints": [f"tcp/127.0.0.1:{fleet.port}"],
                                             "transport/link/protocols": None})
    assert ok, why


def test_wrong_ca_refused(fleet, tmp_path):
    """A client trusting another CA refuses the router (no man in the middle)."""
    from tclfleet.deploy.certs import make_certs

    other = make_certs(tmp_path / "other", {}, [])
    ok, why = refused(fleet, "agent-a0", **{"transport/link/tls/root_ca_certificate": str(other["ca"].cert)})
    assert ok, why


class Probe:
    """A subscriber session recording (key, payload) of everything it receives."""

    def __init__(self, session, *kes: str) -> None:
        self.got: list[tuple[str, bytes]] = []
        self.subs = [session.declare_subscriber(k, zenoh.handlers.Callback(self._cb, indirect=False)) for k in kes]

    def _cb(self, s) -> None:
        self.got.append((str(s.key_expr), s.payload.to_bytes()))

    def payloads(self) -> set[bytes]:
        return {p for _, p in self.got}


@pytest.fixture(scope="module")
def sessions(fleet):
    names = ["agent-a0", "agent-a1", "agent-a2", "agent-x", "coordinator", "harness", "worker-w1"]
    ss = {n: fleet.open(n) for n in names}
    yield ss
    for s in ss.values():
        s.close()


def test_acl_drops_foreign_keys(fleet, sessions):
    """Raw sessions: every put on a key the principal does not own is dropped by the router;
    the permitted puts on the same keys, from their owners, arrive (positive controls)."""
    a2 = sessions["agent-a2"]
    probe = Probe(a2, keyexpr.gossip(F, "*"), keyexpr.cmd_state(F), keyexpr.agent_ctl(F, "a2"), keyexpr.fleet_ctl(F))
    # the wildcard a2 may declare does not widen what it receives: telemetry stays with the coordinator
    wide = Probe(a2, f"tclfleet/{F}/**")
    time.sleep(0.5)
    x = sessions["agent-x"]
    attacks = {
        keyexpr.gossip(F, "a0"): b"x-as-a0",           # impersonate a neighbour
        keyexpr.cmd_state(F): b"x-cmd",                # the command key: coordinator only
        keyexpr.agent_ctl(F, "a2"): b"x-ctl",          # fault injection / neighbour lists: harness only
        keyexpr.fleet_ctl(F): b"x-fleet-ctl",
        keyexpr.telemetry(F, "a1"): b"x-tm-as-a1",
        keyexpr.gossip(F, "h0"): b"x-as-h0",           # a worker-hosted agent
    }
    for k, v in attacks.items():
        x.put(k, v)
    sessions["worker-w1"].put(keyexpr.gossip(F, "a1"), b"w1-as-a1")   # a worker only for its own ids
    sessions["agent-a0"].put(keyexpr.cmd_state(F), b"a0-cmd")
    # permitted: owners on their own keys
    legit = {
        b"a0-own": ("agent-a0", keyexpr.gossip(F, "a0")),
        b"h0-own": ("worker-w1", keyexpr.gossip(F, "h0")),
        b"coord-cmd": ("coordinator", keyexpr.cmd_state(F)),
        b"harness-ctl": ("harness", keyexpr.agent_ctl(F, "a2")),
        b"harness-fleet-ctl": ("harness", keyexpr.fleet_ctl(F)),
        b"a1-tm": ("agent-a1", keyexpr.telemetry(F, "a1")),
    }
    pub = sessions["agent-a1"].declare_publisher(keyexpr.gossip(F, "a1"))   # declared publishers work too
    time.sleep(0.3)
    pub.put(b"a1-own-pub")
    for v, (who, k) in legit.items():
        sessions[who].put(k, v)
    expected = {b"a0-own", b"h0-own", b"coord-cmd", b"harness-ctl", b"harness-fleet-ctl", b"a1-own-pub"}
    assert wait_for(lambda: expected <= probe.payloads(), 5.0), probe.got
    time.sleep(0.5)   # give any leaked frame time to arrive
    leaked = probe.payloads() & (set(attacks.values()) | {b"w1-as-a1", b"a0-cmd"})
    assert not leaked, f"ACL let through {leaked}"
    assert b"a1-tm" not in wide.payloads() and b"a1-own-pub" in wide.payloads()
    pub.undeclare()


def test_acl_subjects_need_both_username_and_certificate(fleet):
    """a1's password with a0's certificate: the link authenticates, but no ACL subject matches
    (username and CN must name the same principal), so nothing it publishes goes anywhere."""
    s = fleet.open("agent-a1", **{"transport/link/tls/connect_certificate": str(fleet.etc / "certs/client-agent-a0.pem"),
                                   "transport/link/tls/connect_private_key": str(fleet.etc / "certs/client-agent-a0.key")})
    obs = fleet.open("agent-a2")
    try:
        probe = Probe(obs, keyexpr.gossip(F, "*"))
        time.sleep(0.5)
        for i in range(5):
            s.put(keyexpr.gossip(F, "a1"), b"mixed-%d" % i)
            s.put(keyexpr.gossip(F, "a0"), b"mixed-a0-%d" % i)
        time.sleep(1.0)
        assert not probe.got
    finally:
        s.close()
        obs.close()


def test_liveliness_token_only_for_own_id(fleet, sessions):
    co = sessions["coordinator"]
    x = sessions["agent-x"]
    t_bad = x.liveliness().declare_token(keyexpr.alive(F, "a0"))
    t_ok = x.liveliness().declare_token(keyexpr.alive(F, "x"))
    try:
        def alive():
            return sorted(str(r.ok.key_expr) for r in co.liveliness().get(keyexpr.alive_all(F), timeout=2.0) if r.ok)
        assert wait_for(lambda: keyexpr.alive(F, "x") in alive(), 5.0)
        assert keyexpr.alive(F, "a0") not in alive()
    finally:
        t_bad.undeclare()
        t_ok.undeclare()


def test_cmd_current_queryable_only_for_coordinator(fleet, sessions):
    """Only the coordinator may answer ``cmd/current``: a rogue queryable is never asked."""
    x, co, a0 = sessions["agent-x"], sessions["coordinator"], sessions["agent-a0"]
    q_bad = x.declare_queryable(keyexpr.cmd_current(F), lambda q: q.reply(keyexpr.cmd_current(F), b"rogue"))
    q_ok = co.declare_queryable(keyexpr.cmd_current(F), lambda q: q.reply(keyexpr.cmd_current(F), b"real"))
    try:
        time.sleep(0.5)
        got = [r.ok.payload.to_bytes() for r in a0.get(keyexpr.cmd_current(F), timeout=3.0) if r.ok]
        assert got == [b"real"]
    finally:
        q_bad.undeclare()
        q_ok.undeclare()


def test_agent_victim_state_unchanged(fleet, sessions):
    """A real agent (a1, neighbour a0) behind the router: x forges a0's gossip, a1's ctl and a
    command; a1 receives none of it (counters and state unchanged). Then the owners send the
    same kinds of frames and a1 does receive them — the counters would have moved."""
    from edge_agent.config import AgentConfig
    from edge_agent.faults import FaultSpec
    from edge_agent.worker import Worker

    w = Worker(lambda: fleet.zconfig("agent-a1"), session_mode="per_agent").start()
    try:
        a1 = w.add_agent(AgentConfig(id="a1", fleet=F, neighbours=["a0"], f=0.003, d=0.45,
                                     command_key_file=str(fleet.pub_key)))
        time.sleep(1.0)
        before = dict(a1.counters)
        state = (a1.mode, a1.alpha, a1.slot, a1.neighbours, a1.faults.spec, a1.cons.round)
        x = sessions["agent-x"]
        frame = wire.encode_gossip("a0", 0, 1, wire.GOSSIP_RATIO, 999.0, 1.0, time.time())
        x.put(keyexpr.gossip(F, "a0"), frame)
        x.put(keyexpr.agent_ctl(F, "a1"), wire.encode_ctl("neighbours", 10**9, nbrs=["x"]))
        x.put(keyexpr.fleet_ctl(F), wire.encode_ctl("faults", 10**9, faults={"loss": 1.0}))
        from edge_agent.envelope import CommandSigner

        forged = CommandSigner(fleet.cmd_key, None, F).sign({"epoch": time.time(), "speedup": 1.0, "alpha": 1.0, "mode": "desync",
                                                       "n": 2, "slots": {"a1": 1}}, ttl=60)
        x.put(keyexpr.cmd_state(F), forged)      # validly signed (a stolen command), wrong publisher
        time.sleep(1.5)
        for k in ("rx_gossip", "rx_ctl", "cmd_rx", "cmd_applied"):
            assert a1.counters.get(k, 0) == before.get(k, 0), (k, a1.counters)
        assert (a1.mode, a1.alpha, a1.slot, a1.neighbours, a1.faults.spec, a1.cons.round) == state
        # positive controls: the owners' frames do arrive
        sessions["agent-a0"].put(keyexpr.gossip(F, "a0"), frame)
        sessions["harness"].put(keyexpr.agent_ctl(F, "a1"), wire.encode_ctl("faults", 1, faults={}))
        sessions["coordinator"].put(keyexpr.cmd_state(F), forged)
        assert wait_for(lambda: a1.counters.get("rx_gossip", 0) >= 1 and a1.counters.get("rx_ctl", 0) >= 1
                        and a1.counters.get("cmd_applied", 0) == 1, 5.0), a1.counters
        assert a1.mode == "desync" and a1.slot == 1 and isinstance(a1.faults.spec, FaultSpec)
    finally:
        w.stop()
