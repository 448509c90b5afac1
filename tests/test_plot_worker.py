"""The simulator's plotting process: the same PNGs as plotting in-process, failures surface."""

from __future__ import annotations

from pathlib import Path

import pytest

from tclfleet.sim.output import PlotWorker, plot_run
from tclfleet.sim.population import simulate
from tclfleet.sim.scenario import parse_scenario, read_toml

SCENARIOS = Path(__file__).resolve().parent.parent / "tclfleet" / "scenarios"


def _result():
    raw = read_toml(SCENARIOS / "da_n100.toml")
    raw["time"]["duration"] = 60   # a minute of the shipped DA scenario: power, temperatures, frequencies
    raw["time"]["steady_after"] = 30
    return simulate(parse_scenario(raw), progress=False)


def test_plot_worker_draws_what_plot_run_draws(tmp_path):
    res = _result()
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    plot_run(res, tmp_path / "a")
    w = PlotWorker()
    w.render(res, tmp_path / "b")
    w.wait()
    names = sorted(p.name for p in (tmp_path / "a").iterdir())
    assert names == sorted(p.name for p in (tmp_path / "b").iterdir()) and "power.png" in names
    for n in names:   # Agg renders deterministically: the same bytes
        assert (tmp_path / "a" / n).read_bytes() == (tmp_path / "b" / n).read_bytes(), n


def test_plot_worker_failure_is_raised_and_unused_worker_exits(tmp_path):
    w = PlotWorker()
    w.render("not a result", tmp_path)
    with pytest.raises(RuntimeError, match="plotting failed"):
        w.wait()
    idle = PlotWorker()
    idle.close()          # never sent anything: the child is told to stop, and does
    assert not idle._proc.is_alive()
