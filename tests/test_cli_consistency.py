"""One spelling per meaning across every ``tclfleet`` command: the argparse tree is walked and each
long flag is checked against a table of what it means; renamed flags keep only the hidden,
deprecated spellings listed here; the logging flags work before the subcommand; ``--json`` leaves
exactly one JSON document on stdout; the completion script parses in bash."""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tclbase.cliutil import deprecated_spellings
from tclbase.modes import MODES
from tclfleet.cli import build_parser, log_level, main
from tclfleet.completion import bash_script, command_tree, zsh_script

ROOT = Path(__file__).resolve().parents[1]

#: every long flag of every command -> what it means. A new flag goes here with its meaning; a
#: meaning already here must reuse its flag (test_no_two_flags_share_a_meaning).
MEANINGS = {
    "--agent-config": "agent TOML file to install",
    "--agent-interval": "least seconds between two state messages of one agent",
    "--agents": "agent ids",
    "--algorithm": "consensus algorithm",
    "--alpha": "phase separation α, rad",
    "--amplitude": "PJM regulation capacity, kW",
    "--arch": "DNN architecture",
    "--avrdude": "build with avr-gcc and upload with avrdude",
    "--base-topic": "MQTT base topic",
    "--batch-size": "training batch size",
    "--baud": "serial baud rate",
    "--bridge": "a serial bridge principal",
    "--broker": "MQTT broker URL",
    "--budget": "MQTT messages per second",
    "--bundle": "deploy bundle directory",
    "--ca-file": "CA bundle of an mqtts broker",
    "--capacity": "regulation capacity, fraction of the baseline",
    "--capacity-kw": "regulation capacity, kW",
    "--check": "check the board and exit",
    "--client": "a client certificate",
    "--client-id": "MQTT client id",
    "--clip": "clip unreachable requests",
    "--command-key": "the fleet's command key file (signing key where it signs, .pub where it verifies)",
    "--config": "the command's own TOML settings file",
    "--connect": "Zenoh endpoint to connect to",
    "--connect-timeout": "seconds to wait for a router",
    "--coordinator": "add the coordinator principal",
    "--coordinator-router": "router of the coordinator",
    "--d": "duty cycle",
    "--d-mean": "mean duty cycle",
    "--d-range": "range to draw duty cycles from",
    "--d-std": "std of the duty cycles",
    "--dashboard": "serve the live dashboard",
    "--dashboard-host": "address the dashboard serves on",
    "--dashboard-port": "port the dashboard serves on",
    "--data-seed": "dataset seed",
    "--days": "certificate validity, days",
    "--discovery-prefix": "Home Assistant discovery prefix",
    "--dry-run": "say what would be done, do nothing",
    "--duration": "stop after this many seconds",
    "--duty": "range of the per-fleet duty centre",
    "--duty-spread": "per-fleet half-spread of the duty cycles",
    "--ed25519": "an Ed25519 key",
    "--env": "PlatformIO environment",
    "--epoch": "fleet clock zero, unix seconds",
    "--epochs": "training epochs",
    "--f": "natural switching frequency, Hz",
    "--faults": "faults TOML file",
    "--fleet": "fleet name",
    "--fleet-interval": "period of the fleet sensors",
    "--fleets": "fleets of the closed-loop check",
    "--follow": "live load following signal",
    "--gain": "integral gain",
    "--gateway": "an MQTT gateway principal",
    "--gossip-period": "gossip round period",
    "--group": "services' group",
    "--harness": "add the test-harness principal",
    "--hmac": "an HMAC-SHA256 key",
    "--host": "address the dashboard serves on",   # `tclfleet dashboard`; `fleet run` prefixes it
    "--host-name": "a worker's host name",
    "--host-worker": "a host-transport worker principal",
    "--hosts": "hosts of the router certificate",
    "--id": "agent id",
    "--io": "the agents' [io] table: relay and sensors",
    "--initial-mode": "operating mode before any command",
    "--install": "install the toolchain",
    "--json": "the result as one JSON document on stdout",
    "--keepalive": "MQTT keep-alive",
    "--kid": "key id",
    "--lease-ms": "link lease",
    "--linger": "keep the dashboard up after the report",
    "--list": "list the boards",
    "--listen": "Zenoh endpoint to listen on",
    "--log-level": "stderr log level",
    "--lr": "learning rate",
    "--max-sessions": "router max sessions",
    "--method": "the method to run",
    "--metrics-addr": "address of the metrics endpoint",
    "--metrics-port": "port of the metrics endpoint",
    "--mode": "the fleet's operating mode (tclbase.modes)",
    "--model": "DNN model file",
    "--n": "number of TCLs",
    "--n-alpha": "α values per fleet",
    "--n-max": "largest fleet",
    "--n-min": "smallest fleet",
    "--n-step": "fleet size step",
    "--name": "principal name in a bundle",
    "--neighbours": "comma-separated neighbour ids",
    "--no-mtls": "TLS without client certificates",
    "--no-plots": "no PNG plots",
    "--no-progress": "no progress bar",
    "--only": "only these experiments",
    "--openadr-hold": "seconds the agents hold an OpenADR offer",
    "--openadr-report": "seconds between OpenADR reports",
    "--openadr-vtn": "OpenADR VTN URL",
    "--operator-key": "operator key file (signing key where it signs, .pub where it verifies)",
    "--out": "the file or folder the command writes",
    "--overwrite": "replace what the output already holds",
    "--p-base": "PJM base power, kW",
    "--p-cv": "std/mean of the TCL powers",
    "--p-norm": "requested P_norm, %",
    "--password-file": "broker password file",
    "--path-root": "root the installed files refer to",
    "--pin-log": "pin log file of the emulator",
    "--pjm-day": "PJM signal day",
    "--pjm-time-scale": "PJM signal seconds per fleet second",
    "--port": "TCP port a server listens on",
    "--power": "rated power of the TCLs, kW",
    "--power-range": "range to draw powers from",
    "--power-spread": "per-fleet relative half-spread of the powers",
    "--prefix": "agent id prefix of a board",
    "--python": "interpreter the units run",
    "--quick": "shorter runs",
    "--quiet": "less log output",
    "--random-slots": "random slot permutation",
    "--realtime": "throttle to real time",
    "--ref": "load-following reference",
    "--regulate": "regulation signal",
    "--request-timeout": "seconds to wait for the coordinator",
    "--request-ttl": "validity of a signed request",
    "--resign": "re-sign period",
    "--slot-hold": "how long an absent agent's phase slot is held",
    "--role": "role to install",
    "--root": "install root",
    "--router": "a router",
    "--run-name": "run name in the telemetry store",
    "--seed": "random seed",
    "--seq-file": "sequence number file",
    "--serial-port": "serial port of the board",
    "--settle": "settling time",
    "--signal": "regulation signal",
    "--signal-period": "seconds between signal frames",
    "--speedup": "fleet clock speed-up",
    "--state-dir": "directory of the sequence state",
    "--status-every": "seconds between JSON status lines",
    "--step": "replay seconds between frames",
    "--store": "SQLite telemetry store",
    "--target": "what the reference requests",
    "--telemetry-hz": "telemetry rate, Hz",
    "--threads": "compute threads (torch's; the simulator kernels')",
    "--ttl": "command lifetime",
    "--username": "broker user",
    "--vcd": "VCD trace file",
    "--ven-cert": "VEN certificate",
    "--ven-id": "VEN id",
    "--ven-key": "VEN certificate key",
    "--ven-name": "VEN name",
    "--verbose": "more log output",
    "--version": "print the version",
    "--vtn-ca": "CA bundle of the VTN",
    "--vtn-fingerprint": "fingerprint of the VTN certificate",
    "--window": "load-following window",
    "--worker": "a worker principal",
    "--zenoh-config": "Zenoh JSON5 config file",
    "--zenoh-log-level": "zenoh's own log level",
    "--zenoh-mode": "Zenoh session mode (peer, client)",
}
#: meanings two flags may share: the same server's address, spelled with the prefix where the
#: command serves more than one thing, and the regulation signal, which `coordinator --regulate`
#: both names and turns on
SHARED_MEANINGS = {("--dashboard-host", "--host"), ("--regulate", "--signal")}

