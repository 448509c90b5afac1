"""One error policy for every command: bad input is one line naming the thing, exit 2; a router
that cannot be reached is one line, exit 3, within the connection wait (``--connect-timeout``,
bounded by ``--duration``); no traceback and no Rust source paths of zenoh's build machine unless
``-vv``; unknown values of the documented environment variables exit 2. Real processes, real
(unreachable) loopback ports: nothing stands in for zenoh."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tclfleet.cli import main

ROOT = Path(__file__).resolve().parents[1]
DEAD = "tcp/127.0.0.1:1"          # loopback, nothing listens: connection refused
EXIT_USAGE, EXIT_UNREACHABLE = 2, 3


def tclfleet(*args: str, cwd: Path | None = None, env: dict | None = None, timeout: float = 60.0):
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-m", "tclfleet.cli", *args], capture_output=True, text=True,
                       timeout=timeout, cwd=cwd or ROOT, env={**os.environ, **(env or {})})
    return r, time.monotonic() - t0


def one_clean_line(stderr: str) -> str:
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, stderr
    assert "Traceback" not in stderr and ".rs:" not in stderr and ".cargo" not in stderr, stderr
    return lines[0]


@pytest.fixture
def keys(tmp_path) -> Path:
    assert main(["keys", "new", "--out", str(tmp_path / "fleet.key")]) == 0
    return tmp_path / "fleet.key"


@pytest.mark.parametrize("command", ["agent", "coordinator"])
def test_a_malformed_connect_endpoint_exits_2_naming_connect(tmp_path, keys, command):
    extra = ["--id", "a1"] if command == "agent" else ["--fleet", "f", "--command-key", str(keys),
                                                        "--store", str(tmp_path / "s.db")]
    r, _ = tclfleet(command, *extra, "--connect", "not-an-endpoint")
    assert r.returncode == EXIT_USAGE
    line = one_clean_line(r.stderr)
    assert "--connect" in line and "not-an-endpoint" in line, line
    assert not (tmp_path / "s.db").exists()


@pytest.mark.net
def test_coordinator_unreachable_router_exits_3_and_creates_no_store(tmp_path, keys):
    store = tmp_path / "store" / "s.db"
    r, took = tclfleet("coordinator", "--fleet", "f", "--command-key", str(keys), "--store", str(store),
                       "--connect", DEAD, "--connect-timeout", "1")
    assert r.returncode == EXIT_UNREACHABLE, r.stderr
    line = one_clean_line(r.stderr)
    assert DEAD in line and "reach" in line, line
    assert not store.exists() and not store.parent.exists()
    assert took < 12.0, took    # start-up (imports) + 1 s; was 8 attempts with back-off, ~11 s, then RuntimeError


@pytest.mark.net
def test_agent_unreachable_router_exits_3_within_its_duration():
    for mode in ("peer", "client"):   # peer: used to run unconnected and exit 0; client: 11.6 s, then exit 2
        r, took = tclfleet("agent", "--id", "a1", "--zenoh-mode", mode, "--connect", DEAD, "--duration", "3")
        assert r.returncode == EXIT_UNREACHABLE, (mode, r.stderr)
        line = one_clean_line(r.stderr)
        assert DEAD in line and "3 s" in line, line
        assert took < 8.0, (mode, took)
    r, took = tclfleet("agent", "--id", "a1", "--connect", DEAD, "--connect-timeout", "1")
    assert r.returncode == EXIT_UNREACHABLE and "1 s" in one_clean_line(r.stderr) and took < 6.0, (r.stderr, took)


def test_connect_timeout_is_documented_and_checked():
    for command in ("agent", "coordinator"):
        r, _ = tclfleet(command, "--help")
        assert r.returncode == 0 and "--connect-timeout" in r.stdout and "exit code 3" in " ".join(r.stdout.split())
    r, _ = tclfleet("agent", "--id", "a1", "--connect", DEAD, "--connect-timeout", "-1")
    assert r.returncode == EXIT_USAGE and "--connect-timeout" in one_clean_line(r.stderr)


def test_coordinator_with_a_public_only_key_exits_2_asking_for_the_signing_key(tmp_path, keys):
    store = tmp_path / "s.db"
    r, _ = tclfleet("coordinator", "--fleet", "f", "--command-key", str(keys) + ".pub", "--store", str(store),
                    "--connect", DEAD)
    assert r.returncode == EXIT_USAGE
    line = one_clean_line(r.stderr)
    assert "--command-key" in line and "public-only" in line and "signing key" in line, line
    assert not store.exists()


def test_pjm_hour_24_is_refused_with_the_range_the_help_gives(tmp_path, keys):
    from coordinator.regsignal import SignalError, pjm_hours, pjm_signal

    with pytest.raises(SignalError, match=r"choose from 16\.\.23$"):
        pjm_signal("2017-08-01", 24)
    assert max(h for _, h in pjm_hours()) == 23 and pjm_signal("2017-08-01", 23).duration == 3600.0
    r, _ = tclfleet("coordinator", "--fleet", "f", "--command-key", str(keys), "--store", str(tmp_path / "s.db"),
                    "--connect", DEAD, "--regulate", "pjm:2017-08-01:24")
    assert r.returncode == EXIT_USAGE
    line = one_clean_line(r.stderr)
    assert "--regulate" in line and "16..23" in line and "16..24" not in line, line
    r, _ = tclfleet("regulate", str(ROOT / "tclfleet" / "scenarios" / "case1.toml"), "--signal", "pjm:2017-08-01:24",
                    "-o", str(tmp_path / "run"))
    assert r.returncode == EXIT_USAGE and "16..23" in one_clean_line(r.stderr)
    assert not (tmp_path / "run").exists()
    r, _ = tclfleet("regulate", "--help")
    assert "16..23" in r.stdout


@pytest.mark.parametrize("var,value,allowed", [
    ("TCLFLEET_LOG_LEVEL", "loud", "debug, info, warning, error, critical"),
    ("TCLFLEET_NUMBA", "maybe", "0, 1"),
])
def test_unknown_values_of_documented_environment_variables_exit_2(var, value, allowed, monkeypatch, capsys):
    monkeypatch.setenv(var, value)
    assert main(["delay", "--n", "4"]) == EXIT_USAGE
    line = one_clean_line(capsys.readouterr().err)
    assert var in line and repr(value) in line and allowed in line, line
    monkeypatch.setenv(var, "1" if var == "TCLFLEET_NUMBA" else "INFO")   # known values still run
    assert main(["delay", "--n", "4"]) == 0


def test_numba_variable_is_checked_where_it_is_read():
    r = subprocess.run([sys.executable, "-c", "import tclfleet.sim.kernels"], capture_output=True, text=True,
                       env={**os.environ, "TCLFLEET_NUMBA": "maybe"}, timeout=60)
    assert r.returncode != 0 and "TCLFLEET_NUMBA='maybe'" in r.stderr


def test_an_internal_error_is_one_line_exit_1_and_its_traceback_needs_vv(tmp_path, monkeypatch, capsys):
    import edge_agent.fleetkeys as fk

    def broken(*a, **k):
        raise RuntimeError("Json5Err(Message { msg: \"boom\" }) at /root/.cargo/git/checkouts/z/src/api/config.rs:86.")
    monkeypatch.setattr(fk, "generate_key", broken)
    assert main(["keys", "new", "--out", str(tmp_path / "k.key")]) == 1
    line = one_clean_line(capsys.readouterr().err)
    assert "RuntimeError" in line and "boom" in line and "-vv" in line, line
    with pytest.raises(RuntimeError, match="config.rs"):
        main(["keys", "new", "--out", str(tmp_path / "k.key"), "-vv"])


def test_commands_without_their_own_endpoint_check_get_the_same_policy():
    """`tclfleet bridge` parses no endpoint itself: zenoh's refusal reaches the top level, which
    names it in one line, exit 2 (it was a traceback, exit 1)."""
    r, _ = tclfleet("bridge", "--serial-port", "socket://127.0.0.1:1", "--connect", "not-an-endpoint")
    assert r.returncode == EXIT_USAGE
    line = one_clean_line(r.stderr)
    assert "endpoint" in line and "not-an-endpoint" in line, line


@pytest.mark.parametrize("given", [True, False], ids=["--state-dir", "default"])
def test_the_bridge_keeps_its_sequences_and_refuses_a_torn_state_file(tmp_path, keys, given):
    """With a command key the bridge keeps its agents' last sequences in a state dir (given, or
    $TCLFLEET_STATE_DIR/bridge-<prefix> by default): a torn file there is exit 2 naming it, before
    any serial port or router is touched (it never persisted them: a replay after a restart was
    obeyed)."""
    sd = tmp_path / "s" if given else tmp_path / "states" / "bridge-uno"
    sd.mkdir(parents=True)
    torn = sd / "default.lastseq.json"
    torn.write_text('{"tclfleet_seq": 2, "last')
    flags = ["--state-dir", str(sd)] if given else []
    r, _ = tclfleet("bridge", "--serial-port", "socket://127.0.0.1:1", "--command-key", str(keys), *flags,
                    "--connect", "tcp/127.0.0.1:1", env={"TCLFLEET_STATE_DIR": str(tmp_path / "states")})
    assert r.returncode == EXIT_USAGE, r.stderr
    assert str(torn) in one_clean_line(r.stderr)


def test_keys_grant_signs_a_host_grant_and_refuses_a_public_key(tmp_path, keys):
    from edge_agent.fleetkeys import load_key, make_keyring
    from edge_agent.grants import verify_grant

    out = tmp_path / "w2.grant"
    assert main(["keys", "grant", "--command-key", str(keys), "--fleet", "f", "--host-name", "w2", "--agents", "g0,g1",
                 "--out", str(out)]) == 0
    ring = make_keyring(load_key(str(keys) + ".pub"))
    assert verify_grant(out.read_bytes(), ring, "f", "w2") == {"g0", "g1"}
    r, _ = tclfleet("keys", "grant", "--command-key", str(keys) + ".pub", "--fleet", "f", "--host-name", "w2", "--agents", "g0",
                    "--out", str(tmp_path / "x.grant"))
    assert r.returncode == EXIT_USAGE and "public-only" in one_clean_line(r.stderr)
    assert not (tmp_path / "x.grant").exists()
