"""`tclfleet dashboard --connect`: a running fleet (router, `tclfleet coordinator`, real agents over
Zenoh) watched through the dashboard's event stream; misuse exits 2."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import time
import urllib.request

from helpers.zenoh_net import client_factory

from edge_agent.config import AgentConfig
from edge_agent.envelope import CommandSigner
from edge_agent.fleetkeys import generate_key, save_key
from edge_agent.worker import Worker
from tclbase import keyexpr
from tclbase.zsession import open_session


def _frames(url: str, until, timeout_s: float = 30.0):
    """Read the page's event stream until ``until(message)`` holds; returns the messages read."""
    base, token = url.split("/?token=")
    req = urllib.request.Request(f"{base}/api/stream?token={token}")
    got = []
    end = time.monotonic() + timeout_s
    with urllib.request.urlopen(req, timeout=10) as r:
        data = None
        for raw in r:
            line = raw.decode().rstrip("\n")
            if line.startswith("data: "):
                data = json.loads(line[6:])
            elif line == "" and data is not None:
                got.append(data)
                if until(data, got):
                    return got
                data = None
            assert time.monotonic() < end, f"timed out; last: {got[-1] if got else None}"
    return got


def test_dashboard_connect_shows_a_running_fleet(fresh_router, tmp_path):
    ep = fresh_router
    key = generate_key(kid="k1")
    save_key(key, tmp_path / "fleet.key")
    pub = tmp_path / "fleet.key.pub"
    coord = subprocess.Popen([sys.executable, "-m", "tclfleet.cli", "coordinator", "--fleet", "dash", "--command-key",
                              str(tmp_path / "fleet.key"), "--connect", ep, "--speedup", "50", "--ttl", "5",
                              "--resign", "1", "--store", str(tmp_path / "store.db"), "--duration", "40"],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    dash = subprocess.Popen([sys.executable, "-m", "tclfleet.cli", "dashboard", "--connect", ep, "--fleet", "dash",
                             "--command-key", str(pub), "--duration", "40"], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                            text=True)
    w = Worker(client_factory(ep), session_mode="shared").start()
    s = None
    try:
        agents = [w.add_agent(AgentConfig(id=f"x{i}", fleet="dash", neighbours=[f"x{(i + 1) % 5}", f"x{(i - 1) % 5}"],
                                          f=0.003 + 1e-5 * i, d=0.45, speedup=50.0, telemetry_hz=4.0,
                                          command_key_file=str(pub))) for i in range(5)]
        m = re.search(r"dashboard: (\S+)", dash.stdout.readline())
        assert m
        url = m.group(1)
        got = _frames(url, lambda d, _: d["frame"]["live"] == 5 and d["frame"]["cmd"]["valid"] >= 2
                      and d["frame"]["cmd"]["mode"] == "desync")
        fr = got[-1]["frame"]
        assert fr["n_agents"] == 5 and fr["T"] is not None and fr["base"] > 0
        assert abs(fr["base"] - sum(a.cfg.P * a.cfg.d for a in agents)) < 1e-6 * fr["base"] + 1e-9
        assert 0 <= fr["p_agg"] <= 5 * max(a.cfg.P for a in agents)
        # a command signed by a stranger: the page shows it rejected, never as a command
        s = open_session(client_factory(ep))
        forged = CommandSigner(generate_key(kid="k1"), "k1", "dash").sign(
            {"epoch": 0.0, "speedup": 50.0, "alpha": 1.0, "mode": "sync", "n": 5, "slots": {}}, ttl=30)
        s.put(keyexpr.cmd_state("dash"), forged)
        # a message carries the events up to its sending and the frame of the last tick (≤ 0.5 s older):
        # the rejection shows as an event first, in the frame's count by the next tick
        got = _frames(url, lambda d, seen: d["frame"]["cmd"]["rejected"] >= 1
                      and any(e["kind"] == "command_rejected" for x in seen for e in x["events"]))
        assert got[-1]["frame"]["cmd"]["valid"] >= 2
        assert got[-1]["frame"]["cmd"]["mode"] == "desync"
        # an agent leaving: the live count follows its liveliness token
        w.remove_agent("x4")
        got = _frames(url, lambda d, _: d["frame"]["live"] == 4)
        assert got[-1]["frame"]["n_agents"] == 5
    finally:
        if s is not None:
            s.close()
        w.stop()
        for p in (dash, coord):
            p.terminate()
            p.wait(timeout=20)


def test_dashboard_misuse_exits_2(tmp_path):
    exe = [sys.executable, "-m", "tclfleet.cli", "dashboard"]
    cases = [
        ([], "RUN folder"),
        ([str(tmp_path)], "no recorded run"),
        (["--fleet", "f"], "--connect"),
        (["--fleet", "bad/name", "--connect", "tcp/127.0.0.1:1"], "--fleet"),
        ([str(tmp_path), "--fleet", "f"], "not both"),
        (["--fleet", "f", "--connect", "tcp/127.0.0.1:1", "--port", "70000"], "--port"),
        (["--fleet", "f", "--connect", "tcp/127.0.0.1:1", "--host", "nowhere"], "--host"),
        (["--fleet", "f", "--connect", "tcp/127.0.0.1:1", "--command-key", str(tmp_path / "missing.pub")], "--command-key"),
    ]
    for args, word in cases:
        r = subprocess.run(exe + args, capture_output=True, text=True, timeout=60)
        assert r.returncode == 2, (args, r.stdout, r.stderr)
        assert word in r.stderr, (args, r.stderr)
