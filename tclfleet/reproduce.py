"""``tclfleet reproduce``: every numeric result of the paper, paper beside ours.

Each experiment runs shipped scenarios (``tclfleet/scenarios/*.toml``), derives the paper's
figure of merit, and returns rows ``(experiment, quantity, paper, ours, note)``. The report
(``report.md`` + PNGs + ``results.json``) is written atomically into the output folder.
Choices made where the paper is inconsistent are stated in :data:`CHOICES`.
"""

from __future__ import annotations

import copy
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tclbase.runfolder import atomic_dir, write_json
from tclfleet import metrics as M
from tclfleet.sim.output import figure, plot_frequency, plot_power, plot_sample, save
from tclfleet.sim.population import SimResult, simulate
from tclfleet.sim.scenario import parse_scenario

SCENARIOS = Path(__file__).parent / "scenarios"

CHOICES = [
    "**Thermal parameters.** The case study's R = 9.8 °C/kW and C = 0.0746 with P = 1.66 kW and Ta = 32 °C give, "
    "through eq. (1), f ≈ 0.43 mHz and d ≈ 0.30 — not the measured f ≈ 3.1 mHz, d = 0.452 (Table III). tclfleet "
    "drives the switching law from (f, d) as the paper does and gives every TCL the (R, C) for which eq. (1) "
    "cycles at exactly its (f, d) (closed form in `edge_agent.law.thermal.rc_from_cycle`). Temperatures are then "
    "physically consistent with the switching.",
    "**Units.** Time is in seconds throughout; C in kWh/°C (Table I), so τ = 3600 R C s. The Kuramoto ω and K "
    "(\"Hz\", \"MHz\" in Table I) are read as rad/s on the seconds scale of the paper's Remark.",
    "**Phase continuity.** Eq. (11) uses the absolute clock inside sin(2π f_i t + α k_i): while f_i converges the "
    "phase jumps by 2π Δf t. tclfleet keeps a continuous phase and locks it, rate-limited to ±ρ of 2πf, onto the "
    "eq. (11) slot on the shared clock; the steady state is the paper's (`phase_mode = \"absolute\"` gives eq. (11) "
    "as written).",
    "**Random baseline.** \"Random\" is the uncontrolled fleet: plain thermostats (eq. (1)) with random initial "
    "temperatures, so each cycles at its own (f, d) with a random phase.",
    "**P_red.** The paper's P_red = (P_random − P_desync)/P_random is a time series (its Fig. 10); we report its "
    "peak over the steady window (and the peak difference in kW, the paper's \"560 kW\"), plus the reduction of the "
    "peak-to-peak ripple, which is what desynchronisation removes.",
    "**Competitive benchmark.** P_ref is the fleet's ideal flat demand Σ P_i d_i and P_base = P_ref; RMSE% "
    "(eq. (12)) is over the whole run including the start from random phases, relative error is the largest "
    "|P_agg − P_ref|/P_ref in the steady window.",
    "**Comfort guard.** On in Cases 1–2 and the random/desync comparison (margin 0.5 °C); overrides are counted "
    "and reported. It is off in the small Kuramoto-vs-DA and hardware runs to show the bare law.",
]


@dataclass
class Row:
    experiment: str
    quantity: str
    paper: str
    ours: float | str
    unit: str = ""
    note: str = ""


@dataclass
class ExpResult:
    rows: list[Row] = field(default_factory=list)
    figures: list[tuple[str, str]] = field(default_factory=list)  # (file, caption)
    data: dict[str, Any] = field(default_factory=dict)


def load_raw(name: str) -> dict[str, Any]:
    return tomllib.loads((SCENARIOS / f"{name}.toml").read_text())


def run(name: str, quick: bool, progress: bool, **overrides: Any) -> SimResult:
    raw = copy.deepcopy(load_raw(name))
    for dotted, v in overrides.items():
        sect, key = dotted.split("__")
        raw.setdefault(sect, {})[key] = v
    if quick and raw["time"]["duration"] >= 3600:
        raw["time"]["duration"] = raw["time"]["duration"] / 2
        raw["time"]["steady_after"] = raw["time"]["steady_after"] / 2
    return simulate(parse_scenario(raw), progress=progress)


