"""The scenario declarations (tclbase.schema.scenarios) and the two readers built on them:
every shipped scenario loads as before, every bad file is refused naming the field, and the
docs' tables can be generated from the declarations."""

from __future__ import annotations

import copy
import importlib.util
import json
import tomllib
from pathlib import Path

import msgspec
import pytest

from tclbase.schema.core import SchemaError, fields_table
from tclbase.schema.docs import table as docs_table
from tclbase.schema.fleet import FleetScenarioFile
from tclbase.schema.nemesis import NEMESIS_FAULTS
from tclbase.schema.scenarios import MAX_NEMESIS, MAX_PHASES, MAX_SCHEDULE, SimPhase, SimScenarioFile, angle
from tclfleet.fleet.scenario import FAULTS, load_fleet_scenario, parse_fleet_scenario
from tclfleet.sim.scenario import ScenarioError, load_scenario, parse_scenario

ROOT = Path(__file__).parent.parent
SCENARIOS = sorted((ROOT / "tclfleet" / "scenarios").glob("*.toml"))
_spec = importlib.util.spec_from_file_location("make_scenarios_golden", ROOT / "tests/golden/make_scenarios_golden.py")
golden = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(golden)
GOLDEN = json.loads(golden.GOLDEN.read_text())


def toml(name: str) -> dict:
    return tomllib.loads((ROOT / "tclfleet" / "scenarios" / name).read_text())


# ------------------------------------------------------------------------------ shipped scenarios
@pytest.mark.parametrize("path", SCENARIOS, ids=lambda p: p.name)
def test_every_shipped_scenario_loads_as_before(path):
    assert path.name in GOLDEN, f"{path.name} is new: run python tests/golden/make_scenarios_golden.py"
    want = GOLDEN[path.name]
    got = golden.entry(path)
    if got["sha256"] != want["sha256"]:
        pytest.fail(f"{path.name} was edited: check the change and run python tests/golden/make_scenarios_golden.py")
    assert golden.dumps(got["object"]) == golden.dumps(want["object"])


def test_the_readers_keep_the_raw_file_and_their_runtime_types():
    raw = toml("case1.toml")
    sc = parse_scenario(raw)
    assert sc.source is raw
    assert type(sc.seed) is int and type(sc.n) is int and type(sc.duration) is float
    assert sc.topo_opts == {"k": 4.0, "chords": 1.0, "p": 0.1} and type(sc.topo_opts["k"]) is float
    raw = toml("fleet_demo.toml")
    fs = parse_fleet_scenario(raw)
    assert fs.source is raw and fs.fleet_id == "fleet_demo" and fs.regulation is None
    assert type(fs.topo_opts["k"]) is int
    assert fs.nemesis[0].params == {"duration_s": 20.0, "drop": 0.2, "delay_ms": 50.0, "jitter_ms": 25.0}
    assert set(FAULTS) == {f.__struct_config__.tag for f in NEMESIS_FAULTS}
    assert FAULTS["links"] >= {"drop", "delay_ms", "duration_s"} and "t_s" not in FAULTS["links"]


# ------------------------------------------------------------------------- bad simulator scenarios
def _sim(**patch) -> dict:
    raw = toml("case1.toml")
    for dotted, v in patch.items():
        *tables, key = dotted.split("__")
        t = raw
        for k in tables:
            t = t.setdefault(k, {})
        if v is KeyError:
            t.pop(key)
        else:
            t[key] = v
    return raw


