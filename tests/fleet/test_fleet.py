"""The fleet harness end to end: real processes over Zenoh, the nemesis, the checkers.

Three runs (≤ 60 agents, ~50 s each): one per hosting family with every nemesis, and a
deliberately broken run (plain Laplacian averaging under loss) that the consensus checker must
fail. After each run no process the harness started may be left."""

from __future__ import annotations

import json
import os
import tomllib
from pathlib import Path

import pytest
from helpers.fleet_toml import fleet_toml

from tclfleet.cli import main
from tclfleet.fleet.run import run_fleet
from tclfleet.fleet.scenario import parse_fleet_scenario
from tclfleet.sim.scenario import ScenarioError

PROCESSES = fleet_toml("""
name = "t_processes"
seed = 5
duration_s = 56
[fleet]
n = 24
hosting = "processes"
spawn_pace_s = 0.03
[[phases]]
t_s = 0
mode = "desync"
[[nemesis]]
t_s = 4
fault = "kill"
count = 3
restart_after_s = 9
[[nemesis]]
t_s = 23
fault = "stop"
count = 2
duration_s = 3
[[nemesis]]
t_s = 30
fault = "coordinator_restart"
down_s = 2
[[nemesis]]
t_s = 36
fault = "churn"
leave = 2
join = 2
[[nemesis]]
t_s = 46
fault = "forge"
count = 2
[checkers]
converge_within_s = 8
settle_s = 18
""")

SHARED = fleet_toml("""
name = "t_shared"
seed = 6
duration_s = 52
[fleet]
n = 60
hosting = "shared"
agents_per_worker = 20
[[phases]]
t_s = 0
mode = "desync"
[[nemesis]]
t_s = 3
fault = "links"
duration_s = 10
drop = 0.2
delay_ms = 50
jitter_ms = 25
dup = 0.05
reorder = 0.05
[[nemesis]]
t_s = 21
fault = "partition"
fraction = 0.3
duration_s = 5
[[nemesis]]
t_s = 34
fault = "skew"
count = 5
offset_s = 0.3
skew_ppm = 2000
duration_s = 4
[[nemesis]]
t_s = 41
fault = "router_restart"
down_s = 2
[checkers]
converge_within_s = 8
settle_s = 18
""")

BROKEN = fleet_toml("""
name = "t_broken"
seed = 7
duration_s = 25
[fleet]
n = 20
hosting = "shared"
agents_per_worker = 20
[consensus]
algorithm = "laplace"
[[phases]]
t_s = 0
mode = "sync"
[[nemesis]]
t_s = 0
fault = "links"
duration_s = 25
drop = 0.3
[checkers]
enabled = ["consensus", "accounting", "desync"]
converge_within_s = 20
settle_s = 8
""")


def leftovers(tag: str) -> list[int]:
    pids = []
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                cmd = (p / "cmdline").read_bytes().decode(errors="replace")
            except OSError:
                continue
            # forked agent processes carry the fork server's command line, labelled with the run folder
            if tag in cmd and any(k in cmd for k in ("worker_main", "coord_main", "fleet.router", "fleet.forkserver")):
                pids.append(int(p.name))
    return pids


def run(text: str, tmp_path: Path):
    sc = parse_fleet_scenario(tomllib.loads(text))
    out = tmp_path / sc.name
    ok, out = run_fleet(sc, out, progress=False)
    verdicts = {v["name"]: v for v in json.loads((out / "verdicts.json").read_text())["verdicts"]}
    assert not leftovers(str(tmp_path)), "processes left running after the run"
    return ok, out, verdicts


@pytest.mark.slow
def test_processes_hosting_with_kills_stops_restarts_churn_and_forgery(tmp_path):
    ok, out, v = run(PROCESSES, tmp_path)
    assert ok, {k: x["summary"] for k, x in v.items() if not x["passed"]}
    # the run folder holds the history, the report and its plots
    for f in ("history.sqlite", "report.md", "check_consensus.png", "check_desync.png", "verdicts.json"):
        assert (out / f).exists()
    heals = v["consensus"]["details"]["heals"]
    assert len(heals) >= 3 and all(h["converged_after_s"] is not None for h in heals)
    cs = v["command_safety"]["details"]
    assert cs["forged_sent"] >= 2 and cs["rejected"]["cmd_rejected_bad_signature"] > 0
    assert cs["rejected"]["cmd_rejected_replayed"] > 0
    # the fleet report command re-judges the same history
    assert main(["fleet", "report", str(out)]) == 0


@pytest.mark.slow
def test_shared_hosting_with_link_faults_partition_skew_and_router_restart(tmp_path):
    ok, out, v = run(SHARED, tmp_path)
    assert ok, {k: x["summary"] for k, x in v.items() if not x["passed"]}
    tot = v["accounting"]["details"]["totals"]
    assert tot["nemesis"] > 1000 and tot["dup"] > 0   # the link faults really were injected


