"""``tclfleet regulate``: one regulation hour on the simulator, scored by PJM Manual 12."""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

from tclbase.cliutil import emit, json_arg
from tclbase.errors import UsageError

from .threads_cli import threads_arg, use_threads


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "regulate", help="follow a grid regulation signal (PJM RegD) in mean power and score it",
        description="Run a scenario's fleet until it is desynchronised, then follow a regulation signal r(t) in "
                    "[-1, 1] around its baseline sum(P d) with the scenario's [regulation] capacity, and score the "
                    "response by PJM Manual 12 (accuracy, delay, precision, composite; >= 0.75 passes). Methods: "
                    "tclfleet (duty channel of eq. 11 within comfort and lock-out), alpha (the paper's alpha load "
                    "following), setpoint (set-point offset broadcast to plain thermostats). Writes metrics.json, "
                    "response.csv, scores.md and PNG plots to the run folder. Regulation settings the scenario leaves "
                    "unset take the regulation defaults (balanced slots, arc_anchor start, cycle_factor 1.25, "
                    "lock-out auto; a scenario without a [regulation] table gets them all) and one line on "
                    "stderr says which.",
        epilog="examples:\n  tclfleet regulate tclfleet/scenarios/regulation_case1.toml --signal pjm:2017-08-01:17\n"
               "  tclfleet regulate tclfleet/scenarios/regulation_afternoon.toml --signal pjm:2017-08-01:16-24 "
               "--method tclfleet\n(a [weather] table drives the fleet from a weather file; every hour is scored "
               "against the true counterfactual: the same fleet, weather and seed run without regulation)",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scenario", help="scenario TOML file (its [regulation] table sets capacity, start, hold...)")
    p.add_argument("--signal", default="pjm",
                   help="pjm (2017-08-01 17:00), pjm:YYYY-MM-DD:HH (a shipped hour, 16..23), a span of hours "
                        "pjm:YYYY-MM-DD:HH-HH (end excluded: pjm:2017-08-01:16-24 is the whole afternoon, played "
                        "continuously and scored hour by hour), or a CSV 't_s, r'")
    p.add_argument("--method", action="append", choices=["tclfleet", "alpha", "setpoint", "all"],
                   help="method(s) to run (repeatable; default: all three, side by side)")
    p.add_argument("-o", "--out", help="run folder (default: runs/<scenario name>-regulate)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing run folder")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    threads_arg(p)
    json_arg(p)
    p.set_defaults(func=_run, needs=("scipy", "tqdm", "matplotlib"))


def _run(args: argparse.Namespace) -> int:
    from tclbase.runfolder import atomic_dir, check_run_folder

    from .regulate import METHODS, SignalError, load_raw, parse_signal, regulate, regulation_defaults
    from .scenario import ScenarioError

    use_threads(args)
    try:
        raw = load_raw(args.scenario)
        sig = parse_signal(args.signal)
    except (ScenarioError, SignalError) as e:
        raise UsageError(str(e)) from None
    methods = list(METHODS) if not args.method or "all" in args.method else list(dict.fromkeys(args.method))
    name = raw.get("name", Path(args.scenario).stem)
    out = Path(args.out or Path("runs") / f"{name}-regulate")
    check_run_folder(out, args.overwrite)   # before the runs: exists, or not a run folder of ours -> exit 2
    raw, _, line = regulation_defaults(raw)   # what the scenario leaves unset: said once, on stderr
    if line:
        print(line, file=sys.stderr)
    results = {}
    for m in methods:
        try:
            results[m] = regulate(raw, sig, m, progress=not args.no_progress)
        except ScenarioError as e:
            raise UsageError(str(e)) from None
    with atomic_dir(out, overwrite=args.overwrite) as tmp:
        write_outputs(tmp, results)
    main = results.get("tclfleet") or next(iter(results.values()))
    emit(args, {"run_folder": str(out), "method": main.method, "composite": main.metrics["composite"],
                "methods": {m: r.metrics for m, r in results.items()}},
         f"{score_table(results)}\ncomposite ({main.method}): {main.metrics['composite']:.3f}   run folder: {out}")
    return 0


