"""The coordinator's operator request channel over real Zenoh: a signed request from a trusted
operator key changes the fleet's mode (through the coordinator's own signed command); forged,
unsigned, unknown-key, replayed, expired, malformed and impossible requests change nothing and are
counted; a request envelope put straight on the command key is never obeyed by an agent."""

from __future__ import annotations

import math
import time

import msgpack
import pytest
from helpers.zenoh_net import client_factory

from coordinator.requests import OperatorRequests, ask, load_operator_keys
from coordinator.service import Coordinator
from coordinator.service_config import CoordinatorConfig
from edge_agent.config import AgentConfig
from edge_agent.envelope import CommandSigner, seal
from edge_agent.fleetkeys import generate_key, save_key
from edge_agent.law import LawConfig
from edge_agent.worker import Worker
from tclbase import keyexpr
from tclbase.zsession import open_session
from tclfleet.fleet.procs import wait_until as wait_for

FLEET = "rq"
N = 4


@pytest.fixture(scope="module")
def net(router, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("req")
    ep = router
    fleet_key = generate_key(kid="fleet")
    save_key(fleet_key, tmp / "fleet.key")
    op_key = generate_key(kid="op1")
    save_key(op_key, tmp / "op1.key")
    client = client_factory(ep)
    operators = load_operator_keys([tmp / "op1.key.pub"], fleet_key)
    events: list[dict] = []
    coord = Coordinator(CoordinatorConfig(fleet=FLEET, key=fleet_key, speedup=50.0, ttl_s=10.0, resign_every_s=1.0,
                                          seq_file=str(tmp / "coord.seq")),
                        client, operators=operators,
                        sink=lambda kind, rec: events.append(rec) if kind == "event" else None).start()
    w = Worker(client, session_mode="shared").start()
    law = LawConfig(dt=1.0, samples_per_tick=10)
    agents = [w.add_agent(AgentConfig(id=f"r{i}", fleet=FLEET, neighbours=[f"r{(i + 1) % N}", f"r{(i - 1) % N}"],
                                      f=0.003 + 1e-5 * i, d=0.45, law=law, speedup=50.0, telemetry_hz=4.0,
                                      command_key_file=str(tmp / "fleet.key.pub"))) for i in range(N)]
    sess = open_session(client)
    yield {"coord": coord, "agents": agents, "op": op_key, "fleet_key": fleet_key, "sess": sess, "tmp": tmp,
           "signer": CommandSigner(op_key, None, FLEET), "events": events}
    sess.close()
    w.stop()
    coord.stop()


def _req(net, body, ttl=30.0, now=None):
    return net["signer"].sign(body, ttl=ttl, kind="req", now=now)


def _counter(coord, name):
    return coord.view.counters.get(name, 0)


def test_a_signed_request_changes_the_fleets_mode_through_the_coordinators_command(net):
    coord, agents = net["coord"], net["agents"]
    assert wait_for(lambda: all(a.mode == "desync" for a in agents), 20)
    before = coord.view.commands
    rep = ask(net["sess"], FLEET, _req(net, {"op": "mode", "mode": "sync", "via": "test"}))
    assert rep is not None and rep["ok"] and rep["reason"] == "", rep
    assert wait_for(lambda: all(a.mode == "sync" for a in agents), 15)
    assert coord.view.commands > before                # the agents obeyed a new *coordinator* command
    assert all(a.counters.get("cmd_rejected_unknown_key", 0) == 0 for a in agents)
    rep = ask(net["sess"], FLEET, _req(net, {"op": "mode", "mode": "desync"}))
    assert rep["ok"]
    rep = ask(net["sess"], FLEET, _req(net, {"op": "alpha", "alpha": 0.5}))
    assert rep["ok"]
    assert wait_for(lambda: all(a.mode == "desync" and math.isclose(a.alpha, 0.5) for a in agents), 15)
    rep = ask(net["sess"], FLEET, _req(net, {"op": "alpha", "alpha": -1.0}))   # back to 2π/N
    assert rep["ok"]
    assert wait_for(lambda: all(math.isclose(a.alpha, 2 * math.pi / N) for a in agents), 15)
    assert _counter(coord, "req_accepted") >= 4


@pytest.mark.slow
def test_bad_requests_are_refused_counted_and_change_nothing(net):
    coord, agents = net["coord"], net["agents"]
    assert wait_for(lambda: all(a.mode == "desync" and math.isclose(a.alpha, 2 * math.pi / N) for a in agents), 15)
    sync = {"op": "mode", "mode": "sync"}
    forged = CommandSigner(generate_key(kid="op1"), None, FLEET).sign(sync, ttl=30, kind="req")  # same kid, other key
    stranger = CommandSigner(generate_key(kid="mallory"), None, FLEET).sign(sync, ttl=30, kind="req")
    fleet_signed = CommandSigner(net["fleet_key"], None, FLEET).sign(sync, ttl=30, kind="req")
    good = _req(net, sync)
    env = msgpack.unpackb(good, raw=False)
    unsigned = msgpack.packb({**env, "sig": b""}, use_bin_type=True)
    expired = _req(net, sync, ttl=1.0, now=time.time() - 60)
    wrong_fleet = CommandSigner(net["op"], None, "other").sign(sync, ttl=30, kind="req")
    as_cmd = seal(net["op"], {"kind": "cmd", "fleet": FLEET, "seq": 1, "issued": time.time(),
                              "expires": time.time() + 30, "body": sync})
    regulate = _req(net, {"op": "regulate", "on": True})
    cases = [(forged, "bad_signature"), (stranger, "unknown_key"), (fleet_signed, "unknown_key"),
             (unsigned, "unsigned"), (expired, "expired"), (wrong_fleet, "wrong_fleet"), (as_cmd, "malformed"),
             (b"\x93junk", "malformed"), (b"", "malformed"), (b"x" * 5000, "malformed"), (regulate, "no_regulator")]
    for raw, reason in cases:
        before = _counter(coord, "req_rejected_" + reason)
        rep = ask(net["sess"], FLEET, raw)
        assert rep is not None and not rep["ok"] and rep["reason"] == reason, (reason, rep)
        assert _counter(coord, "req_rejected_" + reason) == before + 1
    # a valid request replayed: refused the second time
    ok = _req(net, {"op": "mode", "mode": "desync"})
    assert ask(net["sess"], FLEET, ok)["ok"]
    rep = ask(net["sess"], FLEET, ok)
    assert not rep["ok"] and rep["reason"] == "replayed"
    time.sleep(1.5)   # > the re-sign period: any command the refused requests had caused would be out
    assert all(a.mode == "desync" and math.isclose(a.alpha, 2 * math.pi / N) for a in agents)
    # every outcome is in the coordinator's history, the refusals with their reason
    audit = [e["detail"] for e in net["events"] if e["kind"] == "operator_request"]
    assert {d["reason"] for d in audit if not d["ok"]} >= {r for _, r in cases} | {"replayed"}
    assert any(d["ok"] and d["kid"] == "op1" and d["body"]["mode"] == "desync" for d in audit)


def test_replay_protection_survives_a_restart_of_the_request_channel(net):
    coord = net["coord"]
    raw = _req(net, {"op": "mode", "mode": "desync"})
    assert ask(net["sess"], FLEET, raw)["ok"]
    # a fresh channel reading the same per-operator seq file (what a restarted coordinator does)
    fresh = OperatorRequests(coord, [net["op"].public_only()], state_dir_prefix=str(net["tmp"] / "coord.seq"))
    rep = msgpack.unpackb(fresh.handle(raw), raw=False)
    assert rep["ok"] is False and rep["reason"] == "replayed"


def test_an_agent_never_obeys_a_request_put_on_the_command_key(net):
    agents = net["agents"]
    pub = net["sess"].declare_publisher(keyexpr.cmd_state(FLEET))
    try:
        before = [a.counters.get("cmd_rejected_unknown_key", 0) for a in agents]
        pub.put(_req(net, {"op": "mode", "mode": "thermostat"}))
        assert wait_for(lambda: all(a.counters.get("cmd_rejected_unknown_key", 0) > b
                                    for a, b in zip(agents, before)), 10)
        assert all(a.mode == "desync" for a in agents)
    finally:
        pub.undeclare()


def test_operator_keys_are_checked_when_loaded(net, tmp_path):
    save_key(generate_key("hmac-sha256", kid="h"), tmp_path / "h.key")
    with pytest.raises(ValueError, match="Ed25519"):
        load_operator_keys([tmp_path / "h.key"])
    with pytest.raises(ValueError, match="fleet's command key"):
        load_operator_keys([net["tmp"] / "fleet.key.pub"], net["fleet_key"])
    with pytest.raises(ValueError, match="operator key"):
        load_operator_keys([tmp_path / "missing.pub"])


def test_coordinator_cli_takes_operator_keys_from_flags_and_its_toml_file(tmp_path):
    import argparse
    import subprocess
    import sys

    from coordinator import service_cli

    save_key(generate_key(kid="fleet"), tmp_path / "fleet.key")
    save_key(generate_key(kid="op"), tmp_path / "op.key")
    save_key(generate_key("hmac-sha256", kid="h"), tmp_path / "h.key")
    (tmp_path / "c.toml").write_text('[coordinator]\nfleet = "f"\nkey = "fleet.key"\noperators = ["op.key.pub"]\n')
    p = argparse.ArgumentParser()
    service_cli.register(p.add_subparsers())
    args = service_cli.settings(p.parse_args(["coordinator", "--config", str(tmp_path / "c.toml")]))
    assert args.operator_pub == [str(tmp_path / "op.key.pub")]     # relative to the file's folder
    args = service_cli.settings(p.parse_args(["coordinator", "--config", str(tmp_path / "c.toml"),
                                              "--operator-key", "x.pub"]))
    assert args.operator_pub == ["x.pub"]                            # the flag overrides the file
    exe = [sys.executable, "-m", "tclfleet.cli", "coordinator", "--fleet", "f", "--command-key", str(tmp_path / "fleet.key"),
           "--connect", "tcp/127.0.0.1:1", "--duration", "1"]
    for bad, needle in ((tmp_path / "h.key", "Ed25519"), (tmp_path / "fleet.key.pub", "fleet's command key"),
                        (tmp_path / "none.pub", "none.pub")):
        r = subprocess.run(exe + ["--operator-key", str(bad)], capture_output=True, text=True, timeout=60)
        assert r.returncode == 2 and "--operator-key" in r.stderr and needle in r.stderr, r.stderr
