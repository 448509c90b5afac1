"""Writing a simulation's run folder: metrics.json, CSV time series and PNG plots."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tclfleet.runfolder import atomic_dir, write_json

from .population import SimResult


def pyplot():
    """matplotlib's pyplot on the Agg backend (files only, no display)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def figure(nrows: int = 1, ncols: int = 1, size: tuple[float, float] = (9, 3.6), **kw):
    """A new figure of the reports' resolution and its axes (like ``plt.subplots``).

    A bare :class:`matplotlib.figure.Figure`, not a pyplot one: files only, so pyplot's import and
    its figure manager are not needed (the figure is freed when dropped)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, dpi=110)
    return fig, fig.subplots(nrows, ncols, **kw)


def save(fig, path: Path, grid=()) -> None:
    """Grid the axes ``grid``, lay ``fig`` out, write it to ``path`` and free it."""
    for a in grid:
        a.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    if getattr(fig, "number", None) is not None:   # a pyplot figure (pyplot keeps it until closed)
        pyplot().close(fig)


def envelope(x: np.ndarray, y: np.ndarray, bins: int = 2000) -> tuple[np.ndarray, np.ndarray]:
    """The series a line plot of ``(x, y)`` draws, with at most ``2 bins`` points: per bin of
    consecutive samples its minimum and maximum, in time order.

    A figure is ~1,000 pixels wide: a day of 1 s samples puts ~90 of them in every pixel column,
    where the line covers exactly their min–max range. Drawing that range instead of every sample
    gives the same picture, and the renderer no longer spends seconds on 86,400 vertices (path
    simplification does not help a signal that changes direction every few samples).
    """
    n = y.size
    if n <= 2 * bins:
        return x, y
    w = -(-n // bins)                      # samples per bin (ceil)
    m = n // w * w
    yb = y[:m].reshape(-1, w)
    i_lo, i_hi = yb.argmin(axis=1), yb.argmax(axis=1)
    rows = np.arange(yb.shape[0])
    first = np.minimum(i_lo, i_hi)          # keep each bin's extremes in the order they occur
    second = np.maximum(i_lo, i_hi)
    idx = np.column_stack([rows * w + first, rows * w + second]).ravel()
    idx = np.concatenate([idx, np.arange(m, n)])
    return x[idx], y[idx]


def plot_power(res: SimResult, path: Path, title: str | None = None) -> None:
    fig, ax = figure()
    t_h, p = envelope(res.t / 3600.0, res.p_agg)
    ax.plot(t_h, p, lw=0.6, color="tab:blue", label=r"$P_{agg}$")
    ax.axhline(res.metrics["p_target_kW"], color="k", ls="--", lw=0.8, label=r"$\Sigma P_i d_i$")
    ax.axvline(res.scenario.steady_after / 3600.0, color="tab:gray", ls=":", lw=0.8, label="steady window")
    ax.set_xlabel("time [h]")
    ax.set_ylabel("aggregate power [kW]")
    m = res.metrics
    ax.set_title(title or f"{res.scenario.name}: N={m['n']}, law={m['law']}, mean {m['p_mean_kW']:.2f} kW, "
                          f"±{m['fluctuation_pct']:.2f} %")
    ax.legend(loc="upper right", fontsize=8)
    save(fig, path, [ax])


def plot_sample(res: SimResult, path: Path) -> None:
    """Temperatures of the sampled TCLs and their phase portrait (T, dT/dt), eq. (1)."""
    fig, (a1, a2) = figure(1, 2, (11, 3.8))
    t_h = res.out_t / 3600.0
    for j in range(res.sample_T.shape[1]):
        a1.plot(t_h, res.sample_T[:, j], lw=0.6)
        dT = np.gradient(res.sample_T[:, j], res.out_t)
        a2.plot(res.sample_T[:, j], dT * 60, lw=0.5)
    p = res.params
    a1.axhline(p.Tmin.mean(), color="k", ls="--", lw=0.7)
    a1.axhline(p.Tmax.mean(), color="k", ls="--", lw=0.7)
    a1.set_xlabel("time [h]")
    a1.set_ylabel("temperature [°C]")
    a1.set_title(f"temperature of {res.sample_T.shape[1]} sampled TCLs")
    a2.set_xlabel("temperature [°C]")
    a2.set_ylabel("dT/dt [°C/min]")
    a2.set_title("phase portrait")
    save(fig, path, (a1, a2))


def plot_frequency(res: SimResult, path: Path) -> None:
    fig, (a1, a2) = figure(1, 2, (11, 3.6))
    t_h = res.out_t / 3600.0
    fs = res.f_stats
    a1.fill_between(t_h, fs[:, 2] * 1e3, fs[:, 3] * 1e3, alpha=0.3, label="min–max")
    a1.plot(t_h, fs[:, 0] * 1e3, color="k", lw=0.8, label="mean")
    for j in range(min(10, res.sample_f.shape[1])):
        a1.plot(t_h, res.sample_f[:, j] * 1e3, lw=0.5)
    a1.set_xlabel("time [h]")
    a1.set_ylabel("switching frequency [mHz]")
    a1.set_title("frequency consensus, eq. (10)")
    a1.legend(fontsize=8)
    a2.plot(t_h, fs[:, 4], color="tab:red", lw=0.8)
    a2.set_ylim(0, 1.05)
    a2.set_xlabel("time [h]")
    a2.set_ylabel("order parameter r")
    a2.set_title("phase synchrony (1 = in phase)")
    save(fig, path, (a1, a2))


def write_csv(path: Path, header: str, fmt: list[str], columns: list[np.ndarray]) -> None:
    """A CSV byte for byte as ``np.savetxt(path, np.column_stack(columns), delimiter=",",
    header=header, comments="", fmt=fmt)`` writes it, about twice as fast: one ``%`` format of a row of
    Python floats instead of numpy's per-row conversions (86,400 rows of power.csv: 0.07 s here)."""
    row = ",".join(fmt)
    cols = [np.asarray(c, dtype=float).tolist() for c in columns]
    with open(path, "w") as f:
        f.write(header + "\n")
        f.writelines(row % r + "\n" for r in zip(*cols))