#: (command, old spelling) -> new: the only deprecated spellings, accepted but hidden
DEPRECATED = {
    ("keys new", "--force"): "--overwrite",
    ("deploy certs", "--force"): "--overwrite",
    ("deploy init", "--force"): "--overwrite",
    ("keys grant", "--key"): "--command-key",
    ("coordinator", "--key"): "--command-key",
    ("dashboard", "--key"): "--command-key",
    ("coordinator", "--operator-pub"): "--operator-key",
    ("loadfollow", "--time-scale"): "--pjm-time-scale",
    ("firmware emulate", "--seconds"): "--duration",
    # shipped in systemd units already installed on hosts, though the spelling now means
    # something else elsewhere (a TCP port; a command's TOML file)
    ("bridge", "--port"): "--serial-port",
    ("flash", "--port"): "--serial-port",
    ("deploy router", "--config"): "--zenoh-config",
}
CLASHING_DEPRECATED = {("bridge", "--port"), ("flash", "--port"), ("deploy router", "--config")}

#: the commands that print a result, all with --json; the ones cheap enough to run here are
#: exercised by test_json_output_is_one_document
JSON_COMMANDS = {
    "simulate", "reproduce", "regulate", "loadfollow", "keys new", "keys show", "keys grant", "delay",
    "dnn train", "dnn evaluate", "dnn predict", "report", "deploy certs", "deploy init", "deploy install",
    "deploy check", "flash", "firmware build", "fleet run", "fleet report", "fleet clean",
}
#: commands that run until stopped (or pass their output through): no single result to print
SERVICES = {"agent", "coordinator", "mqtt-gateway", "dashboard", "bridge", "deploy router", "firmware emulate",
            "firmware pio", "completion"}

