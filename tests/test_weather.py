"""Weather-driven fleets (issue 28): the files, the buildings' ambient, a law that follows it (the
natural cycle at the ambient, dynamic average consensus, the integrated slot clock), slots that
spread wide duty ranges, and the afternoon's hour-by-hour regulation scored against the
counterfactual."""

from __future__ import annotations

import copy
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from coordinator.regsignal import SignalError, parse_signal
from coordinator.slots import balanced_slots
from edge_agent.law import TCLParams, TCLState, da_tick_events, natural_cycle, rc_from_cycle
from edge_agent.law.ambient import cycling_range, natural_duty, set_ambient
from tclbase.schema.core import SchemaError, convert
from tclbase.schema.law import LawConfig
from tclbase.schema.weather import WeatherTable
from tclbase.weather import BuildingWeather, WeatherError, building_ambient, load_weather, read_weather_csv
from tclfleet.sim.regulate import load_raw, regulate
from tclfleet.sim.scenario import ScenarioError, parse_scenario

ROOT = Path(__file__).resolve().parents[1]
AFTERNOON = ROOT / "tclfleet" / "scenarios" / "regulation_afternoon.toml"
pvlib = pytest.importorskip("pvlib")


# ------------------------------------------------------------------------------------------ files
def test_miami_tmy2_is_read_in_degrees_from_its_start():
    s = load_weather(WeatherTable(file="pvlib:12839.tm2", start="07-04T14:00"))
    assert s.t_s[0] == 0.0 and np.all(np.diff(s.t_s) == 3600.0)
    assert s.Ta[0] == pytest.approx(31.1) and s.Ta[10] == pytest.approx(26.7)   # TMY2's tenths of °C
    assert s.ghi[0] > 500 and s.ghi[8] == 0.0                                   # afternoon sun, night
    Ta, ghi = s.at(1800.0)
    assert Ta == pytest.approx((s.Ta[0] + s.Ta[1]) / 2)                          # linear between records


def test_tmy3_from_pvlib_reads_too():
    s = load_weather(WeatherTable(file="pvlib:723170TYA.CSV", start="07-01T12:00"))
    assert s.Ta.size > 24 and -30 < float(s.Ta[0]) < 45


def test_csv_weather_and_its_errors(tmp_path):
    good = tmp_path / "w.csv"
    good.write_text("t_s,Ta,ghi\n0,30,100\n3600,28,0\n")
    s = read_weather_csv(good)
    assert s.at(1800.0)[0] == pytest.approx(29.0)
    cases = {"t_s,T\n0,1\n": "header", "t_s,Ta\n0,abc\n": "line 2", "t_s,Ta\n0,30\n0,31\n": "increase",
             "t_s,Ta\n0,300\n": "outside", "t_s,Ta\n0,30,1\n": "line 2"}
    for text, word in cases.items():
        bad = tmp_path / "bad.csv"
        bad.write_text(text)
        with pytest.raises(WeatherError, match=word):
            read_weather_csv(bad)


@pytest.mark.parametrize("table, field", [
    ({"file": "pvlib:12839.tm2"}, "start"),                      # a TMY file needs its start
    ({"file": "x.tm2", "start": "13-01T00:00"}, "start"),        # no 13th month
    ({"file": "x.csv", "start": "07-01T00:00"}, "start"),        # a CSV is run time already
    ({"file": "x.dat"}, "format"),                               # cannot tell the format
    ({"file": "x.csv", "offset": [3.0, 1.0]}, "offset"),         # inverted range
    ({"file": "x.csv", "solar": 1.0}, "solar"),                  # out of range
    ({"file": "x.csv", "wind": 1.0}, "wind"),                    # unknown key
])
def test_weather_table_errors_name_the_field(table, field):
    with pytest.raises(SchemaError) as e:
        convert(table, WeatherTable, "test")
    assert field in str(e.value)


def test_a_run_the_file_does_not_cover_is_refused(tmp_path):
    f = tmp_path / "short.csv"
    f.write_text("t_s,Ta\n0,30\n600,29\n")
    tab = WeatherTable(file=str(f))
    with pytest.raises(WeatherError, match="covers 600 s"):
        BuildingWeather.draw(load_weather(tab), tab, 10, 1, 3600.0)


def test_building_ambient_is_the_documented_sum():
    Ta = building_ambient(30.0, 500.0, 28.0, np.array([1.0, 2.0]), np.array([1.0, 0.5]), np.array([0.0, 0.002]))
    np.testing.assert_allclose(Ta, [28 + 2 + 1, 28 + 1 + 2 + 1.0])


def test_buildings_draw_from_the_seed_alone():
    tab = WeatherTable(file="pvlib:12839.tm2", start="07-04T14:00", offset=[1.0, 3.0], scale=[0.9, 1.1])
    s = load_weather(tab)
    a, b = BuildingWeather.draw(s, tab, 50, 7, 3600.0), BuildingWeather.draw(s, tab, 50, 7, 7200.0)
    np.testing.assert_array_equal(a.offset, b.offset)     # the run's length changes nothing a house sees
    assert a.Ta_mean == b.Ta_mean
    assert not np.array_equal(a.offset, BuildingWeather.draw(s, tab, 50, 8, 3600.0).offset)


