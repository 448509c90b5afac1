"""``tclfleet agent``: TOML + flags + Zenoh JSON5, misuse exits 2, a real run prints its state."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from edge_agent.config import AgentConfig, agent_config, load_toml
from tclbase.errors import ConfigError

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "edge_agent" / "examples" / "agent.toml"


def run(*args: str, timeout: float = 30.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "tclfleet.cli", "agent", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


def test_example_files_load():
    cfg = agent_config(load_toml(EXAMPLE), EXAMPLE.parent)
    assert cfg.id == "a0" and cfg.algorithm == "ratio" and cfg.R > 0
    faults = load_toml(ROOT / "edge_agent" / "examples" / "faults.toml")["faults"]
    from edge_agent.faults import FaultSpec
    assert FaultSpec.from_dict(faults).default.drop == 0.2
    import zenoh
    for f in ("agent-peer", "agent-client"):
        assert zenoh.Config.from_file(str(ROOT / "deploy" / "zenoh" / f"{f}.json5")).get_json("mode") in ('"peer"',
                                                                                                 '"client"')


@pytest.mark.parametrize("text,msg", [
    ("[agent]\nid = 'x'\n[bogus]\n", ": bogus: unknown key"),
    ("[agent]\nid = 'x'\ncolour = 1\n", "agent.colour: unknown key"),
    ("[agent]\nid = 'x/y'\n", "agent.id: expected a name"),
    ("[agent]\nid = 'x'\n[tcl]\nd = 1.5\n", "tcl.d: Expected `float` < 1.0 (natural duty cycle)"),
    ("[agent]\nid = 'x'\n[consensus]\nalgorithm = 'magic'\n", "consensus.algorithm: Invalid enum value 'magic': use one of"),
    ("[agent]\nid = 'x'\n[faults.default]\ndrop = 3\n", "faults.default.drop: Expected `float` <= 1.0 (probability)"),
    ("[agent]\nid = 'x'\n[law]\nsamples_per_tick = true\n", "law.samples_per_tick: Expected `int`, got `bool`"),
    ("[agent]\nid = 'x'\n[zenoh]\nconnect = 'tcp/127.0.0.1:7447'\n", "zenoh.connect: Expected `array`"),
    ("[agent]\nid = 'x'\n[command]\nnext_key_file = 'n.pub'\n", "command.next_key_file: needs key_file"),
])
def test_bad_config_exits_2(tmp_path, text, msg):
    p = tmp_path / "a.toml"
    p.write_text(text)
    r = run("-c", str(p))
    assert r.returncode == 2 and msg in r.stderr, r.stderr
    with pytest.raises(ConfigError):
        agent_config(load_toml(p))


def test_bad_zenoh_file_exits_2(tmp_path):
    z = tmp_path / "z.json5"
    z.write_text("{ mode: ")
    r = run("--id", "x", "--zenoh-config", str(z))
    assert r.returncode == 2 and "zenoh config" in r.stderr


def test_agent_runs_from_example_with_flags(router):
    r = run("-c", str(EXAMPLE), "--id", "cli0", "--fleet", "cli", "--neighbours", "", "--zenoh-mode", "client",
            "--connect", router, "--duration", "2", "--status-every", "0.5", "--speedup", "100")
    assert r.returncode == 0, r.stderr
    lines = [json.loads(x) for x in r.stdout.splitlines()]
    assert lines[0]["agent"] == "cli0" and lines[0]["neighbours"] == []
    status = lines[1:]
    assert len(status) >= 2 and status[-1]["mode"] == "sync" and status[-1]["t"] > 0
    assert AgentConfig(id="cli0").f == lines[0]["f_nat"]


def test_wmsr_option_selects_the_resilient_consensus(tmp_path):
    from edge_agent.agent import Agent
    from edge_agent.resilient import ResilientConsensus
    from edge_agent.worker import Worker

    p = tmp_path / "w.toml"
    p.write_text("[agent]\nid = 'w'\n[consensus]\nalgorithm = 'wmsr'\nf_byzantine = 2\n")
    cfg = agent_config(load_toml(p))
    a = Agent(cfg, Worker(lambda: None), session=None)   # never started: no network needed
    assert isinstance(a.cons, ResilientConsensus) and a.cons.F == 2 and a.gossip_mode == 1
    with pytest.raises(ConfigError):
        AgentConfig(id="w", algorithm="wmsr", f_byzantine=-1)


def test_a_next_key_with_the_current_key_id_exits_2(tmp_path):
    """A rotation needs a new key id: the same kid twice would share one last seq."""
    from edge_agent.fleetkeys import generate_key, save_key

    save_key(generate_key(kid="k"), tmp_path / "a.key")
    save_key(generate_key(kid="k"), tmp_path / "b.key")
    p = tmp_path / "a.toml"
    p.write_text(f"[agent]\nid = 'x'\n[command]\nkey_file = '{tmp_path}/a.key.pub'\n"
                 f"next_key_file = '{tmp_path}/b.key.pub'\n")
    r = run("-c", str(p), "--duration", "1")
    assert r.returncode == 2 and "command.next_key_file" in r.stderr and "new key id" in r.stderr, r.stderr