TINY_SCENARIO = """
name = "tiny"
seed = 1
[fleet]
n = 10
P = 1.66
Ts = 27.0
delta = 3.0
Ta = 32.0
f = [0.0029, 0.0033]
d = [0.422, 0.482]
[control]
W = 1e-5
[time]
duration = 600
"""


def leaves():
    """``(command, parser)`` of every subcommand that runs a handler."""
    for path, p in command_tree(build_parser()):
        if path and not any(isinstance(a, argparse._SubParsersAction) for a in p._actions):
            yield " ".join(path), p


def visible_options(p: argparse.ArgumentParser):
    return [a for a in p._actions if a.option_strings and a.help is not argparse.SUPPRESS]


def tclfleet(*args: str, cwd: Path | None = None):
    return subprocess.run([sys.executable, "-m", "tclfleet.cli", *args], capture_output=True, text=True,
                          timeout=120, cwd=cwd or ROOT, env={**os.environ, "TCLFLEET_LOG_LEVEL": ""})


def test_every_long_flag_has_its_meaning_in_the_table():
    used: dict[str, set[str]] = {}
    for cmd, p in [("", build_parser()), *leaves()]:
        for a in visible_options(p):
            for s in a.option_strings:
                if s.startswith("--") and s != "--help":
                    used.setdefault(s, set()).add(cmd or "(top level)")
    unknown = {s: sorted(c) for s, c in used.items() if s not in MEANINGS}
    assert not unknown, f"flags without a meaning in MEANINGS (reuse the flag of a meaning there): {unknown}"
    stale = set(MEANINGS) - set(used)
    assert not stale, f"MEANINGS lists flags no command has: {sorted(stale)}"


def test_no_two_flags_share_a_meaning():
    by_meaning: dict[str, list[str]] = {}
    for flag, meaning in MEANINGS.items():
        by_meaning.setdefault(meaning, []).append(flag)
    shared = {tuple(sorted(f)) for f in by_meaning.values() if len(f) > 1}
    assert shared <= SHARED_MEANINGS, f"one meaning, several spellings: {shared - SHARED_MEANINGS}"


def test_a_flag_takes_a_value_everywhere_or_nowhere():
    kinds: dict[str, dict[bool, list[str]]] = {}
    for cmd, p in leaves():
        for a in visible_options(p):
            for s in a.option_strings:
                kinds.setdefault(s, {}).setdefault(a.nargs != 0, []).append(cmd)
    mixed = {s: k for s, k in kinds.items() if len(k) > 1}
    assert not mixed, mixed


def test_short_flags_mean_what_their_long_flag_means():
    shorts: dict[str, set[str]] = {}
    for _, p in [("", build_parser()), *leaves()]:
        for a in visible_options(p):
            longs = [s for s in a.option_strings if s.startswith("--")]
            for s in a.option_strings:
                if not s.startswith("--"):
                    shorts.setdefault(s, set()).update(longs)
    assert shorts == {"-h": {"--help"}, "-v": {"--verbose"}, "-q": {"--quiet"}, "-o": {"--out"},
                      "-c": {"--config"}}, shorts
    for cmd, p in leaves():     # where the long flag is, its short one is too
        opts = p._option_string_actions
        for short, long in (("-o", "--out"), ("-c", "--config")):
            if long in opts and long in opts[long].option_strings:    # the flag itself, not a deprecated alias
                assert short in opts[long].option_strings, (cmd, long)


