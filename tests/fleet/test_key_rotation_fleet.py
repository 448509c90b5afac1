"""A key rotation inside a fleet run (issue 25): the nemesis ``rotate_key`` moves the coordinator
process to the fleet's next key (SIGHUP), every agent having been provisioned with it; a leaked
old key's far-future commands before it hold nobody back, and a coordinator restarted after it
keeps signing with the new key. The ``byzantine`` checker judges every honest agent's first
command of the new key against one re-sign period."""

from __future__ import annotations

import json
import tomllib

import numpy as np
import pytest
from helpers.fleet_toml import fleet_toml

from tclfleet.fleet.history import load_history
from tclfleet.fleet.run import run_fleet
from tclfleet.fleet.scenario import parse_fleet_scenario

SCENARIO = fleet_toml("""
name = "t_rotation"
seed = 4
duration_s = 34
[fleet]
n = 16
hosting = "shared"
agents_per_worker = 8
[telemetry]
rate_hz = 4
[[phases]]
t_s = 0
mode = "desync"
[[nemesis]]
t_s = 4
fault = "byzantine"
count = 1
attacks = ["replay"]
[[nemesis]]
t_s = 9
fault = "leaked_key"
count = 2
[[nemesis]]
t_s = 13
fault = "rotate_key"
[[nemesis]]
t_s = 20
fault = "coordinator_restart"
down_s = 2
[checkers]
enabled = ["byzantine", "command_safety", "liveness"]
byzantine_settle_s = 8
""")


@pytest.mark.slow
def test_a_fleet_obeys_its_rotated_key_within_one_resign_period_and_after_a_coordinator_restart(tmp_path):
    sc = parse_fleet_scenario(tomllib.loads(SCENARIO))
    ok, out = run_fleet(sc, tmp_path / "run", progress=False)
    v = {x["name"]: x for x in json.loads((out / "verdicts.json").read_text())["verdicts"]}
    assert ok, {k: x["summary"] for k, x in v.items() if not x["passed"]}
    det = v["byzantine"]["details"]
    assert det["rotation_judged"] >= 14 and det["rotation_late"] == []
    assert det["rotation_max_lag_s"] <= sc.resign_every_s + 2.0 / sc.telemetry_hz
    assert det["locked_out"] == []
    # after the coordinator's restart (20 s + 2 s down) the new key goes on being obeyed
    run = load_history(out / "history.sqlite", sc)
    for a, arr in run.tm.items():
        tr, cn = arr["t_run"], arr["c:cmd_next_key"]
        if tr.size and tr[-1] > 30:
            i23, i30 = (max(int(np.searchsorted(tr, t, side="right")) - 1, 0) for t in (23, 30))
            assert cn[i30] > cn[i23], f"{a} obeyed no command of the new key after the coordinator restart"