@pytest.mark.parametrize("patch, field, reason", [
    ({"fleet__n": "many"}, "fleet.n", "schema"),                       # bad type
    ({"fleet__n": True}, "fleet.n", "schema"),                         # a bool is not a number
    ({"fleet__n": 2.0}, "fleet.n", "schema"),                          # a count is an integer
    ({"control__guard": 1}, "control.guard", "schema"),
    ({"fleet__f": "fast"}, "fleet.f", "schema"),
    ({"fleet__n": 0}, "fleet.n", "range"),                             # out of range
    ({"fleet__n": 10_000_001}, "fleet.n", "range"),
    ({"fleet__P": -1.0}, "fleet.P", "range"),
    ({"fleet__P": float("inf")}, "fleet.P", "nonfinite"),
    ({"fleet__d": [0.4, 1.2]}, "fleet.d[1]", "range"),
    ({"control__max_rate_dev": 1.0}, "control.max_rate_dev", "range"),
    ({"fleet__bogus": 3}, "fleet.bogus", "schema"),                    # unknown key
    ({"extra": 2}, "extra", "schema"),
    ({"control__schedule": [{"t": 0, "alfa": 1.0}]}, "control.schedule[0].alfa", "schema"),
    ({"fleet__f": [0.0029, 0.003, 0.0033]}, "fleet.f", "schema"),     # oversize array
    ({"control__schedule": [{"t": float(i)} for i in range(MAX_SCHEDULE + 1)]}, "control.schedule", "schema"),
    ({"fleet__n": KeyError}, "fleet.n", "schema"),                     # missing
    ({"time": KeyError}, "time", "schema"),
    ({"fleet__d": [0.482, 0.422]}, "fleet.d", "range"),                # cross-field rules
    ({"fleet__Ta": 28.0}, "fleet.Ta", "range"),
    ({"fleet__R": 2.0}, "fleet.R", "schema"),
    ({"time__control_step": 7.5}, "time.control_step", "range"),
    ({"time__steady_after": 14400}, "time.steady_after", "range"),
    ({"control__lock_gain": 0.5}, "control.lock_gain", "range"),
    ({"control__alpha": "2pi/Q"}, "control.alpha", "range"),
    ({"control__schedule": [{"t": 5.0}, {"t": 5.0}]}, "control.schedule[1].t", "range"),
    ({"fleet__law": "kuramoto"}, "kuramoto.omega", "schema"),
    ({"control__reg_reserve": 0.9}, "control.reg_reserve", "range"),
    ({"regulation__reserve": 0.1}, "regulation.reserve", "schema"),    # moved to [control]: says where
    ({"fleet__law": "hysteresis", "regulation__capacity": 0.1}, "fleet.law", "schema"),
    ({"name": "../x"}, "name", "schema"),
])
def test_bad_simulator_scenarios_name_the_field(patch, field, reason):
    raw = _sim(**patch)
    with pytest.raises(ScenarioError) as e:
        parse_scenario(raw)
    assert (e.value.field, e.value.path, e.value.reason) == (field, field, reason)
    assert isinstance(e.value, SchemaError) and isinstance(e.value, ValueError)
    assert f"scenario field '{field}'" in str(e.value)
    assert len(str(e.value)) < 400          # an oversize value is not printed whole


def test_a_file_error_names_the_file_and_the_field(tmp_path):
    p = tmp_path / "sc.toml"
    p.write_text((ROOT / "tclfleet/scenarios/case1.toml").read_text().replace("n = 1000", "n = -5"))
    with pytest.raises(ScenarioError) as e:
        load_scenario(p)
    assert e.value.source == str(p) and str(e.value).startswith(f"{p}: scenario field 'fleet.n' = -5: ")
    p.write_text("name = ")
    with pytest.raises(ScenarioError, match="not valid TOML") as e:
        load_scenario(p)
    assert e.value.field == "<file>" and e.value.reason == "malformed"
    with pytest.raises(ScenarioError, match="<root>"):
        parse_scenario(["not", "a", "table"])


def test_angles():
    assert angle("2pi/N", 4) == pytest.approx(1.5707963267948966)
    assert angle("pi/2", 7) == angle("0.5pi", 7) == angle(" PI / 2 ", 7)
    assert angle("0", 3) == 0.0 and angle(0.25, 3) == 0.25
    for bad, why in (("2pi/Q", "denominator"), ("x", "expected an angle"), ("pi/0", "division by zero"),
                     ("1e308pi", "finite")):
        with pytest.raises(ValueError, match=why):
            angle(bad, 4)


# ----------------------------------------------------------------------------- bad fleet scenarios
def _fleet(**patch) -> dict:
    raw = toml("fleet_demo.toml")
    for dotted, v in patch.items():
        *tables, key = dotted.split("__")
        t = raw
        for k in tables:
            t = t[int(k)] if isinstance(t, list) else t.setdefault(k, {})
        t[key] = v
    return raw


