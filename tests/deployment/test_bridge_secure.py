"""The walk-through's Arduino: the emulated Uno (simavr, in place of /dev/ttyACM0) bridged into
the secured fleet by the **installed bridge unit's command** — TLS, its bridge credential and
certificate, the ACL — gossiping with a Python agent and obeying the coordinator's signed command."""

from __future__ import annotations

import json
import math
import os
import subprocess
import time
from pathlib import Path

import pytest

from edge_agent.config import AgentConfig
from edge_agent.envelope import CommandSigner
from edge_agent.worker import Worker
from tclbase import keyexpr
from tclfleet.firmware import build

from .conftest import FLEET, exec_start

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def board(tmp_path_factory):
    miss = build.missing_tools()
    if miss:
        msg = "AVR toolchain / simavr missing: " + ", ".join(miss)
        if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
            pytest.fail(msg)
        pytest.skip(msg)
    from tclfleet.firmware.emulator import Emulator

    d = tmp_path_factory.mktemp("fw")
    emu = Emulator(build.build_firmware(d), harness=build.build_emulator(d), realtime=True).start()
    yield emu
    emu.stop()


@pytest.mark.slow
def test_bridge_unit_in_secure_fleet(fleet, board):
    etc = fleet.root / "etc/tclfleet"
    cmd = exec_start(fleet.root / "etc/systemd/system/tclfleet-bridge@.service", etc / "bridge-uno.env",
                     TCLFLEET_SERIAL_PORT=board.url, TCLFLEET_BRIDGE_ARGS="--neighbours a0")
    assert "--zenoh-config" in cmd and str(etc / "zenoh/bridge-uno.json5") in cmd
    w = Worker(lambda: fleet.zconfig("agent-a0"), session_mode="per_agent").start()
    co = fleet.open("coordinator")
    p = subprocess.Popen([*cmd, "--duration", "12", "--status-every", "1"], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, env=dict(os.environ, PYTHONPATH=str(REPO)))
    try:
        a0 = w.add_agent(AgentConfig(id="a0", fleet=FLEET, neighbours=[f"uno{i}" for i in range(4)], f=1.0, d=0.5,
                                     P=0.02, Ta=32.0, Ts=24.0, delta=2.0, command_key_file=str(fleet.pub_key)))
        end = time.monotonic() + 8
        while time.monotonic() < end and len(a0.live) < 4:
            time.sleep(0.1)
        assert len(a0.live) == 4, a0.live                 # the board's four agents, through the router
        time.sleep(1.0)
        body = {"epoch": time.time(), "speedup": 1.0, "alpha": math.pi / 2, "mode": "desync", "n": 5,
                "slots": {"uno0": 0, "uno1": 1, "uno2": 2, "uno3": 3, "a0": 4}}
        co.put(keyexpr.cmd_state(FLEET), CommandSigner(fleet.cmd_key, None, FLEET).sign(body, ttl=60))
        out, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
        co.close()
        w.stop()
    assert p.returncode == 0, err[-3000:]
    status = [json.loads(x) for x in out.splitlines() if x.startswith('{"board"')]
    assert status and status[-1]["board"]["connected"] and status[-1]["board"]["board_ticks"] > 0, out[-2000:]
    last = status[-1]["agents"]
    assert all(a["live"] == 4 for a in last), last          # 3 board siblings + a0
    assert all((a["mode"], a["alpha"]) == ("desync", math.pi / 2) for a in last), last
    assert a0.counters.get("gossip_accepted", 0) > 10 and a0.mode == "desync"
