"""Device hosting as a fleet-scenario setting (``[fleet] io = "mock_devices"``, ``[devices]``): the
file's rules name their field, the lockout checker fails a run whose pins broke a lock-out (or
whose worker left no record), and a small device scenario runs through ``tclfleet fleet run`` and
``tclfleet fleet report`` — the latter failing once a recorded room shows an ON run shorter than
its lock-out."""

from __future__ import annotations

import copy
import json
import sqlite3
import tomllib
from pathlib import Path

import pytest
from helpers.fleet_toml import fleet_toml
from helpers.io_harness import DEVICES_20X

from tclfleet.fleet.devicecheck import lockout_judgement, room_comfort
from tclfleet.fleet.devices import FLEET_SAFETY, fleet_safety
from tclfleet.fleet.history import HISTORY_FILE
from tclfleet.fleet.scenario import load_fleet_scenario, parse_fleet_scenario
from tclfleet.sim.scenario import ScenarioError

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "tclfleet" / "scenarios" / "fleet_devices.toml"


def room(agent: str = "a0", on: float | None = 200.0, off: float | None = 180.0, lock: float = 120.0,
         switches: int = 9, **kw) -> dict:
    return {"agent": agent, "pin": 2, "shortest_on_s": on, "shortest_off_s": off, "lockout_on_s": lock,
            "lockout_off_s": lock, "switches": switches, "max_dt_s": 0.5, "T": 27.0, "hours": 1.0, "dm": 0.0,
            "worst_C": 0.0, "on_time_s": 1500.0, "energy_kWh": 0.7, **kw}