@pytest.mark.parametrize("patch, field, reason", [
    ({"fleet__n": "300"}, "fleet.n", "schema"),                        # bad type
    ({"zenoh__lean_runtime": "yes"}, "zenoh.lean_runtime", "schema"),
    ({"fleet__n": 1}, "fleet.n", "range"),                             # out of range
    ({"clock__speedup": 0}, "clock.speedup", "range"),
    ({"nemesis__0__drop": 1.5}, "nemesis[0].drop", "range"),
    ({"nemesis__0__delay_ms": 1e9}, "nemesis[0].delay_ms", "range"),
    ({"fleet__hosting": "threads"}, "fleet.hosting", "range"),
    ({"fleet__id": "a b"}, "fleet.id", "schema"),
    ({"nemesis__0__bogus": 1}, "nemesis[0].bogus", "schema"),          # unknown key
    ({"law__bogus": 1}, "law.bogus", "schema"),
    ({"nemesis__0__fault": "meteor"}, "nemesis[0].fault", "schema"),   # unknown fault kind
    ({"phases": [{"t_s": float(i)} for i in range(MAX_PHASES + 1)]}, "phases", "schema"),   # oversize arrays
    ({"nemesis": [{"t_s": 1.0, "fault": "forge"}] * (MAX_NEMESIS + 1)}, "nemesis", "schema"),
    ({"checkers__enabled": ["consensus"] * 10}, "checkers.enabled", "schema"),
    ({"phases": []}, "phases", "schema"),
    ({"nemesis__0__t_s": 140}, "nemesis[0].t_s", "range"),            # cross-field rules
    ({"nemesis": [{"t_s": 1.0, "fault": "kill", "count": 301}]}, "nemesis[0].count", "range"),
    ({"phases__1__t_s": 0}, "phases[1].t_s", "range"),
    ({"phases__1__alpha": "3pi"}, "phases[1].alpha", "range"),
    ({"fleet__topology": "complete"}, "fleet.topology", "range"),
    ({"coordinator__resign_every_s": 10}, "coordinator.resign_every_s", "range"),
    ({"coordinator__slot_hold_s": -1}, "coordinator.slot_hold_s", "range"),
    ({"law__lock_gain": 0.5}, "law.lock_gain", "range"),
    ({"router__endpoint": "localhost"}, "router.endpoint", "schema"),
    ({"regulation__capacity": 0.1}, "regulation", "schema"),
    ({"phases__2__mode": "regulate", "consensus__algorithm": "laplace"}, "consensus.algorithm", "schema"),
    ({"phases__2__mode": "regulate", "regulation__signal": "nope"}, "regulation.signal", "schema"),
])
def test_bad_fleet_scenarios_name_the_field(patch, field, reason):
    raw = _fleet(**patch)
    with pytest.raises(ScenarioError) as e:
        parse_fleet_scenario(copy.deepcopy(raw))
    assert (e.value.field, e.value.reason) == (field, reason)
    assert f"scenario field '{field}'" in str(e.value) and len(str(e.value)) < 400


def test_fleet_slot_hold_reaches_the_coordinator(tmp_path):
    from tclbase.schema.coordinator import CommandsTable
    from tclfleet.fleet.runsetup import coordinator_spec

    assert parse_fleet_scenario(_fleet()).slot_hold_s == CommandsTable().slot_hold_s   # one default
    sc = parse_fleet_scenario(_fleet(coordinator__slot_hold_s=600))
    spec = coordinator_spec(sc, "tcp/127.0.0.1:7447", tmp_path / "k", 0.0, 0.0, tmp_path)
    assert spec["slot_hold_s"] == 600.0


def test_fleet_file_errors_name_the_file(tmp_path):
    p = tmp_path / "f.toml"
    p.write_text((ROOT / "tclfleet/scenarios/fleet_demo.toml").read_text().replace("speedup = 20", "speedup = -1"))
    with pytest.raises(ScenarioError) as e:
        load_fleet_scenario(p)
    assert e.value.field == "clock.speedup" and str(e.value).startswith(f"{p}: ")


# ------------------------------------------------------------------------------------------- docs
def _leaves(cls: type, prefix: str = "") -> set[str]:
    """Every key of a declaration, nested tables flattened (arrays of tables are one key)."""
    out = set()
    for f in msgspec.structs.fields(cls):
        t = msgspec.inspect.type_info(f.type)
        if isinstance(t, msgspec.inspect.Metadata):     # Annotated[Table, Meta(description=...)]
            t = t.type
        if isinstance(t, msgspec.inspect.StructType):
            out |= _leaves(t.cls, f"{prefix}{f.encode_name}.")
        else:
            out.add(f"{prefix}{f.encode_name}")
    return out


@pytest.mark.parametrize("cls", [SimScenarioFile, SimPhase, FleetScenarioFile, *NEMESIS_FAULTS],
                         ids=lambda c: c.__name__)
def test_a_docs_table_generated_from_the_declaration_lists_every_field(cls):
    rows = fields_table(cls)
    names = [r[0] for r in rows]
    assert len(names) == len(set(names)) and set(names) == _leaves(cls)
    assert all(r[1] and r[3] and r[4] for r in rows), [r[0] for r in rows if not r[4]]   # type, default, meaning
    md = docs_table(f"{cls.__module__}.{cls.__name__}")   # the Markdown the docs embed
    assert all(f"| `{n}` |" in md for n in names)
    if cls is SimScenarioFile:
        table = {r[0]: r for r in rows}
        assert table["fleet.n"][3] == "required" and table["control.W"][3] == "0.0"
        assert "len ≤ 2" in table["fleet.P"][2] and "≤ 10000" in table["fleet.P"][2]
        assert f"len ≤ {MAX_SCHEDULE}" in table["control.schedule"][2]


def _docs_block(page: str, after: str) -> str:
    text = (ROOT / "docs" / page).read_text()
    assert after in text, f"docs/{page} has no {after!r}"
    return text.split(after, 1)[1].split("```toml", 1)[1].split("```", 1)[0]


@pytest.mark.parametrize("page, heading, reader", [
    ("simulator.md", "## Scenario file reference (`tclfleet simulate`)", parse_scenario),
    ("fleet.md", "## Fleet scenario reference", parse_fleet_scenario),
])
def test_the_docs_reference_examples_match_the_declarations(page, heading, reader):
    reader(tomllib.loads(_docs_block(page, heading)))
