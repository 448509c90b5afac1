"""Writing a simulation's run folder: metrics.json, CSV time series and PNG plots."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tclbase.runfolder import atomic_dir, write_json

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


def plot_run(res: SimResult, folder: Path) -> None:
    """The run folder's PNGs: power, temperatures of the sampled TCLs, frequencies (DA)."""
    if res.sample_T.shape[1]:
        plot_sample(res, folder / "temperatures.png")
    plot_power(res, folder / "power.png")
    if res.scenario.law == "da":
        plot_frequency(res, folder / "frequency.png")


class PlotWorker:
    """Draws a run's PNGs in a child process forked before the simulation starts.

    matplotlib's import costs ~0.4 s of CPU, as much as simulating 1,000 TCLs for a day. The child
    imports it while the parent simulates (on another core), then renders what :meth:`render`
    sends it while the parent writes the CSV files. On one core nothing is lost but the fork."""

    def __init__(self) -> None:
        import multiprocessing

        ctx = multiprocessing.get_context("fork")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_plot_child, args=(child,), name="tclfleet-plots", daemon=True)
        self._proc.start()
        child.close()
        self._sent = False

    def render(self, res: SimResult, folder: Path) -> None:
        """Start drawing ``res`` into ``folder``; :meth:`wait` for it."""
        self._conn.send((res, str(folder)))
        self._sent = True

    def wait(self) -> None:
        """Block until the PNGs are written; a failure in the child is raised here."""
        try:
            err = self._conn.recv() if self._sent else None
        except EOFError:
            err = f"the plotting process died (exit code {self._proc.exitcode})"
        self.close()
        if err is not None:
            raise RuntimeError(f"plotting failed: {err}")

    def close(self) -> None:
        if self._proc.is_alive() and not self._sent:
            try:
                self._conn.send(None)
            except OSError:
                pass
        self._proc.join(10)
        if self._proc.is_alive():
            self._proc.kill()
        self._conn.close()


def _plot_child(conn) -> None:
    import matplotlib.backends.backend_agg  # noqa: F401  (the point: imported while the parent simulates)
    import matplotlib.figure  # noqa: F401

    msg = conn.recv()
    if msg is None:
        return
    res, folder = msg
    try:
        plot_run(res, Path(folder))
        conn.send(None)
    except Exception as e:   # reported to the parent, which fails the run
        conn.send(repr(e))


def write_run(res: SimResult, out: str | Path, overwrite: bool = False, plots: bool = True,
              plotter: PlotWorker | None = None) -> Path:
    """Write the run folder atomically; returns its path. ``plots=False``: data only (no PNG, and
    matplotlib is never imported). ``plotter``: draw the PNGs in that :class:`PlotWorker`, beside
    the CSV writing."""
    out = Path(out)
    with atomic_dir(out, overwrite=overwrite) as tmp:
        if plots and plotter is not None:
            plotter.render(res, tmp)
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
        (tmp / "scenario.toml").write_text(_toml_dump(res.scenario.source))
        if plots and plotter is not None:
            plotter.wait()
        elif plots:
            plot_run(res, tmp)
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
