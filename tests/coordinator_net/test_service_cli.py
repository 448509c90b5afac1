"""``tclfleet coordinator`` as a user runs it: a real process, real agents, the SQLite store."""

from __future__ import annotations

import math
import sqlite3
import subprocess
import sys
import time

from helpers.zenoh_net import client_factory

from edge_agent.config import AgentConfig
from edge_agent.fleetkeys import generate_key, save_key
from edge_agent.worker import Worker


def test_coordinator_command_drives_agents_and_records_the_store(fresh_router, tmp_path):
    ep = fresh_router
    key = generate_key(kid="k1")
    save_key(key, tmp_path / "fleet.key")
    db = tmp_path / "store.db"
    proc = subprocess.Popen([sys.executable, "-m", "tclfleet.cli", "coordinator", "--fleet", "cli", "--command-key",
                             str(tmp_path / "fleet.key"), "--connect", ep, "--speedup", "50", "--ttl", "5",
                             "--resign", "1", "--store", str(db), "--duration", "8"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    w = Worker(client_factory(ep), session_mode="shared").start()
    try:
        agents = [w.add_agent(AgentConfig(id=f"x{i}", fleet="cli", neighbours=[f"x{(i + 1) % 5}", f"x{(i - 1) % 5}"],
                                          f=0.003 + 1e-5 * i, d=0.45, speedup=50.0, telemetry_hz=4.0,
                                          command_key_file=str(tmp_path / "fleet.key"))) for i in range(5)]
        end = time.monotonic() + 15
        while time.monotonic() < end and not all(a.mode == "desync" and math.isclose(a.alpha, 2 * math.pi / 5)
                                                 for a in agents):
            time.sleep(0.1)
        assert all(a.mode == "desync" and math.isclose(a.alpha, 2 * math.pi / 5) for a in agents)
        assert sorted(a.slot for a in agents) == list(range(5))
        out, _ = proc.communicate(timeout=30)
    finally:
        w.stop()
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, out
    con = sqlite3.connect(db)
    assert con.execute("SELECT COUNT(*) FROM events WHERE kind = 'join'").fetchone()[0] >= 5
    assert con.execute("SELECT COUNT(*) FROM commands").fetchone()[0] >= 2
    assert con.execute("SELECT COUNT(*) FROM telemetry").fetchone()[0] > 20
    assert con.execute("SELECT COUNT(*) FROM p_agg").fetchone()[0] >= 3
    con.close()


def test_coordinator_cli_misuse_exits_2(tmp_path):
    exe = [sys.executable, "-m", "tclfleet.cli", "coordinator"]
    r = subprocess.run(exe + ["--fleet", "f", "--command-key", str(tmp_path / "missing.key"), "--connect", "tcp/127.0.0.1:1"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "--command-key" in r.stderr
    save_key(generate_key(kid="k"), tmp_path / "k.key")
    r = subprocess.run(exe + ["--fleet", "f", "--command-key", str(tmp_path / "k.key")], capture_output=True, text=True)
    assert r.returncode == 2 and "--connect" in r.stderr
    r = subprocess.run(exe + ["--fleet", "bad/name", "--command-key", str(tmp_path / "k.key"), "--connect", "tcp/1.2.3.4:1"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "fleet" in r.stderr
    r = subprocess.run(exe + ["--fleet", "f", "--command-key", str(tmp_path / "k.key"), "--connect", "tcp/127.0.0.1:1",
                              "--ttl", "1", "--resign", "5"], capture_output=True, text=True)
    assert r.returncode == 2 and "resign" in r.stderr
