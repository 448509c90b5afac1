"""Across restarts: a real agent process (``tclfleet agent``) over Zenoh keeps its last accepted
sequence numbers in its state dir, so a command captured before a SIGKILL and replayed to the
restarted agent is rejected (and counted as replayed) while it has not expired."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh
from agent_helpers import wait_for
from helpers.zenoh_net import client_factory

from edge_agent import wire
from edge_agent.envelope import CommandSigner
from edge_agent.fleetkeys import generate_key, save_key
from tclbase import keyexpr
from tclbase.zsession import open_session

REPO = Path(__file__).resolve().parents[2]
FLEET = "rp"


def start_agent(ep: str, pub: Path, state: Path, default_dir: bool = False) -> subprocess.Popen:
    """The agent with ``--state-dir state``, or (``default_dir``) with none and TCLFLEET_STATE_DIR
    set so that its default lands at ``state``."""
    flags = [] if default_dir else ["--state-dir", str(state)]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    if default_dir:
        env["TCLFLEET_STATE_DIR"] = str(state.parent)
    return subprocess.Popen([sys.executable, "-m", "tclfleet.cli", "agent", "--id", "r1", "--fleet", FLEET,
                             "--connect", ep, "--command-key", str(pub), *flags,
                             "--telemetry-hz", "10", "--initial-mode", "free"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)


@pytest.mark.parametrize("default_dir", [False, True], ids=["state-dir", "default-state-dir"])
def test_command_replayed_after_an_agent_restart_is_rejected(fresh_router, tmp_path, default_dir):
    """Also without ``--state-dir``: an agent with a command key keeps its sequences in its
    default state dir ($TCLFLEET_STATE_DIR/agent-<id>, else /var/lib/tclfleet/… for root, else XDG)."""
    ep = fresh_router
    me = open_session(client_factory(ep))
    key = generate_key(kid="coord")
    save_key(key, tmp_path / "fleet.key")
    pub, state = tmp_path / "fleet.key.pub", tmp_path / "state"
    if default_dir:
        state = tmp_path / "states" / "agent-r1"
    latest: dict = {}
    lock = threading.Lock()

    def on_tm(sample):
        try:
            tm = wire.decode_telemetry(sample.payload.to_bytes())
        except wire.Drop:
            return
        with lock:
            latest["cnt"] = tm["cnt"]

    def cnt(k: str) -> int:
        with lock:
            return latest.get("cnt", {}).get(k, 0)

    sub = me.declare_subscriber(keyexpr.telemetry(FLEET, "r1"), zenoh.handlers.Callback(on_tm, indirect=False))
    signer = CommandSigner(key, None, FLEET)

    def command(alpha: float) -> bytes:
        return signer.sign({"epoch": time.time(), "speedup": 1.0, "alpha": alpha, "mode": "desync", "n": 1,
                            "slots": {"r1": 0}}, ttl=3600.0)

    proc = start_agent(ep, pub, state, default_dir)
    try:
        assert wait_for(lambda: cnt("tx_telemetry") > 0, 30), "the agent never reported"
        captured = command(1.0)
        me.put(keyexpr.cmd_state(FLEET), captured)
        assert wait_for(lambda: cnt("cmd_applied") == 1, 10)
        stored = json.loads((state / f"{FLEET}.lastseq.json").read_text())
        assert stored["last_seq"][f"cmd:{signer.kid}"] == signer.last_seq   # per key id (rotation recovers)

        proc.send_signal(signal.SIGKILL)        # no graceful shutdown: the seq was on disk already
        proc.wait(10)
        with lock:
            latest.clear()
        proc = start_agent(ep, pub, state, default_dir)
        assert wait_for(lambda: cnt("tx_telemetry") > 0, 30), "the restarted agent never reported"
        me.put(keyexpr.cmd_state(FLEET), captured)  # the replay: signed, unexpired, but already used
        assert wait_for(lambda: cnt("cmd_rejected_replayed") == 1, 10)
        time.sleep(0.3)
        assert cnt("cmd_applied") == 0
        me.put(keyexpr.cmd_state(FLEET), command(2.0))   # a fresh command is still obeyed
        assert wait_for(lambda: cnt("cmd_applied") == 1, 10)
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
        sub.undeclare()
        me.close()


def test_unreadable_sequence_state_is_an_exit_2_naming_the_file(tmp_path):
    (tmp_path / "state").mkdir()
    bad = tmp_path / "state" / f"{FLEET}.lastseq.json"
    bad.write_text("{not json")
    save_key(generate_key(kid="c"), tmp_path / "fleet.key")
    r = subprocess.run([sys.executable, "-m", "tclfleet.cli", "agent", "--id", "r1", "--fleet", FLEET,
                        "--command-key", str(tmp_path / "fleet.key.pub"), "--state-dir", str(tmp_path / "state"),
                        "--connect", "tcp/127.0.0.1:9", "--duration", "1"],
                       capture_output=True, text=True, timeout=60, env={**os.environ, "PYTHONPATH": str(REPO)})
    assert r.returncode == 2 and str(bad) in r.stderr


def test_a_shared_worker_writes_the_sequence_once_per_command(fresh_router, tmp_path):
    """Agents hosted by one worker share one state file: one write per new seq, not one per agent;
    after the worker restarts, every hosted agent rejects the replay."""
    from edge_agent.config import AgentConfig
    from edge_agent.worker import Worker

    ep = fresh_router
    me = open_session(client_factory(ep))
    key = generate_key(kid="coord")
    save_key(key, tmp_path / "fleet.key")
    ids = [f"s{i}" for i in range(5)]

    def worker():
        w = Worker(client_factory(ep), session_mode="shared").start()
        ags = [w.add_agent(AgentConfig(id=i, fleet=FLEET, command_key_file=str(tmp_path / "fleet.key.pub"),
                                       state_dir=str(tmp_path / "state"), initial_mode="free")) for i in ids]
        return w, ags
    signer = CommandSigner(key, None, FLEET)
    raw = signer.sign({"epoch": time.time(), "speedup": 1.0, "alpha": 0.5, "mode": "desync", "n": 5,
                       "slots": {i: k for k, i in enumerate(ids)}}, ttl=3600.0)
    w, ags = worker()
    try:
        time.sleep(0.5)
        me.put(keyexpr.cmd_state(FLEET), raw)
        assert wait_for(lambda: all(a.counters["cmd_applied"] == 1 for a in ags), 10), [dict(a.counters) for a in ags]
        assert w.seq_store(str(tmp_path / "state"), FLEET).writes == 1
    finally:
        w.stop()
    w, ags = worker()
    try:
        time.sleep(0.5)
        me.put(keyexpr.cmd_state(FLEET), raw)
        assert wait_for(lambda: all(a.counters["cmd_rejected_replayed"] == 1 for a in ags), 10)
        assert all(a.counters["cmd_applied"] == 0 for a in ags)
    finally:
        w.stop()
        me.close()


def test_the_default_state_dir_follows_xdg_and_is_var_lib_for_root():
    from edge_agent.cli import default_state_dir

    assert default_state_dir("agent-a1", {}, euid=0) == Path("/var/lib/tclfleet/agent-a1")
    assert default_state_dir("agent-a1", {"TCLFLEET_STATE_DIR": "/s", "XDG_STATE_HOME": "/x"}, euid=0) == Path(
        "/s/agent-a1")
    assert default_state_dir("agent-a1", {"XDG_STATE_HOME": "/x"}, euid=1000) == Path("/x/tclfleet/agent-a1")
    assert default_state_dir("bridge-uno", {"HOME": "/home/u"}, euid=1000) == Path(
        "/home/u/.local/state/tclfleet/bridge-uno")


def test_a_worker_with_a_torn_state_file_refuses_to_start_naming_it(tmp_path):
    """A worker checks its agents' state files before it starts any agent: exit 2 naming the file
    (a torn file had left every agent rejecting every command, stuck in its initial mode)."""
    state = tmp_path / "state"
    state.mkdir()
    bad = state / f"{FLEET}.lastseq.json"
    bad.write_text('{"tclfleet_seq": 2, "last_seq": {"cmd:c"')
    save_key(generate_key(kid="c"), tmp_path / "fleet.key")
    spec = {"endpoints": ["tcp/127.0.0.1:9"], "session_mode": "shared",
            "agents": [{"id": "w1", "fleet": FLEET, "neighbours": [], "law": {},
                        "command_key_file": str(tmp_path / "fleet.key.pub"), "state_dir": str(state)}]}
    (tmp_path / "spec.json").write_text(json.dumps(spec))
    r = subprocess.run([sys.executable, "-m", "tclfleet.fleet.worker_main", str(tmp_path / "spec.json")],
                       capture_output=True, text=True, timeout=60, env={**os.environ, "PYTHONPATH": str(REPO)})
    assert r.returncode == 2 and str(bad) in r.stderr, (r.returncode, r.stderr)


def test_a_never_commanded_agent_falls_back_to_its_thermostat_after_the_command_ttl(monkeypatch):
    """An agent with a command key that never gets a valid command (all rejected, or none sent)
    leaves its initial mode after one command TTL for the local thermostat, counted."""
    from types import SimpleNamespace

    from edge_agent import agent as agent_mod
    from edge_agent.agent import Agent
    from edge_agent.config import AgentConfig

    cfg = AgentConfig(id="n1", fleet=FLEET, neighbours=[], initial_mode="sync", command_key=b"k" * 32)
    a = Agent(cfg, SimpleNamespace(session_mode="shared", epoch=time.time()), None)
    assert a.mode == "sync"
    a._check_expiry(time.time() + agent_mod.FIRST_COMMAND_TTL_S - 1.0)
    assert a.mode == "sync"
    a._check_expiry(time.time() + agent_mod.FIRST_COMMAND_TTL_S + 1.0)
    assert a.mode == "thermostat" and a.counters["cmd_never_fallback"] == 1
    plain = Agent(AgentConfig(id="n2", fleet=FLEET, neighbours=[], initial_mode="sync"),
                  SimpleNamespace(session_mode="shared", epoch=time.time()), None)
    plain._check_expiry(time.time() + 3600)
    assert plain.mode == "sync"        # no coordinator configured: nothing to wait for