def test_zenoh_mode_and_the_fleet_mode_do_not_share_a_name():
    seen = set()
    for cmd, p in leaves():
        opts = p._option_string_actions
        if "--mode" in opts:
            assert tuple(opts["--mode"].choices) == MODES, cmd
            seen.add("--mode")
        if "--zenoh-mode" in opts:
            assert set(opts["--zenoh-mode"].choices) <= {"peer", "client", "router"}, cmd
            seen.add("--zenoh-mode")
        assert "--mode" not in deprecated_spellings(p), cmd
    assert seen == {"--mode", "--zenoh-mode"}


def test_deprecated_spellings_are_the_listed_ones_hidden_and_clash_only_where_shipped():
    found = {(cmd, old): new for cmd, p in leaves() for old, new in deprecated_spellings(p).items()}
    assert found == DEPRECATED
    script = bash_script(build_parser())
    for (cmd, old), new in DEPRECATED.items():
        p = dict(leaves())[cmd]
        assert old not in p.format_help().split() and new in p.format_help(), (cmd, old)
        assert p._option_string_actions[old] is p._option_string_actions[new]
        clashes = old in MEANINGS
        assert clashes == ((cmd, old) in CLASHING_DEPRECATED), (cmd, old)
    assert "--force" not in script and "--operator-pub" not in script and "--time-scale" not in script


def test_a_deprecated_spelling_works_with_one_warning_line(tmp_path):
    r = tclfleet("keys", "new", "-o", str(tmp_path / "k.key"), "--force")
    assert r.returncode == 0, r.stderr
    assert r.stderr.strip().splitlines() == ["tclfleet keys new: warning: --force is deprecated; use --overwrite"]
    r = tclfleet("keys", "grant", "--key", str(tmp_path / "k.key"), "--fleet", "f", "--host-name", "w",
                 "--agents", "a0", "-o", str(tmp_path / "w.grant"))
    assert r.returncode == 0 and (tmp_path / "w.grant").exists(), r.stderr    # a required flag: satisfied
    assert r.stderr.strip().splitlines() == ["tclfleet keys grant: warning: --key is deprecated; use --command-key"]


def test_the_logging_flags_work_before_the_subcommand_too():
    p = build_parser()
    cases = {(): logging.WARNING, ("-v",): logging.INFO, ("-vv",): logging.DEBUG, ("-q",): logging.ERROR,
             ("-qq",): logging.CRITICAL, ("--log-level", "error"): logging.ERROR}
    for flags, level in cases.items():
        before = p.parse_args([*flags, "delay", "--n", "4"])
        after = p.parse_args(["delay", "--n", "4", *flags])
        assert log_level(before) == log_level(after) == level, flags
    assert log_level(p.parse_args(["-v", "fleet", "run", "x.toml", "-v"])) == logging.DEBUG   # they add up
    assert log_level(p.parse_args(["-v", "delay", "--n", "4", "-q"])) == logging.WARNING
    for cmd, leaf in leaves():
        assert {"-v", "-q", "--log-level"} <= set(leaf._option_string_actions), cmd


def test_vv_before_the_subcommand_shows_the_traceback(tmp_path, monkeypatch):
    import edge_agent.fleetkeys as fk

    def broken(*a, **k):
        raise RuntimeError("boom")
    monkeypatch.setattr(fk, "generate_key", broken)
    assert main(["keys", "new", "-o", str(tmp_path / "k.key")]) == 1
    with pytest.raises(RuntimeError, match="boom"):
        main(["-vv", "keys", "new", "-o", str(tmp_path / "k.key")])


def test_the_commands_that_print_a_result_have_json():
    have = {cmd for cmd, p in leaves() if "--json" in p._option_string_actions}
    assert have == JSON_COMMANDS
    assert {cmd for cmd, _ in leaves()} == JSON_COMMANDS | SERVICES


def one_document(r: subprocess.CompletedProcess) -> dict:
    assert r.stdout.strip(), r.stderr
    return json.loads(r.stdout)   # the whole of stdout: one document and nothing else


