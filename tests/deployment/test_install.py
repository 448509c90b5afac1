"""Bundles and installs into a temporary root: what each host gets, permissions, configs that
Zenoh loads as they are, systemd units that verify — and installed units that really run."""

from __future__ import annotations

import json
import os
import re
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import pytest
import zenoh
from helpers.zenoh_net import free_port

from edge_agent.fleetkeys import generate_key, save_key
from tclfleet.cli import main
from tclfleet.deploy import zconf

from .conftest import Units, wait_for

REPO = Path(__file__).resolve().parents[2]


def mode(p: Path) -> int:
    return stat.S_IMODE(p.stat().st_mode)


def files(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*") if p.is_file()}


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    t = tmp_path_factory.mktemp("inst")
    port = free_port()
    assert main(["deploy", "init", "--fleet", "demo", "--out", str(t / "b"), "--router", f"hub=127.0.0.1:{port}",
                 "--agents", "a0,a1", "--worker", "w1=e0,e1", "--bridge", "uno", "--coordinator"]) == 0
    key = t / "cmd.key"
    save_key(generate_key("ed25519", kid="k1"), key)
    hkey = t / "hmac.key"
    save_key(generate_key("hmac-sha256", kid="h1"), hkey)
    return t, t / "b", key, hkey, port


def test_bundle(bundle):
    t, b, *_ = bundle
    assert mode(b) == 0o700 and mode(b / "secrets/passwords.json") == 0o600 and mode(b / "certs/ca.key") == 0o600
    pw = json.loads((b / "secrets/passwords.json").read_text())
    assert set(pw) == {"agent-a0", "agent-a1", "worker-w1", "bridge-uno", "coordinator", "router-hub"}
    assert len(set(pw.values())) == len(pw) and min(map(len, pw.values())) >= 24
    assert main(["deploy", "init", "--fleet", "demo", "--out", str(b), "--router", "hub=127.0.0.1"]) == 2


@pytest.mark.parametrize("argv", [
    ["--router", "hub"],                                                        # no host
    ["--router", "hub=127.0.0.1", "--agents", "a/b"],                          # bad id
    ["--router", "hub=127.0.0.1", "--agents", "a0", "--worker", "w=a0"],        # a0 twice
    ["--router", "hub=127.0.0.1", "--router", "site=127.0.0.2@hub", "--no-mtls"],   # r2r needs mTLS
    ["--router", "hub=127.0.0.1@nowhere"],
    ["--router", "hub=bad host"],
])
def test_init_misuse(tmp_path, argv):
    assert main(["deploy", "init", "--fleet", "demo", "--out", str(tmp_path / "b"), *argv]) == 2


def test_install_roles(bundle, tmp_path, capsys):
    _, b, key, hkey, _ = bundle
    root = tmp_path / "r"
    base = ["deploy", "install", "--bundle", str(b), "--root", str(root)]
    assert main([*base, "--role", "agent", "--name", "a0", "--command-key", str(key)]) == 0
    got = files(root)
    assert got == {"etc/tclfleet/certs/ca.pem", "etc/tclfleet/certs/client-agent-a0.pem",
                   "etc/tclfleet/certs/client-agent-a0.key", "etc/tclfleet/zenoh/agent-a0.json5",
                   "etc/tclfleet/keys/command.key.pub", "etc/tclfleet/agent-a0.toml", "etc/tclfleet/agent-a0.env",
                   "etc/systemd/system/tclfleet-agent@.service"}
    etc = root / "etc/tclfleet"
    assert mode(etc / "zenoh/agent-a0.json5") == 0o600 and mode(etc / "certs/client-agent-a0.key") == 0o600
    assert "private" not in (etc / "keys/command.key.pub").read_text()     # agents cannot sign
    env = (etc / "agent-a0.env").read_text()
    assert f"TCLFLEET_ZENOH_CONFIG={etc}/zenoh/agent-a0.json5" in env and "TCLFLEET_FLEET=demo" in env

    r2 = tmp_path / "r2"
    assert main(["deploy", "install", "--bundle", str(b), "--root", str(r2), "--role", "router", "--name", "hub"]) == 0
    assert "etc/tclfleet/certs/ca.key" not in files(r2)
    users = r2 / "etc/tclfleet/secrets/zenoh-users.txt"
    assert mode(users) == 0o600 and len(users.read_text().splitlines()) == 6

    r3 = tmp_path / "r3"
    assert main(["deploy", "install", "--bundle", str(b), "--root", str(r3), "--role", "coordinator",
                 "--name", "demo", "--command-key", str(key)]) == 0
    assert '"private"' in (r3 / "etc/tclfleet/keys/command.key").read_text()
    assert mode(r3 / "etc/tclfleet/keys/command.key") == 0o600
    # staging an image: files under ROOT, paths inside them relative to /
    r4 = tmp_path / "r4"
    assert main(["deploy", "install", "--bundle", str(b), "--root", str(r4), "--path-root", "/", "--role", "bridge",
                 "--name", "uno", "--command-key", str(hkey), "--serial-port", "/dev/ttyUSB0"]) == 0
    env = (r4 / "etc/tclfleet/bridge-uno.env").read_text()
    assert "TCLFLEET_ZENOH_CONFIG=/etc/tclfleet/zenoh/bridge-uno.json5" in env and "TCLFLEET_SERIAL_PORT=/dev/ttyUSB0" in env
    assert mode(r4 / "etc/tclfleet/keys/command.key") == 0o600            # an HMAC secret stays 0600
    assert "warning: an HMAC command key" in capsys.readouterr().err
    # misuse
    assert main([*base, "--role", "agent", "--name", "a1"]) == 2                                  # no command key
    assert main([*base, "--role", "agent", "--name", "zz", "--command-key", str(key)]) == 2         # not in roster
    assert main([*base, "--role", "worker", "--name", "a0", "--command-key", str(key)]) == 2
    assert main([*base, "--role", "coordinator", "--name", "demo", "--command-key", str(key) + ".pub"]) == 2


def test_every_installed_config_loads(bundle, tmp_path):
    _, b, key, _, _ = bundle
    root = tmp_path / "r"
    for role, name in [("router", "hub"), ("agent", "a0"), ("agent", "a1"), ("worker", "w1"), ("bridge", "uno"),
                       ("coordinator", "demo")]:
        assert main(["deploy", "install", "--bundle", str(b), "--root", str(root), "--role", role, "--name", name,
                     *([] if role == "router" else ["--command-key", str(key)])]) == 0
    for p in (root / "etc/tclfleet/zenoh").glob("*.json5"):
        c = zenoh.Config.from_file(str(p))
        assert json.loads(c.get_json("transport/link/protocols")) == ["tls"]
        assert json.loads(c.get_json("transport/shared_memory/enabled")) is False
    acl = json.loads(zenoh.Config.from_file(str(root / "etc/tclfleet/zenoh/router-hub.json5")).get_json("access_control"))
    assert acl["enabled"] and acl["default_permission"] == "deny"
    assert {s["id"] for s in acl["subjects"]} == {"agent-a0", "agent-a1", "worker-w1", "bridge-uno", "coordinator"}
    assert all(s["cert_common_names"] == s["usernames"] for s in acl["subjects"])


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_units_verify(bundle, tmp_path):
    _, b, key, _, _ = bundle
    root = tmp_path / "r"
    for role, name in [("router", "hub"), ("agent", "a0"), ("worker", "w1"), ("bridge", "uno"), ("coordinator", "demo")]:
        assert main(["deploy", "install", "--bundle", str(b), "--root", str(root), "--role", role, "--name", name,
                     *([] if role == "router" else ["--command-key", str(key)])]) == 0
        unit = root / f"etc/systemd/system/tclfleet-{role}@.service"
        text = unit.read_text()
        assert "@" not in re.sub(r"tclfleet-\w+@|%i", "", text.split("[Service]")[1]), "unsubstituted placeholder"
        inst = tmp_path / f"tclfleet-{role}@{name}.service"
        inst.write_text(text)
        r = subprocess.run(["systemd-analyze", "verify", str(inst)], capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stderr


def test_installed_units_run(bundle, tmp_path):
    """The router unit's command starts the router; two agent units' commands connect through it
    with TLS + password + ACL and see each other (degree 1 in their status lines)."""
    _, b, key, _, port = bundle
    root = tmp_path / "r"
    inst = ["deploy", "install", "--bundle", str(b), "--root", str(root)]
    assert main([*inst, "--role", "router", "--name", "hub"]) == 0
    for a, n in (("a0", "a1"), ("a1", "a0")):
        toml = tmp_path / f"{a}.toml"
        toml.write_text(f'[agent]\nid = "{a}"\nfleet = "demo"\nneighbours = ["{n}"]\n[consensus]\ngossip_period_s = 0.05\n')
        assert main([*inst, "--role", "agent", "--name", a, "--command-key", str(key), "--agent-config", str(toml)]) == 0
    with Units(root) as u:
        u.start("router", "hub")
        procs = []
        for a in ("a0", "a1"):
            assert u.command("agent", a)[:3] == [sys.executable, "-m", "tclfleet.cli"]
            procs.append(u.start("agent", a, "--duration", "4", "--status-every", "1"))
        outs = [p.communicate(timeout=60) for p in procs]
    for p, (out, err) in zip(procs, outs):
        assert p.returncode == 0, err[-2000:]
        status = [json.loads(x) for x in out.splitlines() if x.startswith("{") and '"D"' in x]
        assert any(s["D"] == 1 for s in status), out   # it saw its neighbour through the router


def test_shipped_examples_are_current_and_load(tmp_path):
    """deploy/zenoh/secure/ is what zconf renders for its example roster, and Zenoh loads it."""
    zconf.render_examples(tmp_path)
    shipped = REPO / "deploy/zenoh/secure"
    for p in tmp_path.iterdir():
        assert (shipped / p.name).read_text() == p.read_text(), f"{p.name} is stale: re-render the examples"
        if p.suffix == ".json5":
            zenoh.Config.from_file(str(shipped / p.name))
    assert wait_for(lambda: True, 0.0)


def test_worker_spec_and_coordinator_file(bundle, tmp_path):
    """The worker unit's spec builds valid agent configurations with worker_main's own loader, and the
    coordinator unit's TOML file validates against its schema; both point at this install's files."""
    from tclbase.schema import load_toml
    from tclbase.schema.coordinator import CoordinatorFile
    from tclfleet.fleet.worker_main import agent_config

    _, b, key, _, _ = bundle
    root = tmp_path / "r"
    for role, name in (("worker", "w1"), ("coordinator", "demo")):
        assert main(["deploy", "install", "--bundle", str(b), "--root", str(root), "--role", role, "--name", name,
                     "--command-key", str(key)]) == 0
    etc = root / "etc/tclfleet"
    w = json.loads((etc / "worker-w1.json").read_text())
    assert [agent_config(d).id for d in w["agents"]] == ["e0", "e1"]
    assert Path(w["zenoh_config"]) == etc / "zenoh/worker-w1.json5"
    zenoh.Config.from_file(w["zenoh_config"])
    assert not (etc / "coordinator-demo.json").exists()          # the harness's coord_main spec is not deployed
    c = load_toml(etc / "coordinator-demo.toml", CoordinatorFile)
    assert c.coordinator.fleet == "demo" and Path(c.coordinator.key) == etc / "keys/command.key"
    assert Path(c.zenoh.config) == etc / "zenoh/coordinator.json5"
    assert Path(c.coordinator.store) == root / "var/lib/tclfleet/coordinator-demo.db"
    assert f"TCLFLEET_COORDINATOR_CONFIG={etc}/coordinator-demo.toml" in (etc / "coordinator-demo.env").read_text()


@pytest.mark.skipif(os.geteuid() != 0, reason="--group chowns files: needs root")
def test_install_group_readable_secrets(bundle, tmp_path):
    import grp

    _, b, key, _, _ = bundle
    g = grp.getgrgid(os.getgid()).gr_name if os.getgid() != 0 else "daemon"
    gid = grp.getgrnam(g).gr_gid
    root = tmp_path / "r"
    assert main(["deploy", "install", "--bundle", str(b), "--root", str(root), "--role", "agent", "--name", "a0",
                 "--command-key", str(key), "--group", g]) == 0
    for rel in ("zenoh/agent-a0.json5", "certs/client-agent-a0.key"):
        p = root / "etc/tclfleet" / rel
        assert mode(p) == 0o640 and p.stat().st_gid == gid and p.stat().st_uid == 0
    assert mode(root / "etc/tclfleet/certs/ca.pem") == 0o644
    assert main(["deploy", "install", "--bundle", str(b), "--root", str(root), "--role", "agent", "--name", "a0",
                 "--command-key", str(key), "--group", "no-such-group-xyz"]) == 2


def test_router_and_check_cli(bundle, tmp_path, capsys):
    _, b, key, _, _ = bundle
    root = tmp_path / "r"
    assert main(["deploy", "install", "--bundle", str(b), "--root", str(root), "--role", "agent", "--name", "a0",
                 "--command-key", str(key)]) == 0
    cfg = root / "etc/tclfleet/zenoh/agent-a0.json5"
    capsys.readouterr()
    assert main(["deploy", "check", str(cfg)]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["mode"] == "client" and info["mtls"] is True and info["user"] == "agent-a0"
    assert main(["deploy", "router", "--zenoh-config", str(cfg)]) == 2              # a client config is no router
    assert main(["deploy", "router", "--zenoh-config", str(tmp_path / "missing.json5")]) == 2
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    assert main(["deploy", "check", str(bad)]) == 2
    assert main(["deploy", "router", "--zenoh-config", str(bad)]) == 2
    # a router config whose certificate is missing: the router does not start (exit 1, message)
    assert main(["deploy", "install", "--bundle", str(b), "--root", str(root), "--role", "router", "--name", "hub"]) == 0
    (root / "etc/tclfleet/certs/router-hub.key").unlink()
    capsys.readouterr()
    assert main(["deploy", "router", "--zenoh-config", str(root / "etc/tclfleet/zenoh/router-hub.json5")]) == 1
    assert "cannot open the router" in capsys.readouterr().err


def test_a_host_worker_is_installed_with_its_grant_and_worker_main_verifies_it(tmp_path):
    """`deploy install` of a host-transport worker signs its grant (the ids of its principal) with
    the signing key given and installs only the public half; worker_main's check verifies it at
    start against the installed key, and the grant speaks for no other id. A public-only key
    cannot sign it: refused, naming the worker."""
    from edge_agent.fleetkeys import load_key, make_keyring
    from edge_agent.grants import verify_grant
    from tclfleet.fleet.worker_main import host_grant

    port = free_port()
    assert main(["deploy", "init", "--fleet", "demo", "--out", str(tmp_path / "b"), "--router", f"hub=127.0.0.1:{port}",
                 "--host-worker", "w2=g0,g1,g2"]) == 0
    key = tmp_path / "cmd.key"
    save_key(generate_key("ed25519", kid="k1"), key)
    root = tmp_path / "r"
    assert main(["deploy", "install", "--bundle", str(tmp_path / "b"), "--root", str(root), "--role", "worker",
                 "--name", "w2", "--command-key", str(key)]) == 0
    etc = root / "etc/tclfleet"
    spec = json.loads((etc / "worker-w2.json").read_text())
    assert spec["transport"] == "host" and Path(spec["host_grant_file"]) == etc / "worker-w2.grant"
    assert not (etc / "keys/command.key").exists()        # the agents' side holds the public half only
    ring = make_keyring(load_key(etc / "keys/command.key.pub"))
    assert verify_grant((etc / "worker-w2.grant").read_bytes(), ring, "demo", "w2") == {"g0", "g1", "g2"}
    grant, keyring = host_grant(spec)
    assert grant is not None and set(keyring) == {"k1"}
    r = subprocess.run([sys.executable, "-m", "tclfleet.cli", "deploy", "install", "--bundle", str(tmp_path / "b"),
                        "--root", str(tmp_path / "r2"), "--role", "worker", "--name", "w2",
                        "--command-key", str(key) + ".pub"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "w2" in r.stderr and "public-only" in r.stderr, r.stderr
