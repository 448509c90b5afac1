"""``tclfleet fleet run``, ``tclfleet fleet report`` and ``tclfleet fleet clean``."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import msgspec

from tclbase.cliutil import actions, command, emit, json_arg, new_run_folder, run_folder_args, usage_on
from tclbase.errors import UsageError
from tclbase.schema.law import REGULATION_SETTINGS

#: the agents' [law] settings of a fleet that regulates, where its scenario leaves them unset:
#: fleet_regulation.toml's (arc edges centred: each agent computes its level from its own estimate of
#: the fleet totals, and centred arcs keep those small differences from accumulating). The
#: coordinator lays out balanced slots itself when it regulates (coordinator/service.py).
#: (The lock-out needs no entry: "auto" is the law's default, each agent resolves it from its own cycle.)
REGULATION_LAW = {**REGULATION_SETTINGS, "arc_edges": "centred"}


def regulation_law_defaults(sc) -> str | None:
    """Fill :data:`REGULATION_LAW` into the [law] of a scenario with a ``regulate`` phase where it
    leaves them unset (``sc.law_given`` names the keys the file gives); the line saying which, or None.
    A fleet that never regulates keeps the plain law's defaults."""
    if not sc.totals:
        return None
    used = {k: v for k, v in REGULATION_LAW.items() if k not in sc.law_given}
    if not used:
        return None
    sc.law = msgspec.structs.replace(sc.law, **used)
    return (f"regulation: {sc.name} leaves these to the regulation defaults: "
            + ", ".join(f"law.{k} = {v!r}" for k, v in used.items()))


def register(sub: argparse._SubParsersAction) -> None:
    fs = actions(sub, "fleet", "spawn a fleet of real agents, inject faults, check and report",
                 "Fleet harness (Jepsen-style): a workload (agents + coordinator + router as real processes over "
                 "Zenoh), a nemesis (faults on a schedule), a recorded history (SQLite) and checkers. "
                 "See tclfleet/scenarios/fleet_*.toml.", dest="fleet_command")
    r = command(fs, "run", _run, "run a fleet scenario; exit code 0 iff every checker passed",
                needs=("tqdm", "matplotlib"))
    r.add_argument("scenario", help="fleet scenario TOML file")
    run_folder_args(r)
    r.add_argument("--dashboard", action="store_true",
                   help="serve the run's live dashboard (the URL with its access token is printed; "
                        "replay it later with `tclfleet dashboard RUN_FOLDER`)")
    from tclfleet.dashboard.cli import dashboard_args

    dashboard_args(r, flag="dashboard-")
    r.add_argument("--linger", type=float, default=0.0, metavar="S",
                   help="with --dashboard: keep it up S seconds after the report (the verdicts shown)")
    r.add_argument("--metrics-port", type=int, metavar="PORT",
                   help="expose the run's OpenMetrics (Prometheus) on 127.0.0.1:PORT (0: a free port)")
    rp = command(fs, "report", _report, "re-run the checkers on a recorded run and rewrite its report",
                 needs=("matplotlib",))
    rp.add_argument("run", help="run folder")
    json_arg(rp)
    cl = command(fs, "clean", _clean, "remove the emulated hosts a killed run left behind")
    cl.add_argument("--dry-run", action="store_true", help="only list them")
    json_arg(cl)