def test_the_shipped_device_scenario_hosts_200_agents_on_8_device_workers():
    sc = load_fleet_scenario(SHIPPED)
    assert sc.io == "mock_devices" and sc.n == 200 and sc.agents_per_worker == 25 and sc.hosting == "shared"
    assert "lockout" in sc.checkers.enabled and sc.checkers.regulation_min_composite == pytest.approx(0.90)
    assert -(-sc.n // sc.agents_per_worker) == 8
    # at 5x its wall-clock periods are 4x fleet_regulation's (20x): the same in fleet time
    assert sc.speedup == 5 and sc.gossip_period_s * sc.speedup == pytest.approx(1.0)
    assert sc.devices.write_s * sc.speedup == pytest.approx(2.0) and sc.telemetry_hz / sc.speedup == pytest.approx(0.1)


@pytest.mark.parametrize("change, field", [
    ({"fleet": {"io": "gpio"}}, "fleet.io"),
    ({"fleet": {"agents_per_worker": 27}}, "fleet.agents_per_worker"),
    ({"fleet": {"io": "emulated"}, "checkers": {"enabled": ["liveness"]}}, "devices"),
    ({"fleet": {"io": "emulated"}, "devices": None}, "checkers.enabled"),
    ({"devices": {"write_s": 0.0}}, "devices.write_s"),
    ({"devices": {"safety": {"max_age_s": 0}}}, "devices.safety.max_age_s"),
    ({"devices": {"pins": 3}}, "devices.pins"),
    ({"weather": {"file": "pvlib:12839.tm2", "start": "07-04T14:00"}}, "weather"),
])
def test_bad_device_settings_are_refused_naming_the_field(change, field):
    raw = tomllib.loads(SHIPPED.read_text())
    for table, v in change.items():
        if v is None:
            raw.pop(table)
        else:
            raw[table] = {**raw.get(table, {}), **copy.deepcopy(v)}
    with pytest.raises(ScenarioError) as e:
        parse_fleet_scenario(raw, "fleet_devices.toml")
    assert e.value.field == field, str(e.value)


def test_device_safety_overrides_the_harness_s_keys_it_gives():
    assert fleet_safety(load_fleet_scenario(SHIPPED)) == FLEET_SAFETY
    raw = tomllib.loads(SHIPPED.read_text())
    raw["devices"]["safety"] = {"poll_s": 0.1, "t_max": 60}
    assert fleet_safety(parse_fleet_scenario(raw)) == {**FLEET_SAFETY, "poll_s": 0.1, "t_max": 60.0}


def test_lockout_checker_passes_good_pins_and_fails_a_short_run_a_break_or_a_lost_record():
    good = [room("a0"), room("a1", on=119.2)]          # 0.8 s short: within two room steps (2 x 0.5 s)
    assert lockout_judgement(good, {}).passed
    v = lockout_judgement([room("a0"), room("a1", on=30.0)], {})
    assert not v.passed and v.details["short_runs"] == [
        {"agent": "a1", "run": "on", "shortest_s": 30.0, "lockout_s": 120.0, "tol_s": 1.0}], v.details
    assert "1 runs shorter than the lock-out" in v.summary
    assert not lockout_judgement(good, {"a1": {"relay_breaks": 2}}).passed
    assert not lockout_judgement([room(switches=0, on=None, off=None)], {}).passed, "pins that never switched"
    assert not lockout_judgement([], {}).passed, "no record at all"
    lost = [{"process": "w1", "agents": 25, "killed": False}]
    assert not lockout_judgement(good, {}, lost).passed
    killed = [{"process": "w1", "agents": 25, "killed": True}]
    v = lockout_judgement(good, {}, killed)
    assert v.passed and "1 workers left no record (1 of them killed by the nemesis, 25 agents unjudged)" in v.summary


def test_room_comfort_is_per_room_hour():
    rc = room_comfort([room("a0", dm=30.0, hours=2.0, worst_C=0.4), room("a1", dm=5.0, hours=1.0)])
    assert rc["mean_dm_per_h"] == pytest.approx(10.0) and rc["worst_room"] == "a0"
    assert rc["worst_dm_per_h"] == pytest.approx(15.0) and rc["worst_C"] == pytest.approx(0.4)


SMALL = fleet_toml("""
name = "t_io_scenario"
seed = 5
duration_s = 24
[fleet]
n = 8
hosting = "shared"
io = "mock_devices"
agents_per_worker = 4
[[phases]]
t_s = 0
mode = "desync"
[checkers]
enabled = ["comfort", "liveness", "lockout"]
""", devices=DEVICES_20X)


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_a_device_scenario_runs_through_fleet_run_and_a_short_run_fails_its_report(tmp_path, capsys):
    from tclfleet.cli import main

    path = tmp_path / "sc.toml"
    path.write_text(SMALL)
    out = tmp_path / "run"
    assert main(["fleet", "run", str(path), "-o", str(out), "--no-progress"]) == 0, capsys.readouterr()
    doc = json.loads((out / "verdicts.json").read_text())
    v = {x["name"]: x for x in doc["verdicts"]}
    assert set(v) == {"comfort", "liveness", "lockout"} and all(x["passed"] for x in v.values()), v
    assert v["lockout"]["details"]["relays"] == 8 and v["lockout"]["details"]["switches"] > 0
    assert v["comfort"]["details"]["rooms_true"]["rooms"] == 8
    # two device workers of 4: pins BCM 2..5 each, their own 1-Wire folders, each wrote its record
    specs = [json.loads((out / "specs" / f"w{k}.json").read_text()) for k in range(2)]
    for k, spec in enumerate(specs):
        assert [a["io"]["relay"]["pin"] for a in spec["agents"]] == [2, 3, 4, 5]
        # (the run folder's name while it ran: fleet run renames it when the run is judged)
        assert {Path(a["io"]["indoor"]["w1_dir"]).parts[-2:] for a in spec["agents"]} == {("w1", f"w{k}")}
        assert (out / "rooms" / f"w{k}.json").is_file()
    # a recorded room whose pin held ON for 10 s against a lock-out of minutes: the report fails it
    db = sqlite3.connect(out / HISTORY_FILE)
    rid, detail = db.execute("SELECT id, detail FROM events WHERE kind = 'device_rooms' ORDER BY id LIMIT 1").fetchone()
    d = json.loads(detail)
    d["rooms"][0]["shortest_on_s"] = 10.0
    db.execute("UPDATE events SET detail = ? WHERE id = ?", (json.dumps(d), rid))
    db.commit()
    db.close()
    capsys.readouterr()
    assert main(["fleet", "report", str(out), "--json"]) == 1
    doc = json.loads(capsys.readouterr().out)
    lock = next(x for x in doc["verdicts"] if x["name"] == "lockout")
    assert not lock["passed"] and lock["details"]["short_runs"][0]["shortest_s"] == 10.0, lock