def phase_rates(res: SimResult, t0: float) -> np.ndarray:
    """Switching frequency of each sampled TCL from its unwrapped phase after ``t0``, Hz."""
    sel = res.out_t >= t0
    th = np.unwrap(res.sample_theta[sel], axis=0)
    dur = res.out_t[sel][-1] - res.out_t[sel][0]
    return (th[-1] - th[0]) / (2 * np.pi * dur)


def phase_frequency(res: SimResult, t0: float) -> float:
    """Mean switching frequency of the sampled TCLs from their unwrapped phase after ``t0``, Hz."""
    return float(np.mean(phase_rates(res, t0)))


CONSENSUS_TOL = 1e-9   # relative: eq. (10) is integrated exactly on the complete graph


def consensus_check(res: SimResult) -> dict[str, Any]:
    """Eq. (10) on the complete graph conserves Σ f_i: every TCL must end up switching at the mean of
    the fleet's natural frequencies. Measured from each TCL's phase over the steady window (what its
    switch does), not from the consensus state; passes when the largest relative deviation of any
    TCL from the mean is within :data:`CONSENSUS_TOL`. Needs every TCL sampled."""
    f_nat = res.params.f_nat
    if res.sample_theta.shape[1] != f_nat.size:
        raise ValueError("consensus_check needs every TCL sampled (output.sample_tcls >= n)")
    rates = phase_rates(res, res.scenario.steady_after)
    expected = float(f_nat.mean())
    dev = float(np.max(np.abs(rates - expected)) / expected)
    return {"f_nat_Hz": f_nat.tolist(), "expected_Hz": expected, "measured_Hz": rates.tolist(),
            "max_rel_dev": dev, "natural_rel_spread": float(np.ptp(f_nat) / expected), "tol": CONSENSUS_TOL,
            "passed": dev <= CONSENSUS_TOL}


def exp_case(name: str, paper_mean: float, paper_rms: float, paper_fluct: float, unit_scale: float,
             unit: str) -> Callable[[Path, bool, bool], ExpResult]:
    def go(out: Path, quick: bool, progress: bool) -> ExpResult:
        r = run(name, quick, progress)
        m = r.metrics
        plot_power(r, out / f"{name}_power.png")
        plot_sample(r, out / f"{name}_temperatures.png")
        plot_frequency(r, out / f"{name}_frequency.png")
        e = ExpResult(data={"metrics": m})
        label = name.replace("case", "Case ")
        e.rows += [
            Row(label, "P_agg RMS (steady)", f"{paper_rms / unit_scale:g}", m["p_rms_kW"] / unit_scale, unit),
            Row(label, "P_agg mean (steady)", f"{paper_mean / unit_scale:g}", m["p_mean_kW"] / unit_scale, unit,
                f"Σ P d = {m['p_target_kW'] / unit_scale:.4f} {unit}"),
            Row(label, "fluctuation ± (half peak-to-peak / mean)", f"{paper_fluct:g}", m["fluctuation_pct"], "%"),
            Row(label, "frequency spread after consensus (max−min)/mean", "—", m["f_spread_rel"], ""),
            Row(label, "comfort: worst excursion beyond deadband", "unimpaired", m["comfort"]["worst_excursion_C"],
                "°C", f"guard overrides {m['guard_overrides']} (N = {m['n']})"),
        ]
        e.figures += [(f"{name}_power.png", f"{label}: aggregate power"),
                      (f"{name}_temperatures.png", f"{label}: temperatures and phase portrait of a sample"),
                      (f"{name}_frequency.png", f"{label}: frequency consensus (eq. 10) and order parameter")]
        return e
    return go


