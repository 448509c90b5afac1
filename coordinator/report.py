"""The report of a run in the store (:mod:`coordinator.store`), whoever recorded it: the networked
coordinator, offline load following, or the fleet harness (a run folder's ``history.sqlite``).

:func:`render_report` writes into a folder ``report.md`` (run metrics and what was recorded,
membership events), ``metrics.json`` and PNG plots (P_agg with P_ref and the load-following
windows, α, P_norm per window, temperature and frequency of the first agents). The fleet
harness's own report (:mod:`tclfleet.fleet.report`) puts :func:`summary_lines` under its verdicts.

Plots need the ``[plots]`` extra: matplotlib is imported only when a plot is drawn.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from .store import TelemetryStore
from .store_records import json_default

PLOTTED_AGENTS = 12
LISTED_EVENTS = 200


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.1f}" if abs(v) > 1e8 else f"{v:.6g}"    # unix times to 0.1 s
    return "" if v is None else str(v)


def summary_lines(st: TelemetryStore, run: dict[str, Any]) -> list[str]:
    """A Markdown table of the run's metrics (nested ones flattened) and of what it recorded."""
    rid = run["id"]
    n = st.counts(rid)
    drops = st.drop_counts(rid)
    lines = ["| metric | value |", "|---|---|"]
    for k, v in (run["metrics"] or {}).items():
        items = v.items() if isinstance(v, dict) else [(None, v)]
        lines += [f"| {k if k2 is None else f'{k}.{k2}'} | {_fmt(v2)} |" for k2, v2 in items]
    lines += [f"| samples (P_agg) | {n['p_agg']} |", f"| telemetry rows | {n['telemetry']} |",
              f"| commands | {n['commands']} |", f"| membership events | {n['membership']} |",
              f"| other events | {n['events'] - n['membership']} |",
              f"| dropped or shed | {sum(drops.values())} {drops if drops else ''} |"]
    return lines


def _figure(rows: int, height: float):
    """``(fig, axes)``: ``rows`` plots sharing the time axis (matplotlib imported here, Agg backend)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(rows, 1, figsize=(10, height), sharex=True, squeeze=False)
    return fig, ax[:, 0]


def _save(fig, path: Path) -> bool:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def _time_axis(t, label: str) -> tuple[Any, str]:
    """Seconds, or hours for a run longer than two hours."""
    span = float(t.max() - t.min()) if t.size else 0.0
    return (t / 3600, f"{label}, h") if span > 7200 else (t, f"{label}, s")


def _steps(ax, wins: list[dict], key: str, scale: float, **kw) -> None:
    """A per-window value as a step line over the windows' spans (windows lacking it: none)."""
    import numpy as np

    if not all(key in w for w in wins):
        return
    edges = np.array([[w["t0"], w["t1"]] for w in wins]).ravel() / scale
    ax.plot(edges, np.repeat([w[key] for w in wins], 2), **kw)


def plot_p_agg(pa: dict[str, Any], wins: list[dict], started: float, path: Path) -> bool:
    """P_agg (with P_ref and the windows' RMS and mean) and α over time; False if nothing to plot."""
    import numpy as np

    if not pa["p_kW"].size:
        return False
    fleet_clock = bool(np.all(np.isfinite(pa["t"])))
    x, xlabel = _time_axis(pa["t"] if fleet_clock else pa["ts"] - started,
                           "fleet time" if fleet_clock else "time since the run started")
    scale = 3600 if xlabel.endswith("h") else 1
    has_alpha = bool(np.any(np.isfinite(pa["alpha"])))
    fig, ax = _figure(2 if has_alpha else 1, 6 if has_alpha else 3.5)
    ax[0].plot(x, pa["p_kW"], lw=0.4, color="0.6", label="P_agg")
    if np.any(np.isfinite(pa["p_ref_kW"])):
        ax[0].plot(x, pa["p_ref_kW"], lw=0.8, color="C1", label="P_ref")
    if wins and fleet_clock:
        _steps(ax[0], wins, "p_rms_kW", scale, color="C0", lw=1.6, label="P_agg RMS per window")
        _steps(ax[0], wins, "p_mean_kW", scale, color="C2", lw=1.0, ls="--", label="P_agg mean per window")
    ax[0].set_ylabel("kW")
    ax[0].legend(fontsize=7)
    if has_alpha:
        ax[1].plot(x, pa["alpha"], color="C4")
        ax[1].set_ylabel("α, rad")
    ax[-1].set_xlabel(xlabel)
    for a in ax:
        a.grid(True, alpha=0.3)
    return _save(fig, path)