def write_run(res: SimResult, out: str | Path, overwrite: bool = False, plots: bool = True) -> Path:
    """Write the run folder atomically; returns its path. ``plots=False``: data only (no PNG, and
    matplotlib is never imported)."""
    out = Path(out)
    with atomic_dir(out, overwrite=overwrite) as tmp:
        write_json(tmp / "metrics.json", res.metrics)
        write_csv(tmp / "power.csv", "t_s,p_agg_kW,alpha_rad", ["%.6g", "%.6f", "%.9g"], [res.t, res.p_agg, res.alpha])
        write_csv(tmp / "frequency.csv", "t_s,f_mean_Hz,f_std_Hz,f_min_Hz,f_max_Hz,order_parameter", ["%.10g"] * 6,
                  [res.out_t, *res.f_stats.T])
        if res.sample_T.shape[1]:
            k = res.out_t.size
            ids = np.repeat(res.sample_ids, k)
            write_csv(tmp / "tcl_sample.csv", "t_s,tcl,T_C,s,theta_rad,f_Hz", ["%.6g", "%d", "%.5f", "%d", "%.6f", "%.10g"],
                      [np.tile(res.out_t, res.sample_ids.size), ids, res.sample_T.T.ravel(), res.sample_s.T.ravel(),
                       res.sample_theta.T.ravel(), res.sample_f.T.ravel()])
            if plots:
                plot_sample(res, tmp / "temperatures.png")
        if plots:
            plot_power(res, tmp / "power.png")
            if res.scenario.law == "da":
                plot_frequency(res, tmp / "frequency.png")
        (tmp / "scenario.toml").write_text(_toml_dump(res.scenario.source))
    return out


def _toml_dump(d: dict) -> str:
    """Minimal TOML writer for scenario tables (numbers, strings, bools, lists, nested tables)."""

    def val(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (int, float)):
            return repr(v)
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, list):
            return "[" + ", ".join(val(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{" + ", ".join(f"{k} = {val(x)}" for k, x in v.items()) + "}"
        raise TypeError(type(v))

    lines = [f"{k} = {val(v)}" for k, v in d.items() if not isinstance(v, dict)]
    for k, v in d.items():
        if isinstance(v, dict):
            lines.append(f"\n[{k}]")
            lines += [f"{kk} = {val(vv)}" for kk, vv in v.items()]
    return "\n".join(lines) + "\n"