def exp_kuramoto_vs_da(out: Path, quick: bool, progress: bool) -> ExpResult:
    e = ExpResult()
    for n in (4, 100):
        ku = run(f"kuramoto_n{n}", quick, progress)
        da = run(f"da_n{n}", quick, progress)
        label = f"Kuramoto vs DA, N = {n}"
        for tag, r in (("Kuramoto eq. (4)–(6)", ku), ("DA eq. (10)–(11)", da)):
            e.rows.append(Row(label, f"{tag}: fluctuation ±", "±2 %" if n == 100 else "—",
                              r.metrics["fluctuation_pct"], "%"))
        e.rows.append(Row(label, "Kuramoto eq. (4)–(6): common switching frequency",
                          "ω_FFT = 0.298 Hz" if n == 4 else "—", phase_frequency(ku, ku.scenario.steady_after), "Hz",
                          "" if n == 4 else "spread of phase rates"))
        if n == 100:
            e.rows.append(Row(label, "DA eq. (10)–(11): common switching frequency", "—",
                              phase_frequency(da, da.scenario.steady_after), "Hz", "spread of phase rates"))
        else:
            c = consensus_check(da)
            f_nat = np.asarray(c["f_nat_Hz"])
            e.rows.append(Row(label, "DA eq. (10): common frequency of the 4 TCLs / mean of their natural "
                                     f"frequencies ({f_nat.min():.4f}–{f_nat.max():.4f} Hz)", "= mean f_i (eq. 10)",
                              f"{min(c['measured_Hz']):.6f}–{max(c['measured_Hz']):.6f} / {c['expected_Hz']:.6f}", "Hz",
                              f"largest relative deviation of a TCL from the mean {c['max_rel_dev']:.1e} (natural spread "
                              f"{100 * c['natural_rel_spread']:.1f} %), tolerance {c['tol']:g}: "
                              f"{'pass' if c['passed'] else 'FAIL'}"))
            e.data["n4_consensus"] = c
        for tag, r in (("Kuramoto eq. (4)–(6)", ku), ("DA eq. (10)–(11)", da)):
            plot_power(r, out / f"{r.scenario.name}_power.png")
            e.figures.append((f"{r.scenario.name}_power.png", f"{tag}, N = {n}: aggregate power"))
        e.data[f"n{n}"] = {"kuramoto": ku.metrics, "da": da.metrics}
    return e


def exp_random_vs_desync(out: Path, quick: bool, progress: bool) -> ExpResult:
    e = ExpResult()
    for n, paper_pct, paper_kw in ((100, "~40", "560"), (10000, "~2", "2800")):
        rnd = run(f"random_n{n}", quick, progress)
        des = run(f"desync_n{n}", quick, progress)
        sel = rnd.t >= rnd.scenario.steady_after
        pr, pd = rnd.p_agg[sel], des.p_agg[sel]
        red_t = M.p_red_pct(pr, pd)
        ripple_red = float(M.p_red_pct(np.ptp(pr), np.ptp(pd)))
        label = f"Random vs desync, N = {n}"
        e.rows += [
            Row(label, "P_red(t) peak over steady window", paper_pct, float(red_t.max()), "%"),
            Row(label, "largest P_random − P_desync", paper_kw, float((pr - pd).max()), "kW"),
            Row(label, "peak-to-peak ripple reduction", "—", ripple_red, "%",
                f"ripple {np.ptp(pr):.0f} → {np.ptp(pd):.0f} kW"),
            Row(label, "fluctuation ± random / desync", "—",
                f"{rnd.metrics['fluctuation_pct']:.2f} / {des.metrics['fluctuation_pct']:.2f}", "%"),
        ]
        _plot_random_vs_desync(rnd, des, red_t, sel, out / f"random_vs_desync_n{n}.png")
        e.figures.append((f"random_vs_desync_n{n}.png", f"{label}: P_agg of both and P_red(t)"))
        e.data[f"n{n}"] = {"p_red_peak_pct": float(red_t.max()), "ripple_reduction_pct": ripple_red,
                           "random": rnd.metrics, "desync": des.metrics}
    return e


