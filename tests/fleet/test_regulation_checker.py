"""The regulation checker on constructed histories: it meters energy counters, passes a fleet
that follows the signal and fails one that does not (no processes: a synthetic history)."""

from __future__ import annotations

import tomllib

import numpy as np
import pytest

from tclfleet.fleet.history import Run
from tclfleet.fleet.plots import draw_plots
from tclfleet.fleet.powercheck import check_regulation, regulation_series
from tclfleet.fleet.scenario import parse_fleet_scenario

pytestmark = pytest.mark.offline

SC = """
name = "t_regcheck"
duration_s = 200
[fleet]
n = 10
[[phases]]
t_s = 0
mode = "desync"
[[phases]]
t_s = 20
mode = "regulate"
[regulation]
signal = "pjm:2017-08-02:20"
[checkers]
regulation_settle_s = 0
regulation_min_composite = 0.9
"""


def history(follow: bool, n: int = 10, speedup: float = 20.0) -> tuple[Run, object]:
    sc = parse_fleet_scenario(tomllib.loads(SC))
    t0 = epoch = 1000.0
    from coordinator.regsignal import pjm_signal
    sig = pjm_signal("2017-08-02", 20)
    base, cap = 10.0, 1.0
    # signal frames every 0.1 s of run time from the regulate phase on (2 fleet s)
    t_sig = np.arange(20.0, 200.0, 0.1)
    r_at = sig.at((t_sig - 20.0) * speedup)
    events = [{"kind": "signal", "t_run": float(t), "detail": {"r": float(r), "base": base, "cap": cap}}
              for t, r in zip(t_sig, r_at)]
    # each agent's meter: reports every 0.2 s of run time; fleet power = base + cap·r (or base)
    t_rep = np.arange(0.0, 200.0, 0.2)
    tf = (t_rep + t0 - epoch) * speedup
    p_fleet = base + (cap * sig.at(tf - 20 * speedup) if follow else 0.0) * (tf >= 20 * speedup)
    E = np.concatenate(([0.0], np.cumsum(p_fleet[:-1] * np.diff(tf)) / 3600.0)) / n
    tm = {f"a{i}": {"t_fleet": tf, "E": E} for i in range(n)}
    agents = {f"a{i}": {"speedup": speedup, "epoch": epoch} for i in range(n)}
    return Run(t0=t0, duration=200.0, agents=agents, tm=tm, counters={}, events=events, samples=np.zeros((0, 4))), sc


def test_a_fleet_that_follows_passes_and_the_meter_reads_its_power(tmp_path):
    run, sc = history(True)
    ser = regulation_series(run, sc)
    np.testing.assert_allclose(ser["p"], 10.0 + ser["resp"] * 1.0)
    v = check_regulation(run, sc)
    assert v.passed and v.details["composite"] > 0.97, v.summary
    draw_plots([v], run, sc, tmp_path)
    assert v.plot == "check_regulation.png" and (tmp_path / "check_regulation.png").exists()


def test_a_fleet_that_ignores_the_signal_fails():
    run, sc = history(False)
    v = check_regulation(run, sc)
    assert not v.passed and v.details["accuracy"] < 0.2 and v.details["precision"] == 0.0, v.summary


NO_REG = """
name = "t_noreg"
duration_s = 200
[fleet]
n = 10
[[phases]]
t_s = 0
mode = "desync"
"""


def test_no_regulate_phase_is_skipped_and_no_frames_fail():
    run, sc = history(True)
    run.events = []
    assert not check_regulation(run, sc).passed
    v = check_regulation(run, parse_fleet_scenario(tomllib.loads(NO_REG)))
    assert v.passed and v.details == {"skipped": True}
