"""``tclfleet simulate`` and ``tclfleet reproduce``."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from tclfleet.errors import UsageError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "simulate", help="run a population simulation from a scenario TOML file",
        description="Simulate N TCLs under the thermostat, the Boolean phase-oscillator (Kuramoto) or the "
                    "distributed-averaging law, from a scenario file (see tclfleet/scenarios/ for examples). "
                    "Writes a run folder with metrics.json, power.csv, frequency.csv, tcl_sample.csv and PNG plots.")
    p.add_argument("scenario", help="scenario TOML file")
    p.add_argument("-o", "--out", help="run folder to write (default: runs/<scenario name>)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing run folder")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_simulate, needs=("scipy", "tqdm", "matplotlib"))

    r = sub.add_parser(
        "reproduce", help="reproduce every numeric result of the paper and print the table",
        description="Run the shipped paper scenarios (Case 1, Case 2, Kuramoto vs DA, random vs desynchronised, "
                    "load following, competitive benchmark, hardware sequence), print paper vs tclfleet, and "
                    "write a Markdown report with plots.")
    r.add_argument("-o", "--out", default="runs/reproduce", help="report folder (default: runs/reproduce)")
    r.add_argument("--only", action="append", metavar="NAME", help="run only these experiments (repeatable)")
    r.add_argument("--quick", action="store_true", help="shorter runs (for smoke tests)")
    r.add_argument("--no-progress", action="store_true", help="no progress bar")
    r.set_defaults(func=_reproduce, needs=("scipy", "tqdm", "matplotlib", "torch"))


def _simulate(args: argparse.Namespace) -> int:
    from .output import write_run
    from .population import simulate
    from .scenario import ScenarioError, load_scenario

    try:
        sc = load_scenario(args.scenario)
    except ScenarioError as e:
        raise UsageError(str(e)) from None
    out = Path(args.out or Path("runs") / sc.name)
    if out.exists() and not args.overwrite:
        raise UsageError(f"run folder {out} exists (use --overwrite or -o)")
    try:
        res = simulate(sc, progress=not args.no_progress)
    except ScenarioError as e:
        raise UsageError(str(e)) from None
    write_run(res, out, overwrite=args.overwrite)
    print(json.dumps({k: v for k, v in res.metrics.items() if k != "comfort"}, indent=1))
    print(f"run folder: {out}")
    return 0


def _reproduce(args: argparse.Namespace) -> int:
    from tclfleet.reproduce import EXPERIMENTS, run_reproduction

    if args.only:
        bad = [x for x in args.only if x not in EXPERIMENTS]
        if bad:
            raise UsageError(f"unknown experiment(s) {bad}; choose from {list(EXPERIMENTS)}")
    run_reproduction(Path(args.out), only=args.only, quick=args.quick, progress=not args.no_progress)
    return 0
