"""``tclfleet simulate`` and ``tclfleet reproduce``."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from tclbase.cliutil import command, emit, json_arg, new_run_folder, run_folder_args, usage_on
from tclbase.errors import UsageError

from .threads_cli import threads_arg, use_threads


def register(sub: argparse._SubParsersAction) -> None:
    p = command(sub, "simulate", _simulate, "run a population simulation from a scenario TOML file",
                needs=lambda a: ("scipy", "tqdm") + (() if a.no_plots else ("matplotlib",)))
    p.add_argument("scenario", help="scenario TOML file")
    run_folder_args(p, "runs/<scenario name>")
    p.add_argument("--no-plots", action="store_true", help="write the data only (metrics and CSV files, no PNG)")
    threads_arg(p)

    r = command(sub, "reproduce", _reproduce, "reproduce every numeric result of the paper and print the table",
                needs=("scipy", "tqdm", "matplotlib", "torch"))
    r.add_argument("-o", "--out", default="runs/reproduce", help="report folder (default: runs/reproduce)")
    r.add_argument("--only", action="append", metavar="NAME", help="run only these experiments (repeatable)")
    r.add_argument("--quick", action="store_true", help="shorter runs (for smoke tests)")
    r.add_argument("--no-progress", action="store_true", help="no progress bar")
    json_arg(r)


def _simulate(args: argparse.Namespace) -> int:
    """Simulate N TCLs under the thermostat, the Boolean phase-oscillator (Kuramoto) or the
    distributed-averaging law, from a scenario file (see tclfleet/scenarios/ for examples). Writes a
    run folder with metrics.json, power.csv, frequency.csv, tcl_sample.csv and PNG plots (not with
    --no-plots)."""
    from .output import PlotWorker, write_run
    from .population import simulate
    from .scenario import ScenarioError, load_scenario

    use_threads(args)
    with usage_on(ScenarioError):
        sc = load_scenario(args.scenario)
    out = new_run_folder(args.out, sc.name, args.overwrite)
    # forked before the simulation: it imports matplotlib meanwhile (see PlotWorker)
    plotter = None if args.no_plots else PlotWorker()
    try:
        with usage_on(ScenarioError):
            res = simulate(sc, progress=not args.no_progress)
        write_run(res, out, overwrite=args.overwrite, plots=not args.no_plots, plotter=plotter)
    finally:
        if plotter is not None:
            plotter.close()
    metrics = {k: v for k, v in res.metrics.items() if k != "comfort"}
    emit(args, {"run_folder": str(out), "metrics": metrics}, f"{json.dumps(metrics, indent=1)}\nrun folder: {out}")
    return 0


def _reproduce(args: argparse.Namespace) -> int:
    """Run the shipped paper scenarios (Case 1, Case 2, Kuramoto vs DA, random vs desynchronised, load
    following, competitive benchmark, hardware sequence), print paper vs tclfleet, and write a
    Markdown report with plots."""
    from tclfleet.reproduce import EXPERIMENTS, run_reproduction

    if args.only:
        bad = [x for x in args.only if x not in EXPERIMENTS]
        if bad:
            raise UsageError(f"unknown experiment(s) {bad}; choose from {list(EXPERIMENTS)}")
    from tclbase.runfolder import check_run_folder

    check_run_folder(args.out, overwrite=True)   # replaced, but only if a run folder of ours: checked before the runs
    results = run_reproduction(Path(args.out), only=args.only, quick=args.quick, progress=not args.no_progress)
    emit(args, {"report": str(Path(args.out) / "report.md"),
                "rows": [row.__dict__ for name in results for row in results[name].rows]})
    return 0
