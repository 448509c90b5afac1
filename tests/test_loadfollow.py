"""Offline load following over the population simulator: closed loop with the exact calculator and the DNN."""

from __future__ import annotations

import math
import os
import subprocess
import sys

import numpy as np
import pytest

from coordinator.reference import PJMRegulation, Steps
from tclfleet.sim import loadfollow as LF


def scenario(n=60, duration=4 * 3600.0, seed=3, d=0.5083, P=14.0):
    return {"name": "lf_test", "seed": seed,
            "fleet": {"n": n, "law": "da", "P": P, "Ts": 24.0, "delta": 2.0, "Ta": 32.0, "f": [0.0026, 0.0036],
                      "d": d},
            "control": {"W": 2e-5 * 100 / n, "lock_gain": 0.02, "max_rate_dev": 0.3, "guard": False},
            "time": {"duration": duration, "dt": 1.0, "control_step": 10.0, "output_every": 30.0}}


@pytest.mark.parametrize("method,tol", [("exact", 0.3), ("dnn", 1.0)])
def test_p_norm_steps_tracked_in_simulation(method, tol):
    """α chosen for each requested P_norm, applied to the simulated fleet, gives that P_norm (settled windows)."""
    if method == "dnn":
        torch = pytest.importorskip("torch")
        torch.set_num_threads(1)
    ref = Steps([(0, 0.0), (1800, 6.0), (3600, 18.0), (5400, 26.0), (7200, 12.0)])
    res = LF.run_load_following(scenario(), ref, LF.LoadFollowConfig(method=method, target="p_norm"),
                                duration=9000.0)
    w = res.windows
    assert len(w) == 5
    settled = [x for x in w if x["settled"]]
    assert len(settled) >= 3
    for x in settled:
        assert abs(x["p_norm_measured"] - x["p_norm_target"]) < tol, x
    assert res.metrics["p_norm_max_abs_pp"] < tol
    # the mean is Σ P d whatever α is: α reshapes the ripple only
    for x in w[1:]:
        assert abs(x["p_mean_kW"] - res.calc.mean_power) / res.calc.mean_power < 0.01
    # α rises with the requested P_norm and stays in [0, 2π/N]
    alphas = [x["alpha"] for x in w]
    assert alphas[1] < alphas[2] < alphas[3] and alphas[4] < alphas[3]
    assert all(0 <= a <= 2 * math.pi / 60 for a in alphas)
    # the schedule pushed to the simulator is the controller's
    sim_alpha = res.sim.alpha
    for x in w:
        i = int(x["t0"])
        assert sim_alpha[i] == pytest.approx(x["alpha"])


def test_rms_reference_unreachable_is_clipped_and_reported():
    sc = scenario(n=40, duration=3 * 3600.0)
    # far above P_rms(0), then below Σ P d (no α makes the RMS that low), then reachable
    ref = Steps([(0, 1e6), (3600, 1.0), (7200, 0.5 * (sc_rms_bounds(sc)[0] + sc_rms_bounds(sc)[1]))])
    res = LF.run_load_following(sc, ref, LF.LoadFollowConfig(method="exact", gain=0.0))
    w = res.windows  # 1800-s windows: 0, 1 → 1e6; 2, 3 → 1 kW; 4, 5 → reachable
    lo, hi = res.calc.reachable()
    assert w[0]["clipped"] and w[0]["p_norm_target"] == pytest.approx(lo)
    assert w[2]["clipped"] and w[2]["p_norm_target"] == pytest.approx(hi)
    assert not w[4]["clipped"] and lo < w[4]["p_norm_target"] < hi
    assert res.metrics["clipped_windows"] == 4


def sc_rms_bounds(sc):
    from coordinator.delay_calculator import DelayCalculator
    from tclfleet.sim.population import build_fleet
    from tclfleet.sim.scenario import parse_scenario

    s = parse_scenario(sc)
    p = build_fleet(s, np.random.default_rng(s.seed))
    calc = DelayCalculator(p.P, p.d)
    return float(calc.rms(calc.alpha_max)[0]), calc.rms0


