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

import zenoh
from agent_helpers import free_port, wait_for

from edge_agent import keys, wire
from edge_agent.config import zenoh_config
from edge_agent.envelope import CommandSigner
from edge_agent.fleetkeys import generate_key, save_key
from edge_agent.worker import open_session

REPO = Path(__file__).resolve().parents[2]
FLEET = "rp"


def start_agent(ep: str, pub: Path, state: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "tclfleet.cli", "agent", "--id", "r1", "--fleet", FLEET,
                             "--connect", ep, "--command-key", str(pub), "--state-dir", str(state),
                             "--telemetry-hz", "10", "--initial-mode", "free"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONPATH": str(REPO)})


def test_command_replayed_after_an_agent_restart_is_rejected(tmp_path):
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = open_session(lambda: zenoh_config(mode="router", listen=[ep]))
    me = open_session(lambda: zenoh_config(mode="client", connect=[ep]))
    key = generate_key(kid="coord")
    save_key(key, tmp_path / "fleet.key")
    pub, state = tmp_path / "fleet.key.pub", tmp_path / "state"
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

    sub = me.declare_subscriber(keys.telemetry(FLEET, "r1"), zenoh.handlers.Callback(on_tm, indirect=False))
    signer = CommandSigner(key, None, FLEET)

    def command(alpha: float) -> bytes:
        return signer.sign({"epoch": time.time(), "speedup": 1.0, "alpha": alpha, "mode": "desync", "n": 1,
                            "slots": {"r1": 0}}, ttl=3600.0)

    proc = start_agent(ep, pub, state)
    try:
        assert wait_for(lambda: cnt("tx_telemetry") > 0, 30), "the agent never reported"
        captured = command(1.0)
        me.put(keys.cmd_state(FLEET), captured)
        assert wait_for(lambda: cnt("cmd_applied") == 1, 10)
        stored = json.loads((state / f"{FLEET}.lastseq.json").read_text())
        assert stored["last_seq"][f"cmd:{signer.kid}"] == signer.last_seq   # per key id (rotation recovers)

        proc.send_signal(signal.SIGKILL)        # no graceful shutdown: the seq was on disk already
        proc.wait(10)
        with lock:
            latest.clear()
        proc = start_agent(ep, pub, state)
        assert wait_for(lambda: cnt("tx_telemetry") > 0, 30), "the restarted agent never reported"
        me.put(keys.cmd_state(FLEET), captured)  # the replay: signed, unexpired, but already used
        assert wait_for(lambda: cnt("cmd_rejected_replayed") == 1, 10)
        time.sleep(0.3)
        assert cnt("cmd_applied") == 0
        me.put(keys.cmd_state(FLEET), command(2.0))   # a fresh command is still obeyed
        assert wait_for(lambda: cnt("cmd_applied") == 1, 10)
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
        sub.undeclare()
        me.close()
        router.close()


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


def test_a_shared_worker_writes_the_sequence_once_per_command(tmp_path):
    """Agents hosted by one worker share one state file: one write per new seq, not one per agent;
    after the worker restarts, every hosted agent rejects the replay."""
    from edge_agent.config import AgentConfig
    from edge_agent.worker import Worker

    ep = f"tcp/127.0.0.1:{free_port()}"
    router = open_session(lambda: zenoh_config(mode="router", listen=[ep]))
    me = open_session(lambda: zenoh_config(mode="client", connect=[ep]))
    key = generate_key(kid="coord")
    save_key(key, tmp_path / "fleet.key")
    ids = [f"s{i}" for i in range(5)]

    def worker():
        w = Worker(lambda: zenoh_config(mode="client", connect=[ep]), session_mode="shared").start()
        ags = [w.add_agent(AgentConfig(id=i, fleet=FLEET, command_key_file=str(tmp_path / "fleet.key.pub"),
                                       state_dir=str(tmp_path / "state"), initial_mode="free")) for i in ids]
        return w, ags
    signer = CommandSigner(key, None, FLEET)
    raw = signer.sign({"epoch": time.time(), "speedup": 1.0, "alpha": 0.5, "mode": "desync", "n": 5,
                       "slots": {i: k for k, i in enumerate(ids)}}, ttl=3600.0)
    w, ags = worker()
    try:
        time.sleep(0.5)
        me.put(keys.cmd_state(FLEET), raw)
        assert wait_for(lambda: all(a.counters["cmd_applied"] == 1 for a in ags), 10), [dict(a.counters) for a in ags]
        assert w.seq_store(str(tmp_path / "state"), FLEET).writes == 1
    finally:
        w.stop()
    w, ags = worker()
    try:
        time.sleep(0.5)
        me.put(keys.cmd_state(FLEET), raw)
        assert wait_for(lambda: all(a.counters["cmd_rejected_replayed"] == 1 for a in ags), 10)
        assert all(a.counters["cmd_applied"] == 0 for a in ags)
    finally:
        w.stop()
        me.close()
        router.close()
