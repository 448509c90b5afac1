"""``tclfleet fleet run`` and ``tclfleet fleet report``."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from tclfleet.errors import UsageError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("fleet", help="spawn a fleet of real agents, inject faults, check and report",
                       description="Fleet harness (Jepsen-style): a workload (agents + coordinator + router as real "
                                   "processes over Zenoh), a nemesis (faults on a schedule), a recorded history "
                                   "(SQLite) and checkers. See tclfleet/scenarios/fleet_*.toml.")
    fs = p.add_subparsers(dest="fleet_command", metavar="ACTION")
    fs.required = True
    r = fs.add_parser("run", help="run a fleet scenario; exit code 0 iff every checker passed",
                      description="Run a fleet scenario TOML and write the run folder (history.sqlite, report.md, "
                                  "PNG plots, logs/). Exit code: 0 all checkers passed, 1 a checker failed, 2 misuse.")
    r.add_argument("scenario", help="fleet scenario TOML file")
    r.add_argument("-o", "--out", help="run folder (default: runs/<name>)")
    r.add_argument("--overwrite", action="store_true")
    r.add_argument("--no-progress", action="store_true")
    r.set_defaults(func=_run, needs=("tqdm", "matplotlib"))
    rp = fs.add_parser("report", help="re-run the checkers on a recorded run and rewrite its report",
                       description="Re-judge a finished run folder from its history.sqlite.")
    rp.add_argument("run", help="run folder")
    rp.set_defaults(func=_report, needs=("matplotlib",))


def _run(args: argparse.Namespace) -> int:
    from tclfleet.sim.scenario import ScenarioError

    from .run import run_fleet
    from .scenario import load_fleet_scenario

    try:
        sc = load_fleet_scenario(args.scenario)
    except ScenarioError as e:
        raise UsageError(str(e)) from None
    out = Path(args.out or Path("runs") / sc.name)
    if out.exists() and not args.overwrite:
        raise UsageError(f"run folder {out} exists (use --overwrite or -o)")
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
    ok, out = run_fleet(sc, out, progress=not args.no_progress, overwrite=args.overwrite)
    print((out / "report.md").read_text())
    print(f"report: {out / 'report.md'}")
    return 0 if ok else 1


def _report(args: argparse.Namespace) -> int:
    from tclfleet.sim.scenario import ScenarioError

    from .checkers import run_checkers
    from .report import write_report
    from .scenario import parse_fleet_scenario

    folder = Path(args.run)
    db = folder / "history.sqlite"
    if not db.is_file():
        raise UsageError(f"{folder} is not a fleet run folder (no history.sqlite)")
    import sqlite3

    try:
        from .history import connect
        con = connect(db)
        raw = json.loads(con.execute("SELECT value FROM meta WHERE key='scenario'").fetchone()[0])
        con.close()
        sc = parse_fleet_scenario(raw)
    except (sqlite3.DatabaseError, TypeError, ScenarioError) as e:
        raise UsageError(f"{db}: unreadable history ({e})") from None
    info = json.loads((folder / "run.json").read_text()) if (folder / "run.json").exists() else {}
    verdicts = run_checkers(db, sc)
    write_report(folder, sc, verdicts, info)
    ok = all(v.passed for v in verdicts)
    print((folder / "report.md").read_text())
    return 0 if ok else 1