def _run(args: argparse.Namespace) -> int:
    """Run a fleet scenario TOML and write the run folder (history.sqlite, report.md, PNG plots,
    logs/). Exit code: 0 all checkers passed, 1 a checker failed, 2 misuse."""
    from tclfleet.sim.scenario import ScenarioError

    from .run import run_fleet
    from .scenario import load_fleet_scenario

    with usage_on(ScenarioError):
        sc = load_fleet_scenario(args.scenario)
    out = new_run_folder(args.out, sc.name, args.overwrite)
    line = regulation_law_defaults(sc)
    if line:
        print(line, file=sys.stderr)
    import signal

    stopping = []

    def on_signal(*_):
        # SIGTERM ends the run like Ctrl-C: every started process is stopped. Only the first one
        # interrupts; a second (Ctrl-C twice, `timeout` forwarding a TERM) must not break off the
        # clean-up half way and leave the router running.
        if stopping:
            return
        stopping.append(True)
        raise KeyboardInterrupt
    signal.signal(signal.SIGTERM, on_signal)
    # a shell starts background jobs with SIGINT ignored, and Python keeps that: `kill -INT` must stop a run too
    signal.signal(signal.SIGINT, on_signal)
    dashboard = None
    if args.dashboard:
        import math

        from tclfleet.dashboard.cli import check_host

        check_host(args.dashboard_host)
        if not (math.isfinite(args.linger) and args.linger >= 0):
            raise UsageError("--linger must be a number of seconds ≥ 0")

        def on_url(url: str, folder: Path) -> None:
            print(f"dashboard: {url}", flush=True)
        dashboard = {"host": args.dashboard_host, "port": args.dashboard_port, "linger_s": args.linger,
                     "on_url": on_url}
    if args.metrics_port is not None and not 0 <= args.metrics_port <= 65535:
        raise UsageError("--metrics-port must lie in 0…65535")
    ok, out = run_fleet(sc, out, progress=not args.no_progress, overwrite=args.overwrite, dashboard=dashboard,
                        metrics_port=args.metrics_port)
    if args.dashboard:
        print(f"replay the run: tclfleet dashboard {out}")
    emit(args, _verdicts_doc(out), f"{(out / 'report.md').read_text()}\nreport: {out / 'report.md'}")
    return 0 if ok else 1


def _verdicts_doc(folder: Path) -> dict:
    """The ``--json`` result of a judged run folder: its verdicts.json with where the report is."""
    doc = json.loads((folder / "verdicts.json").read_text())
    return {"run_folder": str(folder), "report": str(folder / "report.md"), **doc}


def _report(args: argparse.Namespace) -> int:
    """Re-judge a finished run folder from its history.sqlite."""
    from coordinator.store import TelemetryStore
    from coordinator.store_schema import StoreError
    from tclfleet.sim.scenario import ScenarioError

    from .checkers import run_checkers
    from .history import HISTORY_FILE
    from .report import write_report
    from .scenario import parse_fleet_scenario

    folder = Path(args.run)
    db = folder / HISTORY_FILE
    if not db.is_file():
        raise UsageError(f"{folder} is not a fleet run folder (no {HISTORY_FILE})")
    try:
        with TelemetryStore(db, readonly=True) as st:
            sc = parse_fleet_scenario(st.run()["meta"]["scenario"])
    except (StoreError, KeyError, TypeError, ScenarioError) as e:
        raise UsageError(f"{db}: unreadable history ({e})") from None
    info = json.loads((folder / "run.json").read_text()) if (folder / "run.json").exists() else {}
    verdicts = run_checkers(db, sc)
    write_report(folder, sc, verdicts, info)
    ok = all(v.passed for v in verdicts)
    emit(args, _verdicts_doc(folder), (folder / "report.md").read_text())
    return 0 if ok else 1


def _clean(args: argparse.Namespace) -> int:
    """Find the network namespaces of emulated hosts (``tf-<tag>-*``, tclfleet.fleet.netns) that a
    killed or crashed ``fleet run`` left behind, kill the processes still in them and delete them,
    with the unix-socket folders of their routers. Prints what it removed (with --dry-run, what it
    would). Needs root."""
    import glob
    import shutil
    import tempfile

    from .netns import clean, leftovers

    names = leftovers() if args.dry_run else clean()
    tags = sorted({n.split("-")[1] for n in names if n.count("-") >= 2})
    folders = [d for t in tags for d in glob.glob(str(Path(tempfile.gettempdir()) / f"tf-{t}-*"))]
    if not args.dry_run:
        for d in folders:
            shutil.rmtree(d, ignore_errors=True)
    verb = "would remove" if args.dry_run else "removed"
    emit(args, {"dry_run": args.dry_run, "namespaces": names, "folders": folders},
         "\n".join([f"{verb} {len(names)} namespaces" + (f": {', '.join(names)}" if names else ""),
                    *(f"{verb} {d}" for d in folders)]))
    return 0