def _plot_random_vs_desync(rnd: SimResult, des: SimResult, red_t: np.ndarray, sel: np.ndarray, path: Path) -> None:
    fig, (a1, a2) = figure(2, 1, (9, 5.5), sharex=True)
    th = rnd.t / 3600
    a1.plot(th, rnd.p_agg, lw=0.5, label="random (thermostats)")
    a1.plot(th, des.p_agg, lw=0.5, label="desynchronised (DA, α = 2π/N)")
    a1.set_ylabel("P_agg [kW]")
    a1.legend(fontsize=8)
    a1.set_title(f"N = {rnd.scenario.n}")
    a2.plot(th[sel], red_t, lw=0.5, color="tab:green")
    a2.set_ylabel("P_red [%]")
    a2.set_xlabel("time [h]")
    save(fig, path, (a1, a2))


def exp_load_following(out: Path, quick: bool, progress: bool) -> ExpResult:
    r = run("load_following", False, progress)
    sc, p = r.scenario, r.params
    e = ExpResult()
    bounds = [ph.t for ph in sc.schedule] + [sc.duration]
    seg_rms, rows = [], []
    # analytic steady state of the same fleet at each α (the delay calculator's model)
    theta = np.linspace(0, 2 * np.pi, 4096, endpoint=False)
    k = np.arange(sc.n)
    rms0 = M.rms(M.steady_state_aggregate(theta, p.d, p.P, k, 0.0))
    for ph, t1 in zip(sc.schedule, bounds[1:]):
        # a whole number of common cycles from the segment's second half: RMS and mean of a rippled
        # signal over a fractional cycle would be biased
        row_i = np.searchsorted(r.out_t, ph.t + 0.5 * (t1 - ph.t))
        period = 1.0 / r.f_stats[min(row_i, len(r.f_stats) - 1), 0]
        span = np.floor(0.5 * (t1 - ph.t) / period) * period
        sel = (r.t >= t1 - span) & (r.t < t1)
        seg_rms.append(M.rms(r.p_agg[sel]))
        pred = float(M.p_norm_pct(rms0, M.rms(M.steady_state_aggregate(theta, p.d, p.P, k, ph.alpha))))
        rows.append((ph.t, ph.alpha, seg_rms[-1], float(r.p_agg[sel].mean()), pred))
    base = seg_rms[0]
    for t0, alpha, rms_a, mean_a, pred in rows:
        e.rows.append(Row("Load following, N = 100", f"α = {alpha * sc.n / (2 * np.pi):.3f}·2π/N from t = {t0 / 3600:g} h: "
                          "P_norm", "Fig. 8", float(M.p_norm_pct(base, rms_a)), "%",
                          f"delay calculator {pred:.2f} %; mean P_agg {mean_a:.1f} kW"))
    e.data["segments"] = [{"t": t0, "alpha": a, "p_rms": pr, "p_mean": pm, "p_norm_pred": pp} for t0, a, pr, pm, pp in rows]
    fig, (a1, a2) = figure(2, 1, (9, 5.5), sharex=True)
    th = r.t / 3600
    win = int(600 / sc.dt)
    rms_run = np.sqrt(np.convolve(r.p_agg ** 2, np.ones(win) / win, mode="same"))
    a1.plot(th, M.p_norm_pct(base, rms_run), lw=0.8, label="P_norm (10-min RMS)")
    a1.step([x[0] / 3600 for x in rows] + [sc.duration / 3600], [x[4] for x in rows] + [rows[-1][4]], where="post",
            color="k", ls="--", lw=0.8, label="delay calculator target")
    a1.set_ylabel("P_norm [%]")
    a1.legend(fontsize=8)
    a2.plot(th, r.p_agg, lw=0.4)
    a2.axhline(float(p.P @ p.d), color="k", ls="--", lw=0.8, label="Σ P d (mean whatever α)")
    a2.set_ylabel("P_agg [kW]")
    a2.set_xlabel("time [h]")
    a2.legend(fontsize=8)
    save(fig, out / "load_following.png", (a1, a2))
    e.figures.append(("load_following.png", "Load following: P_norm and P_agg as α steps (N = 100, P = 14 kW)"))
    return e