# --------------------------------------------------------------------------------------- the law
def _fleet(n=6):
    f, d = np.linspace(0.0029, 0.0033, n), np.linspace(0.42, 0.48, n)
    R, C = rc_from_cycle(f, d, 1.66, 32.0, 27.0, 3.0)
    return TCLParams(P=1.66, R=R, C=C, Ta=32.0, Ts=27.0, delta=3.0, d=d, f_nat=f)


def test_cycling_range_holds_the_duty_bounds_and_set_ambient_is_eq1():
    p = _fleet()
    lo, hi = cycling_range(p.R, p.C, p.P, p.Ts, p.delta)
    np.testing.assert_allclose(natural_duty(p.R, p.C, p.P, lo, p.Ts, p.delta), 0.05, atol=1e-9)
    np.testing.assert_allclose(natural_duty(p.R, p.C, p.P, hi, p.Ts, p.delta), 0.95, atol=1e-9)
    f0 = p.f_nat.copy()
    df = set_ambient(p, 30.0, lo, hi)
    f, d = natural_cycle(p.R, p.C, p.P, 30.0, p.Ts, p.delta)
    np.testing.assert_allclose(p.d, d)
    np.testing.assert_allclose(df, f - f0)
    assert np.all(p.d < 0.42) and np.all(p.Teq_on == 30.0 - p.P * p.R)
    set_ambient(p, 60.0, lo, hi)                # beyond what the units can cool: held at the bound
    np.testing.assert_allclose(p.d, 0.95, atol=1e-9)


def test_integrated_clock_equals_eq11_while_f_is_constant():
    """The integrated slot clock starts on 2π f t and, with f constant, stays on it (to rounding)."""
    p = _fleet()
    k = np.arange(p.n)
    cfg = LawConfig(dt=1.0, samples_per_tick=10, min_on=0.0, min_off=0.0)
    st_t = TCLState(T=np.full(p.n, 27.0), s=np.zeros(p.n), theta=np.zeros(p.n), f=np.full(p.n, 0.003))
    st_i = st_t.copy()
    cfg_i = LawConfig(dt=1.0, samples_per_tick=10, min_on=0.0, min_off=0.0, phase_clock="integrated")
    from edge_agent.law.thermal import time_constant
    log_decay = -cfg.dt / time_constant(p.R, p.C)
    decay_m = np.exp(cfg.samples_per_tick * log_decay)
    differ = 0
    for tick in range(300):
        a = da_tick_events(p, st_t, tick * 10.0, k, 0.3, cfg, log_decay, decay_m)
        b = da_tick_events(p, st_i, tick * 10.0, k, 0.3, cfg_i, log_decay, decay_m)
        differ += int(np.count_nonzero(np.rint(a / 1.66) != np.rint(b / 1.66)))
        dth = (st_t.theta - st_i.theta + np.pi) % (2 * np.pi) - np.pi
        assert np.abs(dth).max() < 1e-9        # the same phases, to rounding
    assert differ <= 3     # a switch decided by the last bit of the target may land a sample apart
    gap = (st_i.clock - 2 * np.pi * 0.003 * 3000.0 + np.pi) % (2 * np.pi) - np.pi
    assert np.abs(gap).max() < 1e-9


def test_compiled_kernel_runs_the_integrated_clock_as_numpy_does():
    kernels = pytest.importorskip("tclfleet.sim.kernels")
    if not kernels.AVAILABLE:
        pytest.skip("numba not installed")
    p = _fleet(40)
    rng = np.random.default_rng(3)
    k = rng.permutation(p.n)
    cfg = LawConfig(dt=1.0, samples_per_tick=10, min_on=0.0, min_off=0.0, phase_clock="integrated",
                    cycle_factor=1.25)
    st_a = TCLState(T=rng.uniform(25.5, 28.5, p.n), s=np.zeros(p.n), theta=rng.uniform(0, 6, p.n),
                    f=rng.uniform(0.0029, 0.0033, p.n))
    st_b = st_a.copy()
    from edge_agent.law.thermal import time_constant
    log_decay = -cfg.dt / time_constant(p.R, p.C)
    decay_m = np.exp(cfg.samples_per_tick * log_decay)
    from tclfleet.sim.kernel_run import EventKernels
    kern = EventKernels(p, cfg, k, log_decay, decay_m)
    for tick in range(200):
        st_a.f = st_a.f * (1 + 1e-4)   # a frequency that moves (the weather's)
        st_b.f = st_b.f * (1 + 1e-4)
        a = da_tick_events(p, st_a, tick * 10.0, k, 2 * np.pi / p.n, cfg, log_decay, decay_m)
        b = kern.da(st_b, tick * 10.0, 2 * np.pi / p.n, cfg)
        np.testing.assert_array_equal(np.rint(a / 1.66), np.rint(b / 1.66))   # the same TCLs ON
    np.testing.assert_array_equal(st_a.clock, st_b.clock)
    np.testing.assert_array_equal(st_a.theta, st_b.theta)


