"""Regulation defaults to the settings that score best (balanced slots, ON arcs anchored at the slot
start, cycle factor 1.25, lock-out on) where a scenario leaves them unset, and says which; the plain
law's defaults (non-regulation runs, the golden vectors) stay as they were."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import pytest

from tclfleet.cli import main
from tclfleet.sim.regulate import load_raw, parse_signal, regulate

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "tclfleet" / "scenarios"


def test_case1_without_a_regulation_table_regulates_with_the_best_settings():
    """Case 1 has no [regulation] and random slots (the paper's): 0.879 on its plain settings,
    0.990 with regulation_case1.toml's; regulation now uses those."""
    r = regulate(load_raw(SCENARIOS / "case1.toml"), parse_signal("pjm:2017-08-02:21"), "tclfleet")
    assert r.metrics["composite"] >= 0.98, r.metrics["composite"]
    assert r.sim.scenario.slots == "balanced" and r.sim.scenario.law_settings.arc_anchor == "start"
    assert r.metrics["min_on_s"] == 60.0 and r.metrics["lockout_violations"] == 0
    # the plain run of the same file keeps its own settings and the plain law's defaults
    from tclbase.schema.scenarios import SimControl
    from tclfleet.sim.scenario import load_scenario
    sc = load_scenario(SCENARIOS / "case1.toml")
    assert sc.slots == "random" and sc.law_settings.arc_anchor == "centre"
    assert (SimControl().slots, SimControl().arc_anchor, SimControl().cycle_factor) == ("random", "centre", 1.0)


def test_a_regulation_scenario_keeps_what_it_sets():
    raw = load_raw(SCENARIOS / "regulation_case1.toml")
    raw["control"]["slots"] = "random"
    raw["control"]["cycle_factor"] = 1.0
    r = regulate(raw, parse_signal("pjm:2017-08-02:21"), "tclfleet")
    assert r.sim.scenario.slots == "random"
    assert r.metrics["composite"] < 0.95   # measured 0.91: what the file asked for, not the defaults


def test_regulate_says_which_settings_it_left_to_defaults(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["regulate", str(SCENARIOS / "case1.toml"), "--signal", "pjm:2017-08-02:21", "--method",
                 "tclfleet", "-o", str(out), "--no-progress"]) == 0
    err = capsys.readouterr().err
    lines = [x for x in err.splitlines() if "regulation defaults" in x]
    assert len(lines) == 1, err
    for said in ("control.slots = 'balanced'", "'random'", "control.arc_anchor = 'start'",
                 "control.cycle_factor = 1.25", "control.min_on = 'auto'"):
        assert said in lines[0], lines[0]
    assert json.loads((out / "metrics.json").read_text())["composite"] >= 0.98


@pytest.mark.parametrize("drop", [("arc_anchor", "arc_edges", "cycle_factor")])
def test_fleet_regulation_defaults_fill_only_what_a_regulating_scenario_leaves_unset(drop):
    from tclfleet.fleet.cli import regulation_law_defaults
    from tclfleet.fleet.scenario import load_fleet_scenario, parse_fleet_scenario
    from tclfleet.sim.scenario import read_toml

    raw = read_toml(SCENARIOS / "fleet_regulation.toml")
    shipped = parse_fleet_scenario(copy.deepcopy(raw))
    for k in drop:
        del raw["law"][k]
    sc = parse_fleet_scenario(raw)
    line = regulation_law_defaults(sc)
    assert line is not None and all(f"law.{k} = " in line for k in drop), line
    assert {k: getattr(sc.law, k) for k in drop} == {k: getattr(shipped.law, k) for k in drop} == \
        {"arc_anchor": "start", "arc_edges": "centred", "cycle_factor": 1.25}
    demo = load_fleet_scenario(SCENARIOS / "fleet_demo.toml")     # never regulates: the plain law
    before = demo.law
    assert regulation_law_defaults(demo) is None and demo.law == before
