"""The checkers' plots, drawn after judging from what each verdict's ``figure`` holds (the series the
checker judged) and the history: one PNG per checker in the run folder, named in ``Verdict.plot``.
A verdict with an empty figure gets no plot."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from .history import Run
from .scenario import FleetScenario
from .timeline import fault_windows
from .verdict import Verdict


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _shade(ax, run: Run) -> None:
    """The nemesis' faults over a time axis: spans, and dotted lines for the instant ones."""
    for a, b, name in fault_windows(run):
        if b > a:
            ax.axvspan(a, b, color="tab:red", alpha=0.12)
        else:
            ax.axvline(a, color="tab:red", lw=0.8, ls=":")
        ax.text(a, ax.get_ylim()[1], name, fontsize=6, rotation=90, va="top", color="tab:red")


def draw_consensus(plt, v: Verdict, run: Run, sc: FleetScenario) -> Any:
    fig_data = v.figure
    grid, err, eps = fig_data["grid"], fig_data["err"], fig_data["eps"]
    fig, ax = plt.subplots(figsize=(9, 3.6), dpi=110)
    ax.semilogy(grid, np.maximum(err, 1e-16), lw=0.8, label="against the whole live mean")
    for i, (g, pe) in enumerate(fig_data["side_curves"]):   # hosts cut apart: each agent against its own side's mean
        ax.semilogy(g, np.maximum(pe, 1e-16), lw=1.0, color="tab:green",
                    label="against its own side's mean (hosts cut apart)" if i == 0 else None)
    ax.axhline(eps, color="k", ls="--", lw=0.8, label=f"ε = {eps:g}")
    ax.set_xlabel("time since fleet up [s]")
    ax.set_ylabel("max |f_i − mean f_nat| / mean")
    ax.set_title("consensus on the live set")
    _shade(ax, run)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return fig


def draw_desync(plt, v: Verdict, run: Run, sc: FleetScenario) -> Any:
    s, rows = run.samples, v.details["phases"]
    fig, ax = plt.subplots(figsize=(9, 3.6), dpi=110)
    if s.size:
        ax.plot(s[:, 0], s[:, 1], lw=0.7)
    for a, _b, mode, _ in v.figure["phases"]:
        ax.axvline(a, color="k", lw=0.6, ls=":")
        ax.text(a, ax.get_ylim()[0], f" {mode}", fontsize=8, va="bottom")
    ax.set_xlabel("time since fleet up [s]")
    ax.set_ylabel("P_agg from telemetry [kW]")
    ax.set_title("aggregate power: " + ", ".join(f"{r['phase']} ±{r['fluct_pct']:.1f} %" +
                                                 (f" (floor {r['floor_pct']:.1f} %)" if "floor_pct" in r else "")
                                                 for r in rows))
    _shade(ax, run)
    ax.grid(alpha=0.3)
    return fig


def draw_comfort(plt, v: Verdict, run: Run, sc: FleetScenario) -> Any:
    fig, ax = plt.subplots(figsize=(6, 3.4), dpi=110)
    ax.hist(v.figure["dm_per_h"], bins=30)
    ax.axvline(v.figure["limit"], color="k", ls="--", lw=0.8, label="limit (mean and every agent)")
    ax.set_xlabel("degree-minutes outside deadband per agent-hour")
    ax.set_ylabel("agents")
    ax.legend(fontsize=8)
    return fig


def draw_regulation(plt, v: Verdict, run: Run, sc: FleetScenario) -> Any:
    ser, d = v.figure["series"], v.details
    fig, ax = plt.subplots(figsize=(8, 3.2), dpi=110)
    ax.plot(ser["t"] / 60, ser["r"], color="k", lw=1.0, label="signal r (signed frames)")
    ax.plot(ser["t"] / 60, ser["resp"], lw=0.8, label="metered response (P − base)/cap")
    ax.set_xlabel("fleet minutes into the regulate phase")
    ax.set_ylabel("normalised")
    ax.set_title(f"regulation: composite {d['composite']:.3f} (accuracy {d['accuracy']:.2f}, delay {d['delay']:.2f}, "
                 f"precision {d['precision']:.2f})", fontsize=9)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return fig


def draw_byzantine(plt, v: Verdict, run: Run, sc: FleetScenario) -> Any:
    honest, hostile, rs = v.figure["honest"], v.figure["hostile"], v.figure["regulation"]
    fig, axes = plt.subplots(2 if rs is not None else 1, 1, figsize=(9, 6 if rs is not None else 3.5), squeeze=False,
                             dpi=90)
    ax = axes[0][0]
    for a in honest[:200]:
        arr = run.tm[a]
        ax.plot(arr["t_run"], arr["f"] * 1e3, color="tab:gray", lw=0.3, alpha=0.25)
        ax.plot(arr["t_run"], arr.get("fl", arr["f"]) * 1e3, color="tab:blue", lw=0.4, alpha=0.4)
    for a in list(hostile)[:50]:
        arr = run.tm.get(a)
        if arr is not None and arr["t_run"].size:
            ax.plot(arr["t_run"], arr["f"] * 1e3, color="tab:red", lw=0.6, alpha=0.6)
    ax.set_ylabel("f, mHz")
    ax.set_title("honest agents' law frequency (blue; raw gossip estimate grey) and hostile agents (red)")
    _shade(ax, run)
    if rs is not None:
        ax2 = axes[1][0]
        ax2.plot(rs["t"], (rs["p"] - rs["base"]) / rs["cap"], label="(P_agg − base) / cap")
        ax2.plot(rs["t"], rs["r"], label="r", lw=0.8)
        lim = v.figure["excursion_limit"]
        for y in (-lim, lim):
            ax2.axhline(y, color="tab:red", ls="--", lw=0.8)
        ax2.set_xlabel("fleet s into regulation")
        ax2.legend(loc="upper right", fontsize=8)
    return fig


# each plotted checker: how it is drawn and the file it is drawn into
PLOTS: dict[str, tuple[Callable[..., Any], str]] = {
    "consensus": (draw_consensus, "check_consensus.png"),
    "desync": (draw_desync, "check_desync.png"),
    "comfort": (draw_comfort, "check_comfort.png"),
    "regulation": (draw_regulation, "check_regulation.png"),
    "byzantine": (draw_byzantine, "byzantine.png"),
}


def plotted(verdicts: list[Verdict]) -> list[Verdict]:
    """The verdicts that get a plot."""
    return [v for v in verdicts if v.figure and v.name in PLOTS]


def draw_plots(verdicts: list[Verdict], run: Run, sc: FleetScenario, out: Path,
               on_plot: Callable[[Verdict], Any] | None = None) -> None:
    """Draw each verdict's plot into ``out`` and name it in ``Verdict.plot``; ``on_plot`` is called
    after each."""
    if not plotted(verdicts):
        return
    plt = _plt()
    for v in plotted(verdicts):
        draw, name = PLOTS[v.name]
        fig = draw(plt, v, run, sc)
        fig.tight_layout()
        fig.savefig(Path(out) / name)
        plt.close(fig)
        v.plot = name
        if on_plot is not None:
            on_plot(v)
