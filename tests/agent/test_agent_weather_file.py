"""An agent file's own ``[weather]`` table (edge_agent.config.agent_weather): a standalone agent
(``tclfleet agent --config``) follows the weather as a harness-run one does."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from edge_agent.agent_weather import _Weather
from edge_agent.config import agent_config, load_toml
from tclbase.errors import ConfigError

CSV = "t_s,Ta,ghi\n0,30.0,800\n3600,32.0,600\n7200,28.0,0\n86400,28.0,0\n"


def agent_file(tmp_path, weather: str) -> dict:
    (tmp_path / "w.csv").write_text(CSV)
    p = tmp_path / "agent.toml"
    p.write_text(f"""
[agent]
id = "a1"
fleet = "f"
seed = 11
[tcl]
P = 1.66
Ts = 27.0
delta = 3.0
Ta = 32.0
f = 0.003
d = 0.45
{weather}
""")
    return load_toml(p)


def test_an_agent_file_gives_its_building_the_weather(tmp_path):
    cfg = agent_config(agent_file(tmp_path, '[weather]\nfile = "w.csv"\noffset = 3.0\nsolar = 0.001'), tmp_path)
    w = cfg.weather
    assert w["offset"] == 3.0 and w["scale"] == 1.0 and w["solar"] == 0.001
    assert w["series"]["t_s"][:3] == [0.0, 3600.0, 7200.0]
    # the agent's model sees the building's ambient: Ta_mean + (Ta - Ta_mean) + offset + solar · GHI
    # (_Weather reads the law's thermal parameters only)
    law = SimpleNamespace(p=SimpleNamespace(**{k: np.array([getattr(cfg, k)]) for k in ("R", "C", "P", "Ts", "delta")}))
    b = _Weather(w, law)
    assert b.ambient(0.0) == pytest.approx(30.0 + 3.0 + 0.001 * 800)
    assert b.ambient(3600.0) == pytest.approx(32.0 + 3.0 + 0.001 * 600)


def test_a_range_is_drawn_from_the_agents_seed(tmp_path):
    data = agent_file(tmp_path, '[weather]\nfile = "w.csv"\noffset = [2.0, 4.0]\nscale = [0.9, 1.1]')
    a, b = agent_config(data, tmp_path).weather, agent_config(data, tmp_path).weather
    assert 2.0 <= a["offset"] <= 4.0 and 0.9 <= a["scale"] <= 1.1
    assert (a["offset"], a["scale"]) == (b["offset"], b["scale"])          # one seed, one building
    data["agent"]["seed"] = 12
    assert agent_config(data, tmp_path).weather["offset"] != a["offset"]


def test_bad_weather_tables_name_the_field(tmp_path):
    with pytest.raises(ConfigError, match="weather.file"):
        agent_config(agent_file(tmp_path, '[weather]\nfile = "nowhere.csv"'), tmp_path)
    with pytest.raises(ConfigError, match="weather"):
        agent_file(tmp_path, '[weather]\nfile = "w.csv"\nwind = 3')
    with pytest.raises(ConfigError, match="weather.offset"):
        agent_file(tmp_path, '[weather]\nfile = "w.csv"\noffset = "hot"')


def test_no_weather_table_is_the_constant_ambient(tmp_path):
    assert agent_config(agent_file(tmp_path, ""), tmp_path).weather is None
