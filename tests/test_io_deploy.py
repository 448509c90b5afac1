"""`tclfleet deploy` for real thermostats: `init --io` puts the agents' [io] table in the bundle,
`install` writes it into the agent's TOML with the udev rules, the unit drop-in of its device
groups and setup-io.sh; a bridge gets the udev rule of the Uno and its USB-serial clones; the MQTT
gateway has a unit; every unit waits for time sync and does not restart on exit 2."""

from __future__ import annotations

import os
import re
import shutil
import stat
import subprocess
import tomllib
from pathlib import Path

import pytest

from edge_agent.config import agent_config, load_toml
from edge_agent.fleetkeys import generate_key, save_key
from tclbase.schema import convert
from tclbase.schema.gateway import GatewayFile
from tclfleet.cli import main
from tclfleet.deploy.install import UNITS_DIR

pytestmark = pytest.mark.offline
IO = "relay=gpio:17,active_high=false,indoor=ds18b20:28-0000075a1b2c,outdoor=fixed:33.5,watchdog=on"


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    t = tmp_path_factory.mktemp("iodep")
    assert main(["deploy", "init", "--fleet", "pi", "--out", str(t / "b"), "--router", "hub=127.0.0.1",
                 "--agents", "t0", "--bridge", "uno", "--gateway", "ha", "--io", IO]) == 0
    key = t / "cmd.key"
    save_key(generate_key("ed25519", kid="k1"), key)
    return t / "b", key


@pytest.mark.parametrize("spec", ["relay=gpio:64", "relay=spi:3", "indoor=dht22", "outdoor=fixed", "pin=3",
                                  "watchdog=maybe", "indoor=file", "relay=gpio:x"])
def test_init_io_misuse_is_exit_2(tmp_path, spec, capsys):
    assert main(["deploy", "init", "--fleet", "pi", "--out", str(tmp_path / "b"), "--router", "hub=127.0.0.1",
                 "--io", spec]) == 2
    assert "--io" in capsys.readouterr().err


def test_agent_install_writes_io_udev_dropin_and_setup(bundle, tmp_path):
    b, key = bundle
    assert "[io.relay]" in (b / "io.toml").read_text()
    root = tmp_path / "r"
    assert main(["deploy", "install", "--bundle", str(b), "--root", str(root), "--role", "agent", "--name", "t0",
                 "--command-key", str(key)]) == 0
    etc = root / "etc/tclfleet"
    cfg = agent_config(load_toml(etc / "agent-t0.toml"))
    io = cfg.io
    assert io.device and (io.relay.pin, io.relay.active_high) == (17, False) and io.indoor.sensor_id == "0000075a1b2c"
    assert io.outdoor.value == 33.5 and io.watchdog.enabled and io.clock_bound_s == 1.0
    rules = (root / "etc/udev/rules.d/60-tclfleet.rules").read_text()
    assert 'KERNEL=="gpiochip*", GROUP="gpio"' in rules and 'KERNEL=="watchdog", GROUP="tclfleet"' in rules
    assert "idVendor" not in rules                                       # no serial rule on a GPIO agent
    dropin = (root / "etc/systemd/system/tclfleet-agent@t0.service.d/io.conf").read_text()
    assert "SupplementaryGroups=gpio" in dropin
    setup = etc / "setup-io.sh"
    assert stat.S_IMODE(setup.stat().st_mode) == 0o755
    text = setup.read_text()
    assert "dtoverlay=w1-gpio,gpiopin=4" in text and "dtparam=watchdog=on" in text and "usermod -aG gpio tclfleet" in text
    if shutil.which("sh"):
        assert subprocess.run(["sh", "-n", str(setup)]).returncode == 0   # it parses
    # a config of its own keeps its [io]; one without gets the bundle's
    own = tmp_path / "own.toml"
    own.write_text('[agent]\nid = "t0"\n[io]\nbackend = "emulated"\n')
    assert main(["deploy", "install", "--bundle", str(b), "--root", str(root), "--role", "agent", "--name", "t0",
                 "--command-key", str(key), "--agent-config", str(own)]) == 0
    assert tomllib.loads((etc / "agent-t0.toml").read_text())["io"] == {"backend": "emulated"}


def test_bridge_gets_the_uno_and_clone_rules(bundle, tmp_path):
    b, key = bundle
    root = tmp_path / "r"
    assert main(["deploy", "install", "--bundle", str(b), "--root", str(root), "--role", "bridge", "--name", "uno",
                 "--command-key", str(key)]) == 0
    rules = (root / "etc/udev/rules.d/60-tclfleet.rules").read_text()
    for vid, pid in (("2341", "0043"), ("1a86", "7523"), ("0403", "6001"), ("10c4", "ea60")):
        assert f'ATTRS{{idVendor}}=="{vid}", ATTRS{{idProduct}}=="{pid}", GROUP="dialout"' in rules


def test_gateway_install_and_unit(bundle, tmp_path):
    b, _ = bundle
    root = tmp_path / "r"
    assert main(["deploy", "install", "--bundle", str(b), "--root", str(root), "--role", "gateway", "--name", "ha"]) == 0
    etc = root / "etc/tclfleet"
    env = (etc / "gateway-ha.env").read_text()
    assert f"TCLFLEET_GATEWAY_CONFIG={etc}/gateway-ha.toml" in env
    convert(tomllib.loads((etc / "gateway-ha.toml").read_text()), GatewayFile, "gateway-ha.toml")
    assert (etc / "zenoh/gateway-ha.json5").exists()
    unit = (root / "etc/systemd/system/tclfleet-gateway@.service").read_text()
    assert "mqtt-gateway --config ${TCLFLEET_GATEWAY_CONFIG}" in unit and "@ETC@" not in unit
    if shutil.which("systemd-analyze"):
        inst = tmp_path / "tclfleet-gateway@ha.service"
        inst.write_text(unit)
        r = subprocess.run(["systemd-analyze", "verify", str(inst)], capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stderr


@pytest.mark.parametrize("unit", sorted(p.name for p in UNITS_DIR.glob("*.service")))
def test_every_unit_waits_for_time_sync_and_stops_on_exit_2(unit):
    text = (UNITS_DIR / unit).read_text()
    assert re.search(r"^RestartPreventExitStatus=2$", text, re.M), unit
    assert re.search(r"^After=.*time-sync\.target", text, re.M) and re.search(r"^Wants=.*time-sync\.target", text, re.M)


def test_units_dir_has_the_gateway():
    assert (UNITS_DIR / "tclfleet-gateway@.service").exists() and os.access(Path(UNITS_DIR), os.R_OK)