def exp_competitive(out: Path, quick: bool, progress: bool) -> ExpResult:
    r = run("case1", quick, progress)
    m = r.metrics
    e = ExpResult(data={"metrics": m})
    e.rows += [
        Row("Competitive benchmark (Case 1)", "DA relative error", "2.49", m["relative_error_pct_steady"], "%"),
        Row("Competitive benchmark (Case 1)", "DA RMSE% eq. (12), whole run", "4.8685", m["rmse_pct_total"], "%"),
        Row("Competitive benchmark (Case 1)", "DA RMSE% eq. (12), steady window", "—", m["rmse_pct_steady"], "%"),
    ]
    e.data["literature"] = {"Callaway 2009": ["5", "1"], "Vrettos 2012": ["30–50", "1.18–8"],
                            "Bomela 2018": ["4–8", "2.31–5.89"], "Koch 2011": ["–", "2.27"],
                            "Bajaria 2019": ["2", "6.3"]}
    return e


def exp_hardware(out: Path, quick: bool, progress: bool) -> ExpResult:
    r = run("hardware4", False, progress)
    e = ExpResult()
    windows = {"random (0–6.25 s)": (1.0, 6.25), "synchronised (6.25–12 s)": (9.0, 12.0),
               "desynchronised α = π/2 (12–18 s)": (15.0, 18.0)}
    for label, (a, b) in windows.items():
        sel = (r.out_t >= a) & (r.out_t < b)
        th = r.sample_theta[sel]
        rr = float(np.mean(np.abs(np.mean(np.exp(1j * th), axis=1))))
        ps = r.p_agg[(r.t >= a) & (r.t < b)]
        e.rows.append(Row("Hardware sequence, N = 4", f"{label}: order parameter r / LEDs on (min–max)",
                          "Fig. 11–13", f"{rr:.3f} / {ps.min() / r.params.P[0]:.0f}–{ps.max() / r.params.P[0]:.0f}"))
    fig, ax = figure()
    for j in range(r.sample_s.shape[1]):
        ax.step(r.out_t, r.sample_s[:, j] * 0.8 + 1.2 * j, where="post", lw=0.8)
    for x in (6.25, 12.0):
        ax.axvline(x, color="k", ls=":", lw=0.8)
    ax.set_yticks([0.4 + 1.2 * j for j in range(4)], [f"LED {j}" for j in range(4)])
    ax.set_xlabel("time [s]")
    ax.set_title("4 LEDs: random → synchronised → desynchronised (α = π/2)")
    save(fig, out / "hardware4.png")
    e.figures.append(("hardware4.png", "The hardware sequence (4 agents), as an oscilloscope would show it"))
    return e


def exp_regulation(out: Path, quick: bool, progress: bool) -> ExpResult:
    """Beyond the paper: mean-power regulation on one PJM RegD hour, three methods side by side."""
    from .sim.regulate import load_raw as load_reg
    from .sim.regulate import pjm_signal, regulate
    from .sim.regulate_cli import plot_response

    raw = load_reg(SCENARIOS / "regulation_case1.toml")
    if quick:
        raw["fleet"]["n"], raw["regulation"]["start"] = 200, 3600
    sig = pjm_signal("2017-08-01", 17)
    res = {m: regulate(raw, sig, m) for m in ("tclfleet", "alpha", "setpoint")}
    e = ExpResult()
    names = {"tclfleet": "tclfleet duty channel", "alpha": "(a) paper's α load following",
             "setpoint": "(b) set-point broadcast"}
    for m, r in res.items():
        x = r.metrics
        e.rows.append(Row(f"Regulation, N = {x['n']}, {sig.label}, 10 % capacity", f"{names[m]}: PJM composite",
                          "– (not in the paper)", x["composite"], "",
                          f"accuracy {x['accuracy']:.2f}, delay {x['delay']:.2f}, precision {x['precision']:.2f}; "
                          f"{x['comfort_violation_tcl_min']:.1f} TCL-min beyond deadband + margin; "
                          f"switchings {x['switch_ratio']:.2f}× free"))
    e.data["regulation"] = {m: r.metrics for m, r in res.items()}
    plot_response(res, out / "regulation.png")
    e.figures.append(("regulation.png", f"Regulation: PJM RegD ({sig.label}) against each method's response"))
    return e


