"""What ``tclfleet regulate`` writes about the hours of a run: the per-hour table (``hours.csv``,
the Markdown in ``scores.md``) and the afternoon figure (``afternoon.png``): signal and response,
baseline estimated and true, outdoor temperature and capacity offered and committed, and the
temperature band of sample TCLs — what a person reads a regulated afternoon from."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

HOUR_COLUMNS = [("hour", "{}"), ("composite", "{:.3f}"), ("composite_vs_estimate", "{:.3f}"),
                ("baseline_true_kW", "{:.1f}"), ("baseline_est_kW", "{:.1f}"),
                ("baseline_error_pct_base", "{:+.2f}"), ("baseline_error_pct_capacity", "{:+.1f}"),
                ("capacity_kW", "{:.1f}"), ("offer_up_kW", "{:.1f}"), ("offer_down_kW", "{:.1f}"),
                ("saturated", "{}"), ("ambient_mean_C", "{:.2f}")]


def hours_table(r) -> str:
    """The per-hour scores of one result as a Markdown table."""
    head = "| " + " | ".join(c for c, _ in HOUR_COLUMNS) + " |"
    rows = [head, "|" + "---|" * len(HOUR_COLUMNS)]
    for h in r.metrics["hours"]:
        rows.append("| " + " | ".join(fmt.format(h[c]) for c, fmt in HOUR_COLUMNS) + " |")
    return "\n".join(rows)


def write_hours_csv(r, path: Path) -> None:
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow([c for c, _ in HOUR_COLUMNS])
        for h in r.metrics["hours"]:
            w.writerow([h[c] for c, _ in HOUR_COLUMNS])


def plot_afternoon(r, path: Path, weather=None) -> None:
    """Four panels over the signal's span (hours): r and the response; the baseline the fleet
    estimated and the true counterfactual; outdoor temperature (``weather``: a
    :class:`tclbase.weather.BuildingWeather`, or None) with the capacity offered and committed;
    sample TCL temperatures against the deadband and the guard margin."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    m = r.metrics
    n = r.target.size
    th = r.t[:n] / 3600.0
    fig, ax = plt.subplots(4, 1, figsize=(12, 11), sharex=True)
    ax[0].plot(th, r.response[:n], lw=0.7, color="C0", label="response (vs counterfactual)")
    ax[0].plot(th, r.target, color="k", lw=0.6, label="signal r")
    for h in m["hours"]:
        ax[0].text(h["start_s"] / 3600.0 + 0.5, 1.45, f"{h['composite']:.3f}", ha="center", fontsize=8)
    ax[0].set_ylim(-1.6, 1.65)
    ax[0].set_ylabel("normalised")
    ax[0].set_title(f"{m['scenario']} · {m['signal']} · N = {m['n']} · composite per hour (mean "
                    f"{m['composite']:.3f}, worst {m['composite_min']:.3f})", fontsize=9)
    ax[0].legend(loc="lower left", fontsize=8)
    ax[1].plot(th, r.baseline_true[:n], lw=0.6, color="0.5", label="true baseline (counterfactual run)")
    ax[1].plot(th, r.baseline_est[:n], lw=1.2, color="C3", label="estimated baseline Σ P d")
    ax[1].set_ylabel("kW")
    ax[1].legend(loc="upper right", fontsize=8)
    ax[1].set_title(f"baseline error per hour ≤ {m['baseline_error_pct_base_max']:.2f} % of base", fontsize=9)
    ax2 = ax[2]
    hrs = [h["start_s"] / 3600.0 for h in m["hours"]]
    width = 1.0
    ax2.bar(hrs, [h["offer_down_kW"] for h in m["hours"]], width=width * 0.4, align="edge", color="C0",
            alpha=0.5, label="offered: shed")
    ax2.bar([x + 0.4 for x in hrs], [h["offer_up_kW"] for h in m["hours"]], width=width * 0.4, align="edge",
            color="C1", alpha=0.5, label="offered: add")
    ax2.step(hrs + [hrs[-1] + 1.0], [h["capacity_kW"] for h in m["hours"]] + [m["hours"][-1]["capacity_kW"]],
             where="post", color="k", lw=1.2, label="committed")
    for h in m["hours"]:
        if h["saturated"]:
            ax2.text(h["start_s"] / 3600.0 + 0.5, 0.0, "saturated", ha="center", va="bottom", fontsize=7, color="C3")
    ax2.set_ylabel("capacity, kW")
    ax2.legend(loc="upper left", fontsize=8)
    if weather is not None:
        tw = ax2.twinx()
        tt = np.linspace(0.0, m["duration_s"], 200)
        tw.plot(tt / 3600.0, weather.outdoor(tt + m["start_s"]), color="C3", lw=1.2)
        tw.set_ylabel("outdoor °C", color="C3")
    if r.T_sample.size:
        ax[3].plot(r.t_ticks / 3600.0, r.T_sample, lw=0.5)
    p = r.sim.params
    lo, hi, g = float(p.Tmin.min()), float(p.Tmax.max()), m["comfort_envelope_C"]
    for y, ls in ((lo, "--"), (hi, "--"), (lo - g, ":"), (hi + g, ":")):
        ax[3].axhline(y, color="k", ls=ls, lw=0.8)
    ax[3].set_ylabel("T, °C")
    ax[3].set_xlabel(f"hours into {m['signal']}")
    ax[3].set_title(f"sample temperatures; deadband (--), + guard margin (:); {m['comfort_violation_tcl_min']:.1f} "
                    "TCL-min beyond it", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