def test_json_output_is_one_document(tmp_path):
    key = tmp_path / "fleet.key"
    doc = one_document(tclfleet("keys", "new", "-o", str(key), "--json"))
    assert doc["alg"] == "ed25519" and str(key) in doc["written"]
    assert one_document(tclfleet("keys", "show", str(key), "--json"))["kid"] == doc["kid"]
    doc = one_document(tclfleet("keys", "grant", "--command-key", str(key), "--fleet", "f", "--host-name", "w2",
                                "--agents", "a0,a1", "-o", str(tmp_path / "w2.grant"), "--json"))
    assert doc["agents"] == ["a0", "a1"]
    doc = one_document(tclfleet("delay", "--n", "4", "--p-norm", "5", "--alpha", "0.3", "--json"))
    assert doc["n"] == 4 and len(doc["p_norm"]) == 1 and len(doc["alpha"]) == 1
    (tmp_path / "tiny.toml").write_text(TINY_SCENARIO)
    r = tclfleet("-v", "simulate", str(tmp_path / "tiny.toml"), "--no-plots", "--no-progress", "-o",
                 str(tmp_path / "run"), "--json")
    doc = one_document(r)
    assert doc["run_folder"] == str(tmp_path / "run") and doc["metrics"] and r.returncode == 0
    bundle = tmp_path / "bundle"
    doc = one_document(tclfleet("deploy", "init", "--fleet", "demo", "-o", str(bundle), "--router", "hub=127.0.0.1",
                                "--agents", "a0", "--json"))
    assert doc["fleet"] == "demo" and doc["routers"] == ["hub"]
    doc = one_document(tclfleet("deploy", "install", "--bundle", str(bundle), "--root", str(tmp_path / "root"),
                                "--role", "router", "--name", "hub", "--json"))
    assert doc["unit"] == "tclfleet-router@hub" and doc["written"]
    cfg = next((tmp_path / "root").rglob("router-hub.json5"))
    assert one_document(tclfleet("deploy", "check", str(cfg), "--json"))["mode"] == "router"
    doc = one_document(tclfleet("deploy", "certs", "-o", str(tmp_path / "certs"), "--client", "a0", "--json"))
    assert {"ca", "client-a0"} <= set(doc) and doc["client-a0"]["cert"].endswith("client-a0.pem")
    doc = one_document(tclfleet("report", "--store", str(tmp_path / "none.db"), "--json"))
    assert doc["exit_code"] == 2 and doc["error"]                       # an error is a document too


def test_without_json_an_error_leaves_stdout_empty(tmp_path):
    r = tclfleet("keys", "show", str(tmp_path / "missing.key"))
    assert r.returncode == 2 and r.stdout == "" and len(r.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("shell", ["bash", "zsh"])
def test_completion_script_parses(shell, tmp_path):
    r = tclfleet("completion", shell)
    assert r.returncode == 0 and r.stdout.startswith("#"), r.stderr
    f = tmp_path / f"tclfleet.{shell}"
    f.write_text(r.stdout)
    assert subprocess.run(["bash", "-n", str(f)], capture_output=True, text=True).returncode == 0
    if shell == "zsh" and shutil.which("zsh"):
        assert subprocess.run(["zsh", "-n", str(f)], capture_output=True, text=True).returncode == 0
    assert r.stdout == (bash_script if shell == "bash" else zsh_script)(build_parser())


@pytest.mark.parametrize("line, expect, absent", [
    ("tclfleet fl", {"fleet", "flash"}, set()),
    ("tclfleet fleet r", {"run", "report"}, {"clean"}),
    ("tclfleet -v keys new --", {"--overwrite", "--json", "--out", "--kid"}, {"--force"}),
    ("tclfleet agent --zenoh-mode ", {"peer", "client"}, set()),
    ("tclfleet coordinator --mode ", set(MODES), set()),
    ("tclfleet coordinator --fleet f --comm", {"--command-key"}, set()),
    ("tclfleet fleet run --", {"--overwrite", "--json", "--dashboard", "--metrics-port"}, {"--zenoh-mode"}),
])
def test_completion_offers_the_tree(tmp_path, line, expect, absent):
    script = tmp_path / "c.bash"
    script.write_text(bash_script(build_parser()))
    words = line.split(" ")
    cmd = (f"source {script}; COMP_WORDS=({' '.join(repr(w) for w in words)}); COMP_CWORD={len(words) - 1}; "
           "_tclfleet; printf '%s\\n' \"${COMPREPLY[@]}\"")
    r = subprocess.run(["bash", "-c", cmd], capture_output=True, text=True, cwd=tmp_path, timeout=30)
    assert r.returncode == 0, r.stderr
    got = set(r.stdout.split())
    assert expect <= got and not absent & got, (line, got)