EXPERIMENTS: dict[str, Callable[[Path, bool, bool], ExpResult]] = {
    "case1": exp_case("case1", 750.3203, 750.4472, 2.67, 1.0, "kW"),
    "case2": exp_case("case2", 8444.4, 8445.3, 2.5, 1000.0, "MW"),
    "kuramoto_vs_da": exp_kuramoto_vs_da,
    "random_vs_desync": exp_random_vs_desync,
    "load_following": exp_load_following,
    "competitive": exp_competitive,
    "hardware": exp_hardware,
    "regulation": exp_regulation,
}


def _fmt(v: float | str) -> str:
    if isinstance(v, str):
        return v
    if v == 0 or (1e-3 <= abs(v) < 1e5):
        return f"{v:.4g}" if abs(v) < 10 else f"{v:.2f}" if abs(v) < 1000 else f"{v:.1f}"
    return f"{v:.3g}"


def table(rows: list[Row]) -> str:
    lines = ["| experiment | quantity | paper | tclfleet | unit | note |", "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r.experiment} | {r.quantity} | {r.paper} | {_fmt(r.ours)} | {r.unit} | {r.note} |")
    return "\n".join(lines)


def run_reproduction(out: Path, only: list[str] | None = None, quick: bool = False,
                     progress: bool = True) -> dict[str, ExpResult]:
    """Run the experiments, print the table, write ``report.md``/``results.json``/PNGs into ``out``."""
    names = only or list(EXPERIMENTS)
    results: dict[str, ExpResult] = {}
    with atomic_dir(out, overwrite=True) as tmp:
        for name in names:
            if progress:
                print(f"[reproduce] {name} ...", flush=True)
            results[name] = EXPERIMENTS[name](tmp, quick, progress)
        rows = [r for name in names for r in results[name].rows]
        md = ["# tclfleet — reproduction of Singh & Bajaria", "",
              "Every number below was computed by `tclfleet reproduce` from the scenarios in "
              "`tclfleet/scenarios/`; the paper's value stands beside ours.", "", table(rows), ""]
        if "competitive" in results:
            md += ["## Competitive benchmark (paper's Table IV, literature values as quoted there)", "",
                   "| method | relative error (%) | RMSE (%) |", "|---|---|---|"]
            for k, (a, b) in results["competitive"].data["literature"].items():
                md.append(f"| {k} | {a} | {b} |")
            m = results["competitive"].data["metrics"]
            md += ["| Distributed averaging (paper) | 2.49 | 4.8685 |",
                   f"| Distributed averaging (tclfleet, Case 1) | {m['relative_error_pct_steady']:.2f} | "
                   f"{m['rmse_pct_total']:.4f} |", ""]
        md += ["## What α can and cannot do", "",
               "The phase separation α only reshapes the ripple: in steady state every TCL is ON for the fraction "
               "d_i of each cycle, so the mean aggregate is Σ P_i d_i for any α (see the load-following rows: the "
               "mean P_agg stays put while P_norm — an RMS quantity — follows α). Tracking a utility's *mean* demand "
               "needs duty-cycle or set-point modulation bounded by comfort.", "",
               "## Choices where the paper is inconsistent or silent", ""]
        md += [f"- {c}" for c in CHOICES]
        md += ["", "## Figures", ""]
        for name in names:
            for f, cap in results[name].figures:
                md += [f"### {cap}", "", f"![{cap}]({f})", ""]
        (tmp / "report.md").write_text("\n".join(md) + "\n")
        write_json(tmp / "results.json", {
            "rows": [r.__dict__ for r in rows],
            "data": {k: v.data for k, v in results.items()},
        })
    print(table(rows))
    print(f"\nreport: {out / 'report.md'}")
    return results


