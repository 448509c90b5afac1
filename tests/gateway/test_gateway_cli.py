"""``tclfleet mqtt-gateway`` as a user runs it: a real process from a TOML file (password from a 0600
file) against the real broker and fleet; misuse exits 2 naming the flag, field or file."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

from ha_schema import validate
from helpers.zenoh_net import client_factory
from mqtt_helpers import USERS, Observer

from edge_agent.config import AgentConfig
from edge_agent.fleetkeys import generate_key, save_key
from edge_agent.worker import Worker
from tclfleet.fleet.procs import wait_until as wait_for

EXE = [sys.executable, "-m", "tclfleet.cli", "mqtt-gateway"]


def _password(tmp_path, mode=0o600, text=USERS["tclfleet-gateway"] + "\n"):
    p = tmp_path / "gw.pass"
    p.write_text(text)
    os.chmod(p, mode)
    return p


def test_the_cli_publishes_a_fleet_from_its_toml_file(fresh_router, broker, tmp_path):
    ep = fresh_router
    _password(tmp_path)
    save_key(generate_key(kid="op"), tmp_path / "op.key")
    (tmp_path / "gw.toml").write_text(
        f'[gateway]\nfleet = "cli"\nconnect = ["{ep}"]\noperator_key = "op.key"\nagent_interval_s = 1.0\n'
        f'[mqtt]\nbroker = "mqtt://127.0.0.1:{broker.port}"\nusername = "tclfleet-gateway"\n'
        f'password_file = "gw.pass"\n')
    ha = Observer(broker.port, "homeassistant")
    w = Worker(client_factory(ep), session_mode="shared").start()
    proc = subprocess.Popen(EXE + ["--config", str(tmp_path / "gw.toml"), "--duration", "30"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        for i in range(2):
            w.add_agent(AgentConfig(id=f"c{i}", fleet="cli", neighbours=[f"c{1 - i}"], f=0.003, d=0.45,
                                    speedup=20.0, telemetry_hz=4.0))
        assert wait_for(lambda: len([t for t in ha.topics("homeassistant/climate/") if "tclfleet_cli" in t]) == 2, 30)
        assert wait_for(lambda: ha.get("tclfleet/cli/agent/c1/state") is not None, 15)
        for t, p in ha.topics("homeassistant/").items():
            assert validate(t, json.loads(p)) == [], t
        assert ha.get("tclfleet/cli/gateway/status") == b"online"
        # no coordinator is listening: the command is answered "no_reply", nothing else happens
        t0 = time.monotonic()
        ha.publish("tclfleet/cli/set/mode", "sync")
        assert wait_for(lambda: any(ts >= t0 and tp == "tclfleet/cli/result" and json.loads(p)["reason"] == "no_reply"
                                    for ts, tp, p in list(ha.log)), 20)
        proc.terminate()
        out, _ = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
        ha.close()
        w.stop()
    assert proc.returncode == 0, out
    assert "mqtt-gateway of fleet 'cli' up" in out and "operator key op" in out


def test_cli_misuse_exits_2_naming_what_is_wrong(tmp_path):
    base = ["--fleet", "f", "--connect", "tcp/127.0.0.1:1"]

    def run(args):
        return subprocess.run(EXE + args, capture_output=True, text=True, timeout=60)

    r = run(["--connect", "tcp/127.0.0.1:1"])
    assert r.returncode == 2 and "--fleet" in r.stderr
    r = run(["--fleet", "f"])
    assert r.returncode == 2 and "--connect" in r.stderr
    r = run(base + ["--broker", "mqtt://u:secret@127.0.0.1:1883"])
    assert r.returncode == 2 and "--password-file" in r.stderr
    r = run(base + ["--broker", "http://127.0.0.1:1883"])
    assert r.returncode == 2 and "mqtt://" in r.stderr
    loose = _password(tmp_path, 0o644)
    r = run(base + ["--username", "u", "--password-file", str(loose)])
    assert r.returncode == 2 and str(loose) in r.stderr and "chmod 600" in r.stderr
    r = run(base + ["--password-file", str(_password(tmp_path))])
    assert r.returncode == 2 and "--username" in r.stderr
    r = run(base + ["--budget", "0"])
    assert r.returncode == 2 and "--budget" in r.stderr
    r = run(base + ["--agent-interval", "-1"])
    assert r.returncode == 2 and "--agent-interval" in r.stderr
    save_key(generate_key(kid="op"), tmp_path / "op.key")
    r = run(base + ["--operator-key", str(tmp_path / "op.key.pub")])
    assert r.returncode == 2 and "private" in r.stderr
    r = run(base + ["--ca-file", str(tmp_path / "ca.pem")])
    assert r.returncode == 2 and "mqtts://" in r.stderr
    (tmp_path / "bad.toml").write_text('[mqtt]\nbroker = "mqtt://h:1"\nport = 3\n')
    r = run(["--config", str(tmp_path / "bad.toml")])
    assert r.returncode == 2 and "mqtt.port" in r.stderr
