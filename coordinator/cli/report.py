"""``tclfleet report``: render one run of a store (:mod:`coordinator.report`), a coordinator's or
offline tool's store file or a fleet run folder (its ``history.sqlite``): same schema, one renderer."""

from __future__ import annotations

import argparse
from pathlib import Path

from tclbase.cliutil import emit, json_arg
from tclbase.errors import UsageError

DEFAULT_STORE = "runs/tclfleet.db"
DESCRIPTION = ("Read one run from a SQLite telemetry store — the coordinator's or loadfollow's --store file, or a "
               "fleet run folder (its history.sqlite) — and write a folder with report.md (metrics table, what "
               "was recorded, membership events), metrics.json and PNG plots.")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("report", description=DESCRIPTION,
                       help="render plots and a metrics table of a run from the telemetry store or a fleet run folder")
    p.add_argument("run", nargs="?", help="run id or name in --store, or a fleet run folder, or a store file "
                                          "(its latest run); default: list the runs of --store")
    p.add_argument("--store", default=DEFAULT_STORE,
                   help=f"store file or fleet run folder (default {DEFAULT_STORE})")
    p.add_argument("-o", "--out", help="report folder (default runs/report-<run id>, for a run folder "
                                       "runs/report-<folder name>)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing report folder")
    json_arg(p)
    p.set_defaults(func=_report, needs=("matplotlib",))


def resolve(run: str | None, store: str) -> tuple[Path, int | str | None, str | None]:
    """``(store file, run id / name / None for the latest, default report name)`` of the arguments."""
    from coordinator.store import RUN_FOLDER_STORE

    def file_of(p: Path) -> Path:
        return p / RUN_FOLDER_STORE if p.is_dir() else p

    if run is not None and Path(run).exists():       # a run folder or a store file: its latest run
        p = Path(run)
        return file_of(p), None, p.resolve().name if p.is_dir() else None
    if run is not None:
        return file_of(Path(store)), int(run) if run.isdigit() else run, None
    return file_of(Path(store)), None, None


def _report(args: argparse.Namespace) -> int:
    from coordinator.report import render_report
    from coordinator.store import TelemetryStore
    from coordinator.store_schema import StoreError
    from tclbase.runfolder import atomic_dir, check_run_folder

    path, run, name = resolve(args.run, args.store)
    try:
        with TelemetryStore(path, readonly=True) as st:
            if args.run is None:
                runs = [{k: r[k] for k in ("id", "name", "kind", "started")} for r in st.runs()]
                emit(args, {"store": str(path), "runs": runs},
                     "\n".join(f"{r['id']:4d}  {r['name']:30s} {r['kind']:12s} started {r['started']:.0f}"
                               for r in runs) or None)
                return 0
            rid = st.run(run)["id"]
        out = Path(args.out or Path("runs") / f"report-{name or rid}")
        check_run_folder(out, args.overwrite)   # exists, or not a folder of ours -> exit 2
        with atomic_dir(out, overwrite=args.overwrite) as tmp:
            render_report(path, rid, tmp)
    except StoreError as e:
        raise UsageError(str(e)) from None
    emit(args, {"store": str(path), "run": rid, "report": str(out / "report.md"), "folder": str(out)},
         f"report: {out / 'report.md'}")
    return 0
