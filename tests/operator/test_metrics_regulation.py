"""The live regulation metrics of a regulating fleet agree with the regulation checker's verdict.

60 real agents follow PJM RegD for ~50 s of wall time (1,000 fleet s at 20×); the exporter is
scraped as the run goes. Its last live score (the trailing 15 fleet minutes, metered from the
agents' energy counters) must be close to the checker's composite over the whole phase, and the
committed capacity the one the coordinator signed."""

from __future__ import annotations

import json
import threading
import time
import tomllib

import pytest
from test_metrics_fleet import scrape

from tclfleet.fleet.procs import free_port
from tclfleet.fleet.run import run_fleet
from tclfleet.fleet.scenario import parse_fleet_scenario

pytestmark = pytest.mark.slow

# tests/fleet/test_fleet_regulation.py's fleet, smaller and without faults
SCENARIO = """
name = "t_live_regulation"
seed = 11
duration_s = 78
[fleet]
n = 60
hosting = "shared"
agents_per_worker = 30
topology = "ring_chords"
chords = 2
[tcl]
P = 1.66
Ts = 27.0
delta = 3.0
Ta = 32.0
f = [0.0029, 0.0033]
d = [0.422, 0.482]
[law]
samples_per_tick = 2
lock_gain = 0.05
max_rate_dev = 0.5
arc_anchor = "start"
arc_edges = "centred"
cycle_factor = 1.25
[consensus]
gossip_period_s = 0.05
[clock]
speedup = 20
[telemetry]
rate_hz = 2
[coordinator]
ttl_s = 8
resign_every_s = 1
[[phases]]
t_s = 0
mode = "sync"
[[phases]]
t_s = 12
mode = "desync"
[[phases]]
t_s = 25
mode = "regulate"
[regulation]
signal = "pjm:2017-08-01:20"
capacity = 0.15
[checkers]
enabled = ["regulation"]
regulation_min_composite = 0.5
"""


def test_live_regulation_score_and_capacity_match_the_checker(tmp_path):
    sc = parse_fleet_scenario(tomllib.loads(SCENARIO))
    port = free_port()
    result: dict = {}
    t = threading.Thread(target=lambda: result.update(
        r=run_fleet(sc, tmp_path / "run", progress=False, metrics_port=port)), daemon=True)
    t.start()
    seen: list[dict] = []
    while t.is_alive():
        try:
            _, m = scrape(f"http://127.0.0.1:{port}/metrics")
            if ("tclfleet_regulation_score", (("part", "composite"),)) in m:
                seen.append(m)
        except OSError:
            pass
        time.sleep(2.0)
    t.join(60)
    assert "r" in result
    assert seen, "no live regulation score during the regulate phase"
    last = seen[-1]
    v = next(x for x in json.loads((tmp_path / "run" / "verdicts.json").read_text())["verdicts"]
             if x["name"] == "regulation")
    live = last[("tclfleet_regulation_score", (("part", "composite"),))]
    assert abs(live - v["details"]["composite"]) < 0.1, (live, v["details"])
    committed = last[("tclfleet_regulation_capacity_kw", (("kind", "committed"),))]
    assert abs(committed - v["details"]["capacity_kW"]) < 1e-6 * max(1.0, committed)
    assert last[("tclfleet_signals_applied_total", ())] > 0
