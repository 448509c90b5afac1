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
from helpers.fleet_toml import fleet_toml
from helpers.zenoh_net import free_port
from test_metrics_fleet import scrape

from tclfleet.fleet.run import run_fleet
from tclfleet.fleet.scenario import parse_fleet_scenario

pytestmark = [pytest.mark.slow, pytest.mark.net]

# tests/fleet/test_fleet_regulation.py's fleet, smaller and without faults
SCENARIO = fleet_toml("""
name = "t_live_regulation"
seed = 11
duration_s = 78
[fleet]
n = 60
agents_per_worker = 30
[checkers]
enabled = ["regulation"]
regulation_min_composite = 0.5
""", base="regulating")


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
