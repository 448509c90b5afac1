"""The deployed coordinator is the real one: ``deploy init`` writes its TOML file, ``deploy install``
renders it with the host's paths, the systemd unit runs ``tclfleet coordinator --config`` on it, and
that command — with its store, α and commands — drives a real agent through the TLS router."""

from __future__ import annotations

import json
import sqlite3
import sys

import pytest
from helpers.zenoh_net import free_port

from coordinator.service_cli import settings
from edge_agent.fleetkeys import generate_key, save_key
from tclbase.schema import load_toml
from tclbase.schema.coordinator import CoordinatorFile
from tclfleet.cli import build_parser, main

from .conftest import Units


@pytest.fixture(scope="module")
def staged(tmp_path_factory):
    t = tmp_path_factory.mktemp("coordcfg")
    port = free_port()
    assert main(["deploy", "init", "--fleet", "demo", "--out", str(t / "b"), "--router", f"hub=127.0.0.1:{port}",
                 "--agents", "a0", "--coordinator"]) == 0
    key = t / "cmd.key"
    save_key(generate_key("ed25519", kid="k1"), key)
    return t, t / "b", key


def parse(*argv: str):
    return settings(build_parser().parse_args(["coordinator", *argv]))


def test_init_writes_the_coordinator_file(staged, tmp_path):
    _, b, _ = staged
    c = load_toml(b / "coordinator.toml", CoordinatorFile)
    assert c.coordinator.fleet == "demo" and c.coordinator.key == "/etc/tclfleet/keys/command.key"
    assert c.zenoh.config == "/etc/tclfleet/zenoh/coordinator.json5"
    assert c.coordinator.store == "/var/lib/tclfleet/coordinator-demo.db"
    assert (c.commands.mode, c.commands.alpha, c.commands.ttl_s, c.commands.resign_s) == ("desync", "flat", 30.0, 10.0)
    # a roster without a coordinator gets no coordinator file
    assert main(["deploy", "init", "--fleet", "x", "--out", str(tmp_path / "nb"), "--router", "hub=127.0.0.1",
                 "--agents", "a0"]) == 0
    assert not (tmp_path / "nb/coordinator.toml").exists()


def test_flags_override_the_file_and_paths_are_relative_to_it(tmp_path):
    f = tmp_path / "conf" / "c.toml"
    f.parent.mkdir()
    f.write_text('[coordinator]\nfleet = "f1"\nkey = "k.key"\nstore = "/abs/s.db"\n'
                 '[zenoh]\nconnect = ["tcp/127.0.0.1:7447"]\n'
                 '[commands]\nalpha = 1.25\nttl_s = 20\nresign_s = 4\n'
                 '[regulate]\nsignal = "pjm:2017-08-01:20"\ncapacity = 0.15\n')
    a = parse("--config", str(f))
    assert (a.fleet, a.key, a.store, a.connect) == ("f1", str(f.parent / "k.key"), "/abs/s.db", ["tcp/127.0.0.1:7447"])
    assert (a.alpha, a.ttl, a.resign, a.mode, a.speedup) == ("1.25", 20.0, 4.0, "desync", 1.0)
    assert (a.regulate, a.capacity, a.signal_period, a.follow, a.window) == ("pjm:2017-08-01:20", 0.15, 2.0, None, 30.0)
    a = parse("--config", str(f), "--fleet", "f2", "--alpha", "flat", "--ttl", "9", "--connect", "tcp/h:1",
              "--capacity", "0.05", "--command-key", "rel.key")
    assert (a.fleet, a.alpha, a.ttl, a.resign, a.connect, a.capacity) == ("f2", "flat", 9.0, 4.0, ["tcp/h:1"], 0.05)
    assert a.key == "rel.key"                      # a flag's path is the caller's, not the file's
    # no file: the flags' documented defaults
    a = parse("--fleet", "f", "--command-key", "k")
    assert (a.mode, a.alpha, a.ttl, a.resign, a.store, a.name, a.connect, a.regulate, a.follow) == \
        ("desync", "flat", 30.0, 10.0, "runs/tclfleet.db", "coordinator", [], None, None)


@pytest.mark.parametrize("body, field", [
    ('[commands]\nttl_s = -1\n', "commands.ttl_s"),
    ('[commands]\nttl = 5\n', "commands.ttl"),                       # unknown field
    ('[commands]\nalpha = "steep"\n', "commands.alpha"),
    ('[commands]\nttl_s = 5\nresign_s = 5\n', "commands.resign_s"),
    ('[coordinator]\nfleet = "a/b"\n', "coordinator.fleet"),
    ('[regulate]\ncapacity = 0.1\n', "regulate.signal"),              # missing required
    ('[regulate]\nsignal = "pjm"\ncapacity = 2\n', "regulate.capacity"),
    ('[zenoh]\nconnect = "tcp/h:1"\n', "zenoh.connect"),
    ('[follow]\nsignal = "caiso"\n', "follow.signal"),
])
def test_bad_file_exits_2_naming_the_field(tmp_path, capsys, body, field):
    f = tmp_path / "bad.toml"
    f.write_text('[coordinator]\nfleet = "f"\nkey = "k"\n' * (not body.startswith("[coordinator]")) + body)
    capsys.readouterr()
    assert main(["coordinator", "--config", str(f)]) == 2
    err = capsys.readouterr().err
    assert f"{f}: {field}" in err, err