@pytest.mark.slow
def test_checker_fails_on_plain_averaging_under_loss(tmp_path):
    ok, out, v = run(BROKEN, tmp_path)
    assert not ok
    assert not v["consensus"]["passed"]
    # Laplacian averaging loses mass on every dropped exchange, so its mean random-walks away from
    # the true one. The walk grows with the number of lossy rounds: ~1e-3 on a quiet machine,
    # ~7e-5 and 7.2e-6 seen on a loaded two-lane run. Beyond ε (1e-6) is what fails the checker;
    # DA's error under the same loss is ~1e-9.
    assert v["consensus"]["details"]["final_error"] > 1e-6
    assert v["accounting"]["passed"]
    # the fleet ran synchronised: judged as if it had been told to desynchronise, the desync checker fails
    from tclfleet.fleet.checkers import run_checkers

    sc = parse_fleet_scenario(tomllib.loads(BROKEN.replace('mode = "sync"', 'mode = "desync"')))
    desync = {x.name: x for x in run_checkers(out / "history.sqlite", sc)}["desync"]
    assert not desync.passed and desync.details["phases"][0]["fluct_pct"] > 60


@pytest.mark.parametrize("patch, field", [
    (("n = 24", "n = 1"), "fleet.n"),
    (("hosting = \"processes\"", "hosting = \"threads\""), "fleet.hosting"),
    (("fault = \"stop\"", "fault = \"meteor\""), "nemesis[1].fault"),
    (("count = 3", "count = 3\nbogus = 1"), "nemesis[0].bogus"),
    (("t_s = 46", "t_s = 460"), "nemesis[4].t_s"),
    (("speedup = 20", "speedup = -1"), "clock.speedup"),
])
def test_bad_fleet_scenarios_are_refused_naming_the_field(tmp_path, capsys, patch, field):
    text = PROCESSES.replace(*patch, 1)
    with pytest.raises(ScenarioError) as e:
        parse_fleet_scenario(tomllib.loads(text))
    assert e.value.field == field
    p = tmp_path / "sc.toml"
    p.write_text(text)
    assert main(["fleet", "run", str(p), "-o", str(tmp_path / "out"), "--no-progress"]) == 2
    assert f"'{field}'" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
    assert os.listdir(tmp_path) == ["sc.toml"]


MULTIHOST = fleet_toml("""
name = "t_multihost"
seed = 8
duration_s = 30
[fleet]
n = 30
hosting = "shared"
agents_per_worker = 10
[router]
count = 2
[[phases]]
t_s = 0
mode = "desync"
[[nemesis]]
t_s = 2
fault = "kill_worker"
count = 1
[checkers]
enabled = ["consensus", "command_safety", "liveness", "accounting"]
converge_within_s = 10
""")


@pytest.mark.slow
def test_two_routers_linked_router_to_router_carry_one_fleet(tmp_path):
    ok, out, v = run(MULTIHOST, tmp_path)
    info = json.loads((out / "run.json").read_text())
    assert len(info["sites"]) == 2 and set(info["worker_site"].values()) == set(info["sites"])
    assert ok, {k: x["summary"] for k, x in v.items() if not x["passed"]}
    # agents on both routers converged together after a whole worker was killed
    assert v["consensus"]["details"]["final_error"] < 1e-6


@pytest.mark.slow
def test_terminated_twice_mid_spawn_leaves_no_process_and_no_run_folder(tmp_path):
    """SIGTERM while the agents come up, then SIGTERM and SIGINT again during the clean-up
    (Ctrl-C twice, `timeout` forwarding a TERM): every process ends, no half-written run folder."""
    import signal
    import subprocess
    import sys
    import time

    sc = tmp_path / "sc.toml"
    sc.write_text(fleet_toml(PROCESSES, base=None, fleet={"n": 60, "spawn_pace_s": 0.1}))
    out = tmp_path / "run"
    cli = "import sys; from tclfleet.cli import main; sys.exit(main(sys.argv[1:]))"
    p = subprocess.Popen([sys.executable, "-c", cli, "fleet", "run", str(sc), "-o", str(out), "--no-progress"],
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    time.sleep(4.0)   # the fork server is up and some agents are opening their sessions
    assert leftovers(str(tmp_path)) or p.poll() is None
    p.send_signal(signal.SIGTERM)
    time.sleep(0.2)
    p.send_signal(signal.SIGTERM)
    time.sleep(0.2)
    if p.poll() is None:
        p.send_signal(signal.SIGINT)
    p.communicate(timeout=60)
    assert p.returncode != 0
    deadline = time.monotonic() + 10
    while leftovers(str(tmp_path)) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not leftovers(str(tmp_path))
    assert not out.exists()
