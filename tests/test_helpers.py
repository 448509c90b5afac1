"""The shared test helpers themselves: fleet TOML text reads back as the dict it was made from, overrides
merge table by table, and every base parses as a fleet scenario."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest
from helpers.fleet_toml import BASES, SCENARIOS, dumps, fleet_scenario, fleet_toml

from tclfleet.fleet.scenario import parse_fleet_scenario


@pytest.mark.parametrize("path", sorted(SCENARIOS.glob("*.toml")), ids=lambda p: Path(p).stem)
def test_every_shipped_scenario_reads_back_equal(path):
    doc = tomllib.loads(path.read_text())
    assert tomllib.loads(dumps(doc)) == doc


def test_overrides_merge_tables_remove_keys_and_replace_arrays():
    doc = fleet_scenario('name = "t"\n[fleet]\nn = 4\n[[phases]]\nt_s = 0\nmode = "sync"\n',
                         tcl={"P": 2.0, "Ts": None}, law=None, phases=[{"t_s": 0, "mode": "desync"}])
    assert doc["name"] == "t" and doc["fleet"] == {"n": 4}
    assert doc["tcl"]["P"] == 2.0 and "Ts" not in doc["tcl"] and doc["tcl"]["d"] == [0.422, 0.482]
    assert "law" not in doc and doc["phases"] == [{"t_s": 0, "mode": "desync"}]
    assert "law" in fleet_scenario()             # the base itself is never changed


def test_text_is_merged_over_a_shipped_scenario():
    doc = fleet_scenario("[fleet]\nn = 12\n", base="fleet_demo")
    shipped = tomllib.loads((SCENARIOS / "fleet_demo.toml").read_text())
    assert doc["fleet"] == {**shipped["fleet"], "n": 12} and doc["phases"] == shipped["phases"]
    assert tomllib.loads(fleet_toml(base=None, name="x", fleet={"n": 3})) == {"name": "x", "fleet": {"n": 3}}


@pytest.mark.parametrize("base", sorted(BASES))
def test_every_base_is_a_fleet_scenario(base):
    sc = parse_fleet_scenario(fleet_scenario(f'name = "t_{base}"\nduration_s = 40\n[fleet]\nn = 4\n', base=base))
    assert sc.n == 4 and sc.speedup == 20