@pytest.mark.parametrize("lo, hi", [(0.42, 0.48), (0.2, 0.8)])
def test_balanced_slots_spread_both_arc_edges_at_any_duty_spread(lo, hi):
    rng = np.random.default_rng(1)
    n = 1000
    d = rng.uniform(lo, hi, n)
    th = np.linspace(0, 2 * np.pi, 4000, endpoint=False)

    def ripple(k):
        start = -2 * np.pi / n * k
        on = ((th[:, None] - start[None, :]) % (2 * np.pi) < 2 * np.pi * d[None, :]).sum(1)
        return on.std() / on.mean()

    assert sorted(balanced_slots(d)) == list(range(n))
    assert ripple(balanced_slots(d)) < 0.003 < ripple(rng.permutation(n))


# ----------------------------------------------------------------------------------- the afternoon
def test_signal_spans():
    s = parse_signal("pjm:2017-08-02:18-21")
    assert s.duration == 3 * 3600.0 and s.label == "pjm:2017-08-02:18-21"
    for bad in ("pjm:2017-08-02:18-18", "pjm:2017-08-02:20-25"):
        with pytest.raises(SignalError):
            parse_signal(bad)


def _small_afternoon(n=300, hours=2, **regulation):
    raw = load_raw(AFTERNOON)
    raw["fleet"]["n"] = n
    raw["regulation"].update(duration=hours * 3600.0, **regulation)
    return raw


def test_afternoon_scores_every_hour_against_the_counterfactual():
    raw = _small_afternoon()
    r = regulate(raw, parse_signal("pjm:2017-08-01:16-18"), "tclfleet")
    m = r.metrics
    assert m["scored_against"] == "counterfactual" and m["hours_scored"] == 2
    hours = m["hours"]
    # the weather moves the fleet: its baseline falls as the evening cools
    assert hours[1]["baseline_true_kW"] < 0.95 * hours[0]["baseline_true_kW"]
    assert hours[1]["ambient_mean_C"] < hours[0]["ambient_mean_C"]
    for h in hours:
        assert h["capacity_kW"] <= min(h["offer_up_kW"], h["offer_down_kW"]) + 1e-9   # capacity honesty
        assert abs(h["baseline_error_pct_base"]) < 2.0
        assert h["composite"] > 0.8
    assert m["lockout_violations"] == 0
    assert m["switch_ratio"] < 1.5
    # the estimate the fleet made is not the truth it is scored against (different series)
    assert not np.array_equal(r.baseline_est, r.baseline_true)


def test_capacity_beyond_the_offer_is_not_committed_and_the_hour_is_reported():
    raw = _small_afternoon(n=200, hours=1, capacity=0.6)
    m = regulate(raw, parse_signal("pjm:2017-08-01:16-17"), "tclfleet").metrics
    h = m["hours"][0]
    assert h["saturated"] and m["saturated_hours"] == [0]
    assert h["capacity_kW"] == pytest.approx(min(h["offer_up_kW"], h["offer_down_kW"]))
    assert h["capacity_wanted_kW"] > h["capacity_kW"]


def test_constant_ambient_runs_the_same_way():
    raw = _small_afternoon(n=200, hours=1)
    raw.pop("weather")
    m = regulate(raw, parse_signal("pjm:2017-08-01:17"), "tclfleet").metrics
    assert m["weather"] is None and m["hours_scored"] == 1
    assert m["hours"][0]["ambient_mean_C"] == pytest.approx(32.0)


def test_a_missing_weather_file_is_a_scenario_error(tmp_path):
    raw = copy.deepcopy(load_raw(AFTERNOON))
    raw["weather"] = {"file": str(tmp_path / "nope.csv")}
    with pytest.raises(ScenarioError, match="no such file"):
        from tclfleet.sim.population import build_fleet
        build_fleet(parse_scenario(raw), np.random.default_rng(0))


def test_regulate_cli_writes_the_afternoon(tmp_path):
    scen = tmp_path / "aft.toml"
    text = AFTERNOON.read_text().replace("n = 1000", "n = 200").replace("duration = 28800", "duration = 7200")
    scen.write_text(text)
    out = tmp_path / "run"
    p = subprocess.run([sys.executable, "-m", "tclfleet.cli", "regulate", str(scen), "--signal",
                        "pjm:2017-08-01:16-18", "--method", "tclfleet", "-o", str(out), "--no-progress", "--json"],
                       capture_output=True, text=True, cwd=ROOT)
    assert p.returncode == 0, p.stderr
    res = json.loads(p.stdout)
    assert len(res["methods"]["tclfleet"]["hours"]) == 2
    for f in ("afternoon.png", "hours.csv", "scores.md", "metrics.json"):
        assert (out / f).stat().st_size > 0
    assert (out / "hours.csv").read_text().count("\n") == 3