def test_missing_fleet_or_key_and_unreadable_file_exit_2(tmp_path, capsys):
    f = tmp_path / "c.toml"
    f.write_text('[coordinator]\nkey = "k"\n')
    assert main(["coordinator", "--config", str(f)]) == 2
    assert "--fleet" in capsys.readouterr().err
    assert main(["coordinator", "--config", str(tmp_path / "none.toml")]) == 2
    assert "none.toml" in capsys.readouterr().err
    f.write_text("[coordinator\n")
    assert main(["coordinator", "--config", str(f)]) == 2


def test_install_carries_the_bundles_settings_and_rejects_a_bad_bundle_file(staged, tmp_path, capsys):
    t, b, key = staged
    nb = tmp_path / "b"
    import shutil

    shutil.copytree(b, nb)
    text = (nb / "coordinator.toml").read_text()
    (nb / "coordinator.toml").write_text(text.replace('alpha = "flat"', "alpha = 0.5").replace(
        '# [regulate]', '[regulate]').replace('# signal = "pjm:', 'signal = "pjm:').replace(
        '# capacity = 0.1 ', 'capacity = 0.2 '))
    root = tmp_path / "r"
    assert main(["deploy", "install", "--bundle", str(nb), "--root", str(root), "--role", "coordinator",
                 "--name", "demo", "--command-key", str(key)]) == 0
    c = load_toml(root / "etc/tclfleet/coordinator-demo.toml", CoordinatorFile)
    assert c.commands.alpha == 0.5 and c.regulate.signal == "pjm:2017-08-01:20" and c.regulate.capacity == 0.2
    assert c.coordinator.seq_file == str(root / "var/lib/tclfleet/coordinator-demo.seq")
    (nb / "coordinator.toml").write_text(text.replace("ttl_s = 30.0", "ttl_s = -30.0"))
    capsys.readouterr()
    assert main(["deploy", "install", "--bundle", str(nb), "--root", str(root), "--role", "coordinator",
                 "--name", "demo", "--command-key", str(key)]) == 2
    assert "coordinator.toml: commands.ttl_s" in capsys.readouterr().err


@pytest.mark.slow
def test_installed_coordinator_unit_commands_an_agent(staged, tmp_path):
    """Router, agent and coordinator, each started with its installed unit's ExecStart (env file
    expanded as systemd does): the coordinator reads the installed coordinator-demo.toml, signs α from
    it, the agent applies it through TLS + ACL, and the store under var/lib/tclfleet records it."""
    _, b, key = staged
    nb = tmp_path / "b"
    import shutil

    shutil.copytree(b, nb)
    text = (nb / "coordinator.toml").read_text()
    (nb / "coordinator.toml").write_text(text.replace('alpha = "flat"', "alpha = 1.0")
                                         .replace("ttl_s = 30.0", "ttl_s = 6.0").replace("resign_s = 10.0", "resign_s = 2.0"))
    root = tmp_path / "r"
    inst = ["deploy", "install", "--bundle", str(nb), "--root", str(root)]
    assert main([*inst, "--role", "router", "--name", "hub"]) == 0
    assert main([*inst, "--role", "agent", "--name", "a0", "--command-key", str(key)]) == 0
    assert main([*inst, "--role", "coordinator", "--name", "demo", "--command-key", str(key)]) == 0
    etc = root / "etc/tclfleet"
    with Units(root) as u:
        assert u.command("coordinator", "demo") == [sys.executable, "-m", "tclfleet.cli", "coordinator", "--config",
                                                    str(etc / "coordinator-demo.toml")]
        u.start("router", "hub")
        procs = [u.start("agent", "a0", "--duration", "12", "--status-every", "1"),
                 u.start("coordinator", "demo", "--duration", "9")]
        (aout, aerr), (cout, cerr) = [p.communicate(timeout=90) for p in procs]
    db = root / "var/lib/tclfleet/coordinator-demo.db"
    assert procs[1].returncode == 0, cerr[-2000:]
    assert f"coordinator of fleet 'demo' up; store {db}" in cout, cout
    assert procs[0].returncode == 0, aerr[-2000:]
    modes = [json.loads(x)["mode"] for x in aout.splitlines() if x.startswith("{") and '"mode"' in x]
    assert "desync" in modes, aout                     # the command of the installed coordinator applied
    con = sqlite3.connect(db)
    try:
        alphas = {r[0] for r in con.execute("SELECT alpha FROM commands")}
        seen = con.execute("SELECT COUNT(*) FROM telemetry WHERE agent = 'a0' AND mode = 'desync'").fetchone()[0]
    finally:
        con.close()
    assert alphas == {1.0} and seen > 0, (alphas, seen)
    assert (root / "var/lib/tclfleet/coordinator-demo.seq").exists()
