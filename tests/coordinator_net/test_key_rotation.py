"""Key rotation (issue 25): a fleet provisioned ahead with the next key (``[command] next_key_file``)
obeys a coordinator that switches to it at once, under that key id's own last seq, so a leaked
old key's far-future sequence holds nobody back; ``tclfleet coordinator`` rotates on SIGHUP
(``systemctl reload``) when its key file holds a new key, and refuses a public-only one."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest
from helpers.zenoh_net import client_factory

from coordinator.service import Coordinator
from coordinator.service_config import CoordinatorConfig
from edge_agent.config import AgentConfig
from edge_agent.envelope import CommandSigner
from edge_agent.fleetkeys import generate_key, save_key
from edge_agent.worker import Worker
from tclfleet.fleet.procs import wait_until as wait_for

FLEET = "krot"
N = 6


def _agents(w: Worker, old_pub, new_pub, n: int = N, **kw):
    return [w.add_agent(AgentConfig(id=f"a{i}", fleet=FLEET,
                                    neighbours=sorted({f"a{(i + 1) % n}", f"a{(i - 1) % n}"} - {f"a{i}"}),
                                    seed=i, speedup=20.0, telemetry_hz=4.0, command_key_file=str(old_pub),
                                    command_next_key_file=None if new_pub is None else str(new_pub), **kw))
            for i in range(n)]


@pytest.mark.timeout(90)
def test_a_rotated_key_is_obeyed_within_one_resign_period_even_after_a_leaked_key(fresh_router, tmp_path):
    ep = fresh_router
    client = client_factory(ep)
    old, new = generate_key(kid="krot-1"), generate_key(kid="krot-2")
    save_key(old, tmp_path / "old.key")
    save_key(new, tmp_path / "new.key")
    w = Worker(client, session_mode="shared").start()
    c = None
    try:
        agents = _agents(w, tmp_path / "old.key.pub", tmp_path / "new.key.pub")
        c = Coordinator(CoordinatorConfig(fleet=FLEET, key=old, speedup=20.0, mode="desync", ttl_s=10.0,
                                          resign_every_s=2.0, seq_file=str(tmp_path / "c.seq")), client).start()
        assert wait_for(lambda: all(a.counters.get("cmd_applied", 0) >= 1 for a in agents), 20)
        # a leaked old key signs far ahead: refused (future), and it cannot hold the new key back
        with c.lock:
            body = {"epoch": c.epoch, "speedup": 20.0, "alpha": 1.0, "mode": "sync", "n": N, "slots": {}}
        leak = CommandSigner(old, None, FLEET)
        leak.last_seq = int((time.time() + 1e6) * 1e6)
        c._pub_cmd.put(leak.sign(body, ttl=30.0))
        assert wait_for(lambda: all(a.counters.get("cmd_rejected_future", 0) >= 1 for a in agents), 10)
        assert all(a.counters.get("cmd_next_key", 0) == 0 for a in agents)
        before = {a.id: a.counters.get("cmd_applied", 0) for a in agents}
        t0 = time.monotonic()
        assert c.rotate_key(new) == "krot-2"
        assert wait_for(lambda: all(a.counters.get("cmd_next_key", 0) >= 1 for a in agents), 10)
        lag = time.monotonic() - t0
        assert lag < c.cfg.resign_every_s, f"the new key was obeyed {lag:.2f} s after the rotation"
        assert all(a.counters["cmd_applied"] > before[a.id] for a in agents)
        assert c.signer.kid == "krot-2" and c.view.counters["key_rotations"] == 1
        # a public-only key cannot sign: nothing changes
        with pytest.raises(ValueError, match="public-only"):
            c.rotate_key(tmp_path / "new.key.pub")
    finally:
        if c is not None:
            c.stop()
        w.stop()


@pytest.mark.timeout(60)
def test_an_agent_without_the_next_key_refuses_the_rotated_one(fresh_router, tmp_path):
    """Rotation is only as good as its provisioning: an agent that was not given the next key
    counts the new key's commands as unknown_key and obeys none of them."""
    ep = fresh_router
    client = client_factory(ep)
    old, new = generate_key(kid="krot-1"), generate_key(kid="krot-2")
    save_key(old, tmp_path / "old.key")
    w = Worker(client, session_mode="shared").start()
    c = None
    try:
        agents = _agents(w, tmp_path / "old.key.pub", None, n=2)
        c = Coordinator(CoordinatorConfig(fleet=FLEET, key=new, speedup=20.0, mode="desync", ttl_s=10.0,
                                          resign_every_s=1.0), client).start()
        assert wait_for(lambda: all(a.counters.get("cmd_rejected_unknown_key", 0) >= 2 for a in agents), 20)
        assert all(a.counters.get("cmd_applied", 0) == 0 for a in agents)
    finally:
        if c is not None:
            c.stop()
        w.stop()


@pytest.mark.timeout(120)
def test_the_coordinator_service_rotates_on_sighup(fresh_router, tmp_path):
    """``tclfleet coordinator``: the key file replaced by a new key and SIGHUP: the agents obey the
    new key; a public-only key put there instead is refused with one line, and signing goes on."""
    ep = fresh_router
    client = client_factory(ep)
    old, new = generate_key(kid="krot-1"), generate_key(kid="krot-2")
    keyfile = tmp_path / "fleet.key"
    save_key(old, keyfile)
    save_key(old, tmp_path / "old.key")
    save_key(new, tmp_path / "new.key")
    w = Worker(client, session_mode="shared").start()
    env = dict(os.environ, TCLFLEET_STATE_DIR=str(tmp_path / "state"))
    proc = subprocess.Popen([sys.executable, "-m", "tclfleet.cli", "coordinator", "--fleet", FLEET, "--command-key",
                             str(keyfile), "--connect", ep, "--store", str(tmp_path / "c.sqlite"), "--mode",
                             "desync", "--speedup", "20", "--resign", "1", "--ttl", "10"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        agents = _agents(w, tmp_path / "old.key.pub", tmp_path / "new.key.pub", n=2)
        assert wait_for(lambda: all(a.counters.get("cmd_applied", 0) >= 1 for a in agents), 30)
        save_key(new, keyfile, overwrite=True)
        proc.send_signal(signal.SIGHUP)
        assert wait_for(lambda: all(a.counters.get("cmd_next_key", 0) >= 1 for a in agents), 15)
        (tmp_path / "fleet.key").unlink()
        (tmp_path / "fleet.key").write_bytes((tmp_path / "new.key.pub").read_bytes())
        proc.send_signal(signal.SIGHUP)
        n = min(a.counters["cmd_next_key"] for a in agents)
        assert wait_for(lambda: all(a.counters["cmd_next_key"] >= n + 2 for a in agents), 15)   # still signing
        assert proc.poll() is None
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            _, err = proc.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            _, err = proc.communicate()
        w.stop()
    assert "signing key rotated to 'krot-2'" in err
    assert "reload" in err and "still signing with 'krot-2'" in err
    assert "Traceback" not in err