def plot_p_norm(wins: list[dict], path: Path) -> bool:
    """Requested and measured P_norm per load-following window; False without windows."""
    if not wins:
        return False
    fig, (ax,) = _figure(1, 3)
    _steps(ax, wins, "p_norm_target", 3600, label="target")
    _steps(ax, wins, "p_norm_measured", 3600, label="measured")
    ax.set(ylabel="P_norm, %", xlabel="time, h")
    ax.legend()
    ax.grid(True, alpha=0.3)
    return _save(fig, path)


def plot_telemetry(tm: list[dict], path: Path) -> bool:
    """Temperature and frequency against fleet time, one line per agent; False without telemetry."""
    if not tm:
        return False
    fig, ax = _figure(2, 5)
    by_agent: dict[str, list[dict]] = {}
    for x in tm:
        by_agent.setdefault(x["agent"], []).append(x)
    for a, xs in sorted(by_agent.items()):
        ax[0].plot([x["t"] for x in xs], [x["T"] for x in xs], lw=0.8, label=a)
        ax[1].plot([x["t"] for x in xs], [x["f"] for x in xs], lw=0.8)
    ax[0].set_ylabel("T, °C")
    ax[1].set_ylabel("f, Hz")
    ax[1].set_xlabel("fleet time, s")
    ax[0].legend(fontsize=6, ncol=4)
    return _save(fig, path)


def render_report(store_path: str | Path, run: int | str | None, folder: str | Path) -> Path:
    """Write the report of one run (by id or name; ``None``: the latest run) into the existing
    ``folder`` (``tclfleet report`` builds it atomically, :func:`tclbase.runfolder.atomic_dir`);
    returns the path of ``report.md``."""
    folder = Path(folder)
    with TelemetryStore(store_path, readonly=True) as st:
        r = st.run(run)
        rid = r["id"]
        summary = summary_lines(st, r)
        pa = st.p_agg(rid)
        wins = st.windows(rid)
        tm = st.telemetry(rid, agents=st.agents(rid)[:PLOTTED_AGENTS])
        mem = st.membership(rid)
        counts, drops = st.counts(rid), st.drop_counts(rid)
    lines = [f"# Run {rid}: {r['name']} ({r['kind']})", "", *summary, ""]
    for name, title, drawn in (("p_agg.png", "P_agg", plot_p_agg(pa, wins, r["started"], folder / "p_agg.png")),
                               ("p_norm.png", "P_norm", plot_p_norm(wins, folder / "p_norm.png")),
                               ("telemetry.png", "telemetry", plot_telemetry(tm, folder / "telemetry.png"))):
        if drawn:
            lines.append(f"![{title}]({name})")
    if mem:
        lines += ["", "| ts | agent | event | detail |", "|---|---|---|---|"]
        lines += [f"| {_fmt(m['ts'])} | {m['agent']} | {m['event']} | {m['detail']} |" for m in mem[:LISTED_EVENTS]]
    (folder / "metrics.json").write_text(json.dumps(
        {"run": r, "drops": drops, "samples": counts["p_agg"], "telemetry_rows": counts["telemetry"],
         "commands": counts["commands"], "events": counts["events"]}, indent=2, sort_keys=True,
        default=json_default) + "\n")
    path = folder / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path
