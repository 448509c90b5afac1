"""The emulated board bridged into a Zenoh fleet: its four agents join the fleet (liveliness,
gossip), average with pure-Python agents to the exact mean, run every control tick on the board,
obey verified commands only, and survive the board going away and coming back."""

from __future__ import annotations

import math
import subprocess
import sys
import time

import numpy as np
import pytest
import zenoh
from helpers.zenoh_net import client_factory

from edge_agent import wire
from edge_agent.config import AgentConfig
from edge_agent.envelope import CommandSigner
from edge_agent.law import wrap_angle
from edge_agent.worker import Worker
from tclbase import keyexpr
from tclbase.zsession import open_session
from tclfleet.firmware import board_tcls
from tclfleet.firmware import protocol as pr
from tclfleet.firmware.bridge import Bridge, law_config
from tclfleet.firmware.emulator import Emulator
from tclfleet.fleet.procs import wait_until as wait_for

FLEET = "brt"
KEY = bytes(range(7, 39))


@pytest.mark.timeout(180)
def test_board_in_fleet(router, firmware_elf, harness):
    emu = Emulator(firmware_elf, harness=harness, realtime=True).start()
    tcp_port = emu.port
    kw = {"telemetry_hz": 5.0, "command_key": KEY, "command_kid": "k1"}
    br = Bridge(emu.url, client_factory(router), fleet=FLEET, prefix="uno", neighbours=["py0", "py1"], agent_kw=kw)
    w = Worker(client_factory(router), session_mode="shared")
    zs = open_session(client_factory(router))
    tms: dict[str, list[dict]] = {}

    def on_tm(sample):
        try:
            d = wire.decode_telemetry(sample.payload.to_bytes())
        except wire.Drop:
            return
        tms.setdefault(d["src"], []).append(d)
    sub = zs.declare_subscriber(keyexpr.telemetry_all(FLEET), zenoh.handlers.Callback(on_tm, indirect=False))
    try:
        br.start()
        assert br.conn.connected, "bridge did not reach the emulated board"
        w.start()
        law = law_config(board_tcls.LAW)
        ids = br.ids + ["py0", "py1"]
        f_py = [0.95, 1.06]
        pys = [w.add_agent(AgentConfig(id=f"py{i}", fleet=FLEET, neighbours=[n for n in ids if n != f"py{i}"], f=f,
                                       d=0.5, P=0.02, Ta=32.0, Ts=24.0, delta=2.0, law=law, **kw))
               for i, f in enumerate(f_py)]
        everyone = br.agents + pys
        # liveliness and gossip across the bridge: ratio consensus reaches the exact mean
        assert wait_for(lambda: all(len(a.live) == 5 for a in everyone), 20), [len(a.live) for a in everyone]
        truth = (sum(p["f_nat"] for p in board_tcls.TCLS) + sum(f_py)) / 6
        assert wait_for(lambda: all(abs(a.estimate - truth) / truth < 1e-4 for a in everyone), 30), \
            [a.estimate for a in everyone]
        # the law runs on the board: ticks answered by the firmware, telemetry shows the board's state
        t0 = br.conn.counters["board_ticks"]
        assert wait_for(lambda: br.conn.counters["board_ticks"] > t0 + 40, 10)
        assert all(a.counters.get("board_ticks", 0) > 0 for a in br.agents)
        assert wait_for(lambda: all(len(tms.get(i, [])) >= 3 for i in br.ids), 10)
        for i in br.ids:
            Ts = {round(d["T"], 6) for d in tms[i]}
            assert len(Ts) > 1, "temperature reported by the board evolves"

        # a signed command: desynchronise with α = π/2 over the four board agents
        signer = CommandSigner(KEY, "k1", FLEET)
        body = {"epoch": time.time(), "speedup": 1.0, "alpha": math.pi / 2, "mode": "desync", "n": 6,
                "slots": {"uno0": 0, "uno1": 1, "uno2": 2, "uno3": 3, "py0": 4, "py1": 5}}
        forged = CommandSigner(bytes(32), "k1", FLEET).sign({**body, "alpha": 1.0}, ttl=60.0)
        zs.put(keyexpr.cmd_state(FLEET), forged)
        zs.put(keyexpr.cmd_state(FLEET), signer.sign(body, ttl=120.0))
        assert wait_for(lambda: all(a.counters.get("cmd_applied", 0) == 1 for a in br.agents), 10)
        assert all(a.counters.get("cmd_rejected_bad_signature", 0) == 1 for a in br.agents)
        assert all((a.mode, a.alpha) == ("desync", math.pi / 2) for a in br.agents)

        def locked():
            # the board's phases sit on their eq. (11) slots: θ_i ≈ 2π f (t + h) + α k_i
            errs = []
            for k, a in enumerate(br.agents):
                t_next = a.last_t + law.h
                errs.append(float(wrap_angle(2 * math.pi * a.estimate * t_next + math.pi / 2 * k - a.law.theta)))
            return max(abs(e) for e in errs) < 0.1
        assert wait_for(locked, 20)
        thetas = np.array([a.law.theta for a in br.agents])
        spread = np.angle(np.exp(1j * (thetas - thetas[0])))
        assert np.ptp(np.abs(spread)) > 1.0          # really spread out, not synchronised

        # the board goes away (cable pulled / emulator killed): agents stay in the fleet
        emu.stop()
        assert wait_for(lambda: not br.conn.connected, 10)
        off = [a.counters.get("board_offline_ticks", 0) for a in br.agents]
        assert wait_for(lambda: all(a.counters.get("board_offline_ticks", 0) > o + 5
                                    for a, o in zip(br.agents, off)), 10)
        assert all(len(a.live) == 5 for a in pys)
        # ... and comes back (a fresh, reset board on the same port): re-configured, ticking again
        emu = Emulator(firmware_elf, harness=harness, realtime=True, tcp_port=tcp_port).start()
        assert wait_for(lambda: br.conn.connected, 20)
        assert br.conn.counters["board_connects"] == 2
        t1 = br.conn.counters["board_ticks"]
        assert wait_for(lambda: br.conn.counters["board_ticks"] > t1 + 40, 10)
        assert all((a.mode, a.alpha) == ("desync", math.pi / 2) for a in br.agents)
        assert wait_for(locked, 20)
        # the reset button (link up, board rebooted into standalone mode): HELLO → re-configured
        r0, c0 = br.conn.counters["board_resets"], br.conn.counters["board_connects"]
        emu.reset_board()
        assert wait_for(lambda: br.conn.counters["board_resets"] > r0, 10), (br.conn.counters, br.conn.last_error)
        t2 = br.conn.counters["board_ticks"]
        assert wait_for(lambda: br.conn.counters["board_ticks"] > t2 + 40, 10)
        assert br.conn.counters["board_connects"] == c0          # the same link, not a reconnect
        assert wait_for(locked, 20)
    finally:
        sub.undeclare()
        br.stop()
        w.stop()
        zs.close()
        emu.stop()


def test_bridge_cli_check(firmware_elf, harness):
    with Emulator(firmware_elf, harness=harness, realtime=True) as emu:
        r = subprocess.run([sys.executable, "-m", "tclfleet.cli", "bridge", "--serial-port", emu.url, "--check"],
                           capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert f'"proto": {pr.PROTO_VERSION}' in r.stdout and '"bad_crc": 0' in r.stdout
    r = subprocess.run([sys.executable, "-m", "tclfleet.cli", "bridge", "--serial-port", "socket://127.0.0.1:1", "--check"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "cannot open" in r.stderr
