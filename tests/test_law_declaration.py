"""The law's settings are declared once (``tclbase.schema.law.LawConfig``): every setting, set to a
value other than its default in each file that carries the law — an agent file's ``[law]``, a fleet
scenario's ``[law]``, a simulator scenario's ``[control]`` — reaches the configuration the ticks
run with, unchanged. A setting added to the declaration is covered here without editing this file."""

from __future__ import annotations

import copy
import typing
from pathlib import Path

import msgspec
import pytest

from edge_agent.config import AgentConfig, agent_config
from tclbase.schema.law import LawConfig, LawSettings, auto_lockout_s
from tclfleet.fleet.scenario import parse_fleet_scenario
from tclfleet.sim.population import build_fleet, law_config
from tclfleet.sim.scenario import ScenarioError, parse_scenario, read_toml

SCENARIOS = Path(__file__).resolve().parents[1] / "tclfleet" / "scenarios"
CLOCK = ("dt", "samples_per_tick")       # the simulator's clock is its [time] table


def _choices(name: str, default):
    """Candidate values of one setting, other than its default."""
    hint = typing.get_type_hints(LawConfig, include_extras=True)[name]
    literals = [a for t in typing.get_args(hint) or (hint,) for a in _literal_args(t)]
    if isinstance(default, bool):
        return [not default]
    if isinstance(default, str):     # a Literal, or "auto" beside a number of seconds
        return [x for x in literals if x != default] + [30.0]
    if isinstance(default, int):
        return [default + 1, default * 2]
    return [default * 1.5, default + 0.05, default * 0.5, 0.3, 30.0, 1.25, 2.0]


def _literal_args(t) -> list:
    t = typing.get_args(t)[0] if typing.get_origin(t) is typing.Annotated else t
    return list(typing.get_args(t)) if typing.get_origin(t) is typing.Literal else []


def other_value(name: str):
    """A value of setting ``name`` that differs from its default and makes a valid law on the
    default clock (the cross-field rules included)."""
    default = getattr(LawConfig(), name)
    for v in _choices(name, default):
        if v == default:
            continue
        try:
            msgspec.convert({name: v}, LawConfig)
        except msgspec.ValidationError:
            continue
        return v
    raise AssertionError(f"no valid non-default value found for law setting {name!r}: add a candidate")


SETTINGS = list(LawConfig.__struct_fields__)


def test_the_law_is_one_declaration():
    """LawConfig is LawSettings plus the clock; the simulator's [control] inherits LawSettings."""
    from tclbase.schema.configs import AgentFile
    from tclbase.schema.fleet import FleetScenarioFile
    from tclbase.schema.scenarios import SimControl

    assert set(LawConfig.__struct_fields__) == set(LawSettings.__struct_fields__) | set(CLOCK)
    assert issubclass(SimControl, LawSettings)
    hints = {c: typing.get_type_hints(c, include_extras=True)["law"] for c in (AgentFile, FleetScenarioFile)}
    for c, h in hints.items():
        assert LawConfig in (h, *typing.get_args(h)), c


@pytest.mark.parametrize("name", SETTINGS)
def test_an_agent_file_carries_every_setting(name):
    v = other_value(name)
    cfg = agent_config({"agent": {"id": "a1"}, "law": {name: v}})
    assert getattr(cfg.law, name) == v


@pytest.mark.parametrize("name", SETTINGS)
def test_a_fleet_scenario_carries_every_setting_to_its_agents(name):
    raw = read_toml(SCENARIOS / "fleet_demo.toml")
    raw.setdefault("law", {})
    v = other_value(name)
    if name == "lock_gain":
        raw["law"].pop("samples_per_tick", None)
        raw["law"]["dt"] = 1.0
    if name in CLOCK:
        raw["law"]["lock_gain"] = 0.01          # keep lock_gain · h ≤ 1 on the new clock
    raw["law"][name] = v
    sc = parse_fleet_scenario(raw)
    assert getattr(sc.law, name) == v and name in sc.law_given
    agent = AgentConfig(id="a0", law=sc.law.as_table())   # what the harness writes into each worker's spec
    assert getattr(agent.law, name) == v


@pytest.mark.parametrize("name", [n for n in SETTINGS if n not in CLOCK])
def test_a_simulator_scenario_carries_every_setting_to_the_law(name):
    raw = read_toml(SCENARIOS / "case1.toml")
    v = other_value(name)
    raw["control"][name] = v
    sc = parse_scenario(copy.deepcopy(raw))
    import numpy as np
    law = law_config(sc, build_fleet(sc, np.random.default_rng(sc.seed)))
    assert getattr(law, name) == v
    assert (law.dt, law.samples_per_tick) == (sc.dt, sc.samples_per_tick)


def test_auto_lockouts_are_resolved_in_one_place():
    """"auto" is what every file means by default; the agent resolves it from its own cycle, the
    simulator from its fleet's shortest run, both with auto_lockout_s."""
    agent = agent_config({"agent": {"id": "a1"}, "tcl": {"f": 0.003, "d": 0.45}})
    want = auto_lockout_s(0.45, 0.003, 1.0)
    assert (agent.law.min_on, agent.law.min_off) == (want, want) == (60.0, 60.0)
    leds = agent_config({"agent": {"id": "a1"}, "tcl": {"f": 1.0, "d": 0.5}, "law": {"dt": 0.01, "samples_per_tick": 5}})
    assert leds.law.min_on == pytest.approx(0.25)
    with pytest.raises(ValueError, match="resolve"):
        LawConfig().lockout_samples()        # a tick never runs on an unresolved lock-out


def test_cross_field_rules_hold_everywhere():
    with pytest.raises(ValueError, match="lock_gain"):
        LawConfig(lock_gain=0.5)             # 0.5 · 10 s > 1
    with pytest.raises(msgspec.ValidationError, match="reg_reserve"):
        msgspec.convert({"reg_reserve": 0.9}, LawConfig)
    raw = read_toml(SCENARIOS / "case1.toml")
    raw["control"]["reg_reserve"] = 0.9
    with pytest.raises(ScenarioError) as e:
        parse_scenario(raw)
    assert e.value.field == "control.reg_reserve"