COLUMNS = [("composite", "{:.3f}"), ("composite_min", "{:.3f}"), ("accuracy", "{:.3f}"), ("delay", "{:.3f}"), ("precision", "{:.3f}"),
           ("rmse_pct", "{:.1f}"), ("comfort_violation_tcl_min", "{:.1f}"), ("comfort_worst_excursion_C", "{:.2f}"),
           ("switch_ratio", "{:.2f}"), ("lockouts", "{}")]


def score_table(results: dict) -> str:
    head = "| method | " + " | ".join(c for c, _ in COLUMNS) + " |"
    rows = [head, "|" + "---|" * (len(COLUMNS) + 1)]
    for m, r in results.items():
        cells = [fmt.format(r.metrics[c]) if r.metrics[c] is not None else "–" for c, fmt in COLUMNS]
        rows.append(f"| {m} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def write_outputs(folder: Path, results: dict) -> None:
    """metrics.json (the tclfleet method's composite and parts at top level, every method under
    ``methods``), response.csv, hours.csv (the main method's hours), scores.md, regulation.png,
    temperatures.png and afternoon.png (:mod:`.regulate_report`)."""
    from tclbase.runfolder import write_json

    main = results.get("tclfleet") or next(iter(results.values()))
    write_json(folder / "metrics.json", {**main.metrics, "methods": {m: r.metrics for m, r in results.items()}})
    with (folder / "response.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["t_s", "signal"] + [f"response_{m}" for m in results])
        for i in range(main.target.size):
            w.writerow([f"{main.t[i]:g}", f"{main.target[i]:.6f}"] + [f"{r.response[i]:.6f}" for r in results.values()])
    sig = main.signal.label
    from .regulate_report import hours_table, plot_afternoon, write_hours_csv

    per_hour = "".join(f"\n## {m}: hour by hour (scored against the {r.metrics['scored_against']})\n\n"
                       f"{hours_table(r)}\n" for m, r in results.items())
    (folder / "scores.md").write_text(f"# Regulation scores, {sig}, N = {main.metrics['n']}, capacity "
                                      f"{main.metrics['capacity_kW']:.1f} kW in the first hour\n\n"
                                      f"{score_table(results)}\n{per_hour}")
    write_hours_csv(main, folder / "hours.csv")
    plot_response(results, folder / "regulation.png")
    plot_temperatures(main, folder / "temperatures.png")
    plot_afternoon(main, folder / "afternoon.png", main.weather)


def plot_response(results: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    main = results.get("tclfleet") or next(iter(results.values()))
    n = main.target.size
    fig, axes = plt.subplots(len(results), 1, figsize=(11, 2.6 * len(results)), sharex=True, squeeze=False)
    for ax, (m, r) in zip(axes[:, 0], results.items()):
        ax.plot(main.t[:n] / 60, main.target, color="k", lw=1.2, label="signal r")
        ax.plot(r.t[:n] / 60, r.response[:n], lw=0.9, label=f"{m} response")
        ax.set_ylabel("normalised")
        ax.set_ylim(-1.6, 1.6)
        ax.set_title(f"{m}: composite {r.metrics['composite']:.3f} (accuracy {r.metrics['accuracy']:.2f}, "
                     f"delay {r.metrics['delay']:.2f}, precision {r.metrics['precision']:.2f})", fontsize=9)
        ax.legend(loc="upper right", fontsize=8)
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel(f"minutes into {main.signal.label}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_temperatures(r, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    p = r.sim.params
    fig, ax = plt.subplots(figsize=(11, 3.4))
    if r.T_sample.size:
        ax.plot(r.t_ticks / 60, r.T_sample, lw=0.7)
    lo, hi = float(p.Tmin.min()), float(p.Tmax.max())
    m = r.metrics["comfort_envelope_C"]
    for y, ls in ((lo, "--"), (hi, "--"), (lo - m, ":"), (hi + m, ":")):
        ax.axhline(y, color="k", ls=ls, lw=0.8)
    ax.set_xlabel("minutes into the signal")
    ax.set_ylabel("T (°C)")
    ax.set_title(f"{r.method}: sample TCL temperatures; deadband (--) and deadband + guard margin (:)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
