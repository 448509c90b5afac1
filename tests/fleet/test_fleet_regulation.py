"""Live regulation end to end: a fleet of real agents over Zenoh follows a PJM RegD hour.

The coordinator signs the signal frames, the agents allocate from gossiped totals, a worker is
SIGKILLed mid-hour, gossip loses frames; the regulation checker meters the response from the
agents' energy counters and scores it by PJM Manual 12."""

from __future__ import annotations

import json
import sqlite3
import tomllib

import pytest
from helpers.fleet_toml import fleet_toml
from test_fleet import leftovers

from tclfleet.fleet.run import run_fleet
from tclfleet.fleet.scenario import parse_fleet_scenario

SCENARIO = fleet_toml("""
name = "t_regulation"
seed = 11
duration_s = 110
[fleet]
n = 150
agents_per_worker = 50
[[nemesis]]
t_s = 40
fault = "links"
duration_s = 20
drop = 0.2
[[nemesis]]
t_s = 70
fault = "kill_worker"
count = 1
[checkers]
enabled = ["regulation", "comfort", "liveness", "accounting"]
regulation_min_composite = 0.5
""", base="regulating")


@pytest.mark.slow
def test_live_fleet_regulates_through_loss_and_a_killed_worker(tmp_path):
    sc = parse_fleet_scenario(tomllib.loads(SCENARIO))
    ok, out = run_fleet(sc, tmp_path / sc.name, progress=False)
    verdicts = {v["name"]: v for v in json.loads((out / "verdicts.json").read_text())["verdicts"]}
    assert not leftovers(str(tmp_path))
    reg = verdicts["regulation"]
    summaries = {k: (v["passed"], v["summary"]) for k, v in verdicts.items()}
    assert ok, summaries
    # a fleet that ignored the signal scores accuracy ~0 and precision 0 (test_regulation_checker);
    # the live target (0.90) is not met yet: this pins the mechanism, docs/regulation.md the figure
    assert reg["details"]["composite"] >= 0.5 and reg["details"]["samples"] >= 100, summaries
    assert (out / "check_regulation.png").stat().st_size > 0
    con = sqlite3.connect(out / "history.sqlite")
    n_sig = con.execute("SELECT COUNT(*) FROM events WHERE kind = 'signal'").fetchone()[0]
    # each agent's last frame (rows are inserted in receive order: the largest id per agent). A
    # correlated subquery on ts here scanned the table once per row: four minutes of the suite
    counters = [json.loads(r[0]) for r in con.execute(
        "SELECT counters FROM telemetry WHERE id IN (SELECT MAX(id) FROM telemetry GROUP BY agent)")]
    con.close()
    assert n_sig > 100
    applied = [c.get("sig_applied", 0) for c in counters]
    assert sum(1 for x in applied if x > 0) >= 0.9 * len(applied)
    assert all(c.get("sig_rejected_bad_signature", 0) == 0 for c in counters)
