"""The paper's figures, reproduced with stated tolerances. Each assertion fails if the law breaks
(no consensus, no desynchronisation, wrong duty mapping, wrong thermal model)."""

from __future__ import annotations

import numpy as np
import pytest

from tclfleet.reproduce import EXPERIMENTS, consensus_check, run, run_reproduction

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp("repro") / "reproduce"
    res = run_reproduction(out, progress=False)
    return out, res


def rows(res, exp):
    return {r.quantity: r.ours for r in res[exp].rows}


def test_case1_mean_and_fluctuation(report):
    r = rows(report[1], "case1")
    # mean = Σ P d: within 0.5 % of the paper's 750.32 kW (sampling of d), ripple ±1–3 % (paper ±2.67 %)
    assert r["P_agg mean (steady)"] == pytest.approx(750.32, rel=0.005)
    assert r["P_agg RMS (steady)"] == pytest.approx(750.45, rel=0.005)
    assert 1.0 < r["fluctuation ± (half peak-to-peak / mean)"] < 3.0
    assert r["frequency spread after consensus (max−min)/mean"] < 1e-9


def test_case2_mean_and_fluctuation(report):
    r = rows(report[1], "case2")
    assert r["P_agg mean (steady)"] == pytest.approx(8.4444, rel=0.005)
    assert r["fluctuation ± (half peak-to-peak / mean)"] < 2.5


def test_da_beats_kuramoto_on_heterogeneous_n100(report):
    r = rows(report[1], "kuramoto_vs_da")
    da = r["DA eq. (10)–(11): fluctuation ±"]
    assert da < 2.0  # the paper's ±2 %
    # DA switches at the fleet mean frequency; the Boolean oscillator is driven far above it
    assert r["DA eq. (10)–(11): common switching frequency"] == pytest.approx(0.271, rel=0.01)
    assert r["Kuramoto eq. (4)–(6): common switching frequency"] > 3 * 0.271


def test_random_vs_desync(report):
    d = report[1]["random_vs_desync"].data
    # desynchronisation removes most of the ripple at both sizes
    assert d["n100"]["ripple_reduction_pct"] > 60
    assert d["n10000"]["ripple_reduction_pct"] > 60
    # the paper's P_red(t) peak: tens of percent at N = 100, a few percent at N = 10⁴
    assert 15 < d["n100"]["p_red_peak_pct"] < 60
    assert 1 < d["n10000"]["p_red_peak_pct"] < 6


def test_load_following_p_norm_follows_alpha_and_mean_does_not(report):
    segs = report[1]["load_following"].data["segments"]
    means = np.array([s["p_mean"] for s in segs])
    assert np.ptp(means) / means.mean() < 0.005  # α does not move the mean
    p_norm = [(s["p_rms"]) for s in segs]
    base = p_norm[0]
    for s in segs[1:]:
        measured = (base - s["p_rms"]) / base * 100
        assert measured == pytest.approx(s["p_norm_pred"], abs=1.5)
    assert segs[4]["p_norm_pred"] > 25  # α = 2π/N flattens the fleet


def test_competitive_benchmark(report):
    r = rows(report[1], "competitive")
    assert r["DA relative error"] < 3.0
    assert r["DA RMSE% eq. (12), steady window"] < 1.5


def test_hardware_sequence(report):
    r = rows(report[1], "hardware")
    vals = {k.split(":")[0]: v for k, v in r.items()}
    rand = float(vals["random (0–6.25 s)"].split("/")[0])
    sync = float(vals["synchronised (6.25–12 s)"].split("/")[0])
    desync, leds = vals["desynchronised α = π/2 (12–18 s)"].split("/")
    assert sync > 0.99 and float(desync) < 0.05 and 0.05 < rand < 0.9
    assert leds.strip() in ("1–3", "2–2", "1–2", "2–3")


def test_report_written(report):
    out = report[0]
    md = (out / "report.md").read_text()
    assert "| Case 1 |" in md and "What α can and cannot do" in md
    for name in ("case1_power.png", "load_following.png", "hardware4.png", "random_vs_desync_n100.png"):
        assert (out / name).stat().st_size > 10_000


def test_broken_law_fails_the_case1_check():
    # without the phase separation the fleet stays synchronised: the tolerance above must reject it
    r = run("case1", quick=True, progress=False, control__alpha=0.0)
    assert r.metrics["fluctuation_pct"] > 50


def test_n4_heterogeneous_consensus_is_the_mean_of_the_natural_frequencies():
    """Eq. (10) on 4 TCLs with different natural frequencies: each one's switching (its phase rate
    over the steady window) must settle on the mean of the four — not on any input value."""
    r = run("da_n4", quick=False, progress=False)
    c = consensus_check(r)
    assert c["expected_Hz"] == pytest.approx(float(np.mean(r.params.f_nat)), rel=1e-15)
    assert c["natural_rel_spread"] > 0.05                           # really heterogeneous
    assert min(abs(f - c["expected_Hz"]) for f in c["f_nat_Hz"]) > 1e-3   # no TCL sat at the mean already
    assert c["passed"] and c["max_rel_dev"] <= 1e-9, c


def test_broken_consensus_fails_the_n4_check():
    # W = 0: every TCL keeps its own frequency; their *average* is still the mean, so the check must
    # judge each TCL, and it does
    c = consensus_check(run("da_n4", quick=False, progress=False, control__W=0.0))
    assert not c["passed"] and c["max_rel_dev"] > 0.01, c


def test_n4_row_reports_the_check(tmp_path):
    e = EXPERIMENTS["kuramoto_vs_da"](tmp_path, False, False)
    row = next(r for r in e.rows if r.quantity.startswith("DA eq. (10): common frequency of the 4 TCLs"))
    c = e.data["n4_consensus"]
    assert row.note.endswith(": pass") and c["passed"]
    lo_hi, expected = row.ours.split(" / ")
    assert float(expected) == pytest.approx(c["expected_Hz"], abs=1e-6)
    assert all(float(x) == pytest.approx(c["expected_Hz"], abs=1e-6) for x in lo_hi.split("–"))