def test_pjm_reference_window_and_instantaneous_errors():
    sc = scenario(n=60, duration=4 * 3600.0)
    lo, hi = sc_rms_bounds(sc)
    ref = PJMRegulation(p_base=0.5 * (lo + hi), amplitude=0.3 * (hi - lo))
    res = LF.run_load_following(sc, ref, LF.LoadFollowConfig(method="exact"))
    m = res.metrics
    # window-level RMS tracking is tight; the instantaneous P_agg still carries the ripple α leaves
    assert m["rmse_pct_window"] < 1.0
    assert m["rmse_pct_instantaneous"] > 10 * m["rmse_pct_window"]
    assert m["clipped_windows"] == 0


def test_mean_tracking_band_from_eq1():
    # T̄ = Ta − d P R: a 1 °C band (δ/2 − margin with δ = 3, margin 0.5) at P R = 10 °C allows |Δd| = 0.1
    b = LF.mean_tracking_band(P=np.array([2.0, 2.0]), d=np.array([0.5, 0.4]), R=np.array([5.0, 5.0]),
                              delta=np.array([3.0, 3.0]), margin=0.5)
    assert b["max_duty_shift"] == pytest.approx(0.1)
    assert b["mean_kW"] == pytest.approx(1.8)
    assert b["low_kW"] == pytest.approx(1.4) and b["high_kW"] == pytest.approx(2.2)


def test_measure_window_whole_cycles():
    f = 1 / 300.0
    t = np.arange(0, 3600.0)
    p = 100 + 50 * np.sign(np.sin(2 * np.pi * f * t + 0.3))
    rms, mean, span = LF.measure_window(t, p, 700.0, 1800.0, f)
    assert span == pytest.approx(900.0)           # 3 whole cycles
    assert mean == pytest.approx(100, abs=0.5) and rms == pytest.approx(math.sqrt(100**2 + 50**2), rel=2e-3)


def test_config_validation():
    for bad in [dict(window_s=0), dict(settle_s=2000), dict(method="pid"), dict(target="mean"), dict(gain=5)]:
        with pytest.raises(ValueError):
            LF.LoadFollowConfig(**bad).validate()
    with pytest.raises(ValueError, match="law"):
        sc = scenario()
        sc["fleet"]["law"] = "hysteresis"
        LF.run_load_following(sc, Steps([(0, 1.0)]), LF.LoadFollowConfig(target="p_norm"))


def test_cli_loadfollow_store_and_report(tmp_path):
    import tomllib  # noqa: F401  (scenario file written as TOML below)

    sc = tmp_path / "sc.toml"
    sc.write_text('name = "lfcli"\nseed = 1\n[fleet]\nn = 30\nlaw = "da"\nP = 14.0\nTs = 24.0\ndelta = 2.0\n'
                  'Ta = 32.0\nf = [0.0026, 0.0036]\nd = 0.5\n[control]\nW = 6e-5\nguard = false\n'
                  '[time]\nduration = 5400\ndt = 1.0\ncontrol_step = 10.0\n')
    code = "import sys; from tclfleet.cli import main; sys.exit(main())"
    env = {**os.environ, "PYTHONPATH": os.getcwd()}
    db = tmp_path / "t.db"
    r = subprocess.run([sys.executable, "-c", code, "loadfollow", str(sc), "--ref", "pjm", "-o", str(tmp_path / "lf"),
                        "--store", str(db), "--no-progress"], capture_output=True, text=True, env=env)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "lf" / "loadfollow.png").stat().st_size > 10_000
    assert (tmp_path / "lf" / "windows.csv").read_text().count("\n") == 4  # header + 3 windows
    r = subprocess.run([sys.executable, "-c", code, "report", "1", "--store", str(db), "-o", str(tmp_path / "rep")],
                       capture_output=True, text=True, env=env)
    assert r.returncode == 0, r.stderr
    md = (tmp_path / "rep" / "report.md").read_text()
    assert "rmse_pct_window" in md and "p_agg.png" in md and (tmp_path / "rep" / "p_agg.png").exists()
    r = subprocess.run([sys.executable, "-c", code, "loadfollow", str(sc), "--ref", "csv:" + str(tmp_path / "no.csv"),
                        "-o", str(tmp_path / "lf2")], capture_output=True, text=True, env=env)
    assert r.returncode == 2 and "no.csv" in r.stderr
    r = subprocess.run([sys.executable, "-c", code, "report", "99", "--store", str(db)], capture_output=True,
                       text=True, env=env)
    assert r.returncode == 2 and "no run" in r.stderr
