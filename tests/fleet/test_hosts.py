"""Real network faults: a fleet on emulated hosts (network namespaces, tclfleet.fleet.netns), with
packets really dropped by nftables, a host partition and a router kill — judged by the checkers,
the consensus checker per connected component while the hosts are cut apart. Root only (CI runs
as root; this never skips)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from helpers.fleet_toml import fleet_scenario, fleet_toml

from tclbase.schema.fleet import FleetHosts
from tclfleet.fleet.netns import leftovers
from tclfleet.fleet.run import run_fleet
from tclfleet.fleet.scenario import load_fleet_scenario, parse_fleet_scenario

pytestmark = pytest.mark.root

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(autouse=True)
def _root():
    assert os.geteuid() == 0, "emulated hosts need root (ip netns, nft): the CI runs as root"
    before = set(leftovers())
    yield
    assert set(leftovers()) <= before, "a run left network namespaces behind"


def verdicts(out: Path) -> dict:
    return {v["name"]: v for v in json.loads((out / "verdicts.json").read_text())["verdicts"]}


@pytest.mark.slow
def test_shipped_hosts_scenario_scaled_down_passes_every_checker(tmp_path):
    """fleet_hosts.toml with 120 agents (30 per host): loss on a host, a 2-against-2 partition,
    a router kill; every checker passes, and each side agreed on its own mean during the cut."""
    sc = parse_fleet_scenario(fleet_scenario(base="fleet_hosts", fleet={"n": 120, "agents_per_worker": 30}))
    ok, out = run_fleet(sc, tmp_path / sc.name, progress=False)
    v = verdicts(out)
    assert ok, {k: x["summary"] for k, x in v.items() if not x["passed"]}
    cuts = v["consensus"]["details"]["host_cuts"]
    assert len(cuts) == 1 and cuts[0]["groups"] == [[0, 1], [2, 3]] and cuts[0]["components"] >= 2
    assert cuts[0]["sides_converged_after_s"] is not None
    # what was really installed, and what it dropped, is in the history
    from coordinator.store import TelemetryStore
    with TelemetryStore(out / "history.sqlite", readonly=True) as st:
        ev = st.events(st.run()["id"])
    loss = [e for e in ev if e["kind"] == "fault" and e["detail"]["fault"] == "net_loss"]
    assert loss and loss[0]["detail"]["installed"]["rules"] and loss[0]["detail"]["installed"]["rules"][0]["handle"]
    healed = [e for e in ev if e["kind"] == "heal" and e["detail"]["fault"] == "net_loss"]
    assert healed and sum(r["packets"] for r in healed[0]["detail"]["dropped"]) > 0
    cut = [e for e in ev if e["kind"] == "heal" and e["detail"]["fault"] == "net_partition"]
    assert cut and sum(r["packets"] for r in cut[0]["detail"]["dropped"]) > 0
    # the side without the coordinator kept its command until it expired, then ran thermostats
    assert v["command_safety"]["passed"] and v["liveness"]["passed"]


UDP = """
name = "t_hosts_udp"
seed = 4
duration_s = 40
[hosts]
count = 2
transport = "udp"
[fleet]
n = 20
hosting = "shared"
agents_per_worker = 10
[law]
lock_gain = 0.05
max_rate_dev = 0.5
[clock]
speedup = 20
[telemetry]
rate_hz = 4
[zenoh]
lease_s = 4
[[phases]]
t_s = 0
mode = "sync"
[[nemesis]]
t_s = 8
fault = "net_loss"
host = 1
percent = 20
proto = "udp"
duration_s = 14
[checkers]
enabled = ["consensus", "command_safety", "liveness"]
converge_within_s = 15
"""


@pytest.mark.slow
def test_gossip_over_udp_loses_frames_and_ratio_consensus_still_converges(tmp_path):
    """transport = "udp": gossip rides a best-effort UDP link, so 20 % packet loss on a host is
    frame loss the agents see (their rx counters fall behind what was sent), and ratio consensus
    converges to the exact mean anyway."""
    sc = parse_fleet_scenario(tomllib.loads(UDP))
    ok, out = run_fleet(sc, tmp_path / sc.name, progress=False)
    v = verdicts(out)
    assert ok, {k: x["summary"] for k, x in v.items() if not x["passed"]}
    from coordinator.store import TelemetryStore
    with TelemetryStore(out / "history.sqlite", readonly=True) as st:
        ev = st.events(st.run()["id"])
    healed = [e for e in ev if e["kind"] == "heal" and e["detail"]["fault"] == "net_loss"]
    assert healed and sum(r["packets"] for r in healed[0]["detail"]["dropped"]) > 100


def test_fleet_clean_removes_what_a_killed_run_left(tmp_path):
    """A harness SIGKILLed mid-run leaves its namespaces; `tclfleet fleet clean` finds them by name."""
    tag = f"zz{os.getpid() % 1000}"
    code = (f"import os, sys; sys.path.insert(0, {str(ROOT)!r})\n"
            "from tclfleet.fleet.netfaults import TestNet\n"
            f"n = TestNet({tag!r}, 2)\n"
            "n.popen(0, ['sleep', '60'])\n"
            "os._exit(0)\n")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT)
    left = [n for n in leftovers() if n.startswith(f"tf-{tag}-")]
    assert len(left) == 3
    r = subprocess.run([sys.executable, "-m", "tclfleet.cli", "fleet", "clean"], capture_output=True, text=True,
                       cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert r.returncode == 0 and all(n in r.stdout for n in left), r.stdout + r.stderr
    assert not [n for n in leftovers() if n in left]


def test_the_shipped_scenario_loads():
    sc = load_fleet_scenario(ROOT / "tclfleet/scenarios/fleet_hosts.toml")
    assert sc.hosts == FleetHosts(count=4, spread="block", transport="tcp") and sc.n == 400
    assert [f.fault for f in sc.nemesis] == ["net_loss", "forge", "net_partition", "router_restart"]


@pytest.mark.slow
def test_interrupted_run_removes_its_hosts(tmp_path):
    """SIGTERM (as Ctrl-C) while the fleet runs on emulated hosts: every process and every
    namespace of the run is gone, and no run folder is left half-written."""
    import signal
    import time

    from tclfleet.fleet.netns import leftovers as ns_left

    scen = tmp_path / "h.toml"
    scen.write_text(fleet_toml(UDP, base=None, name="t_hosts_int", duration_s=120))
    before = set(ns_left())
    socks = set(Path("/tmp").glob("tf-*"))   # the routers' unix-socket folders
    p = subprocess.Popen([sys.executable, "-m", "tclfleet.cli", "fleet", "run", str(scen), "-o",
                          str(tmp_path / "out"), "--no-progress"], cwd=ROOT, stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
    end = time.monotonic() + 60
    while time.monotonic() < end and not (set(ns_left()) - before):
        time.sleep(0.2)
    assert set(ns_left()) - before, "the run never created its hosts"
    time.sleep(8.0)   # the fleet is up and running on them
    p.send_signal(signal.SIGTERM)
    p.wait(60)
    assert set(ns_left()) <= before, p.stdout.read()[-2000:]
    assert not (tmp_path / "out").exists()
    assert set(Path("/tmp").glob("tf-*")) <= socks
