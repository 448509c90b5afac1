"""Fleet bring-up only: how long N agents take to come up, and who spends the CPU meanwhile.

    .venv/bin/python benchmarks/bench_bringup.py [--plan 5000:shared,2000:processes] [--aggregate 0|1]
                                                 [--per-worker N] [--spawn-pace S] [--out FILE]

Each plan entry is a real fleet run of the shipped scale scenario (``fleet_scale_shared.toml`` or
``fleet_scale_processes.toml``, ``n`` and ``hosting`` replaced, as ``bench_fleet.py`` builds them)
stopped 3 s after every agent is live: no checkers, no convergence, only the spawn. Prints one JSON
row per entry: ``spawn_s`` (first process start to every liveliness token seen by the harness),
the CPU seconds each role (router, workers, fork server) had used when the fleet was live, the
harness's own CPU, each worker's time to declare its agents (from its "worker up" log line), and
the provenance of ``provenance.row_start`` (commit, date, load average).
``--aggregate`` overrides the scenario's ``[zenoh] aggregate``. Used to find what bring-up costs
(docs/benchmarks.md, "Fleet bring-up"); the published spawn times are ``bench_fleet.py``'s.
"""

from __future__ import annotations

import argparse
import json
import resource
import tempfile
import time
from pathlib import Path

from bench_fleet import scenario
from provenance import row_start

from tclfleet.fleet.run import FleetRun
from tclfleet.fleet.scenario import parse_fleet_scenario


def worker_declares(logs: Path) -> dict:
    """Each worker's time to declare its agents (its "worker up" log line): max and mean seconds,
    CPU seconds, and Zenoh subscribers per worker."""
    rows = []
    for f in sorted(logs.glob("w*.jsonl")):
        for line in f.read_text().splitlines():
            rec = json.loads(line)
            if "declare_s" in rec:
                rows.append(rec)
    if not rows:
        return {}

    def stat(k):
        v = [r[k] for r in rows]
        return {"max": round(max(v), 2), "mean": round(sum(v) / len(v), 2)}
    return {"workers": len(rows), "wall_s": stat("declare_s"), "cpu_s": stat("declare_cpu_s"),
            "zenoh_subscribers": stat("zenoh_subscribers")}


def bringup(n: int, hosting: str, aggregate: bool | None, per_worker: int | None = None,
            pace_s: float | None = None) -> dict:
    prov = row_start(quiet_s=180.0)   # the row before may have left a load of hundreds
    raw = scenario(n, hosting, None)
    if per_worker:
        raw["fleet"]["agents_per_worker"] = per_worker
    if pace_s is not None:
        raw["fleet"]["spawn_pace_s"] = pace_s
    raw["duration_s"] = 3.0          # the run stops 3 s after "all live"; its checkers are not run
    raw.pop("nemesis", None)
    if aggregate is not None:
        raw.setdefault("zenoh", {})["aggregate"] = aggregate
    sc = parse_fleet_scenario(raw)
    ru0 = resource.getrusage(resource.RUSAGE_SELF)
    with tempfile.TemporaryDirectory() as d:
        run = FleetRun(sc, Path(d), progress=False)
        t = time.perf_counter()
        try:
            info = run.execute()
        finally:
            run.close()
        wall = time.perf_counter() - t
        declared = worker_declares(Path(d) / "logs")
    ru = resource.getrusage(resource.RUSAGE_SELF)
    up = info["resources_at_up"]
    return {"n": n, "hosting": hosting, "aggregate": sc.aggregate, "agents_per_worker": sc.agents_per_worker,
            "spawn_pace_s": sc.spawn_pace_s, "spawn_s": round(info["spawn_s"], 2),
            "workers": up.get("worker", {}).get("processes", 0),
            "cpu_s_at_up": {r: round(v.get("cpu_s", 0.0), 2) for r, v in up.items()},
            "harness_cpu_s": round(ru.ru_utime + ru.ru_stime - ru0.ru_utime - ru0.ru_stime, 2),
            "worker_declare": declared,
            "wall_s": round(wall, 1), **prov}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--plan", default="5000:shared")
    ap.add_argument("--aggregate", choices=("0", "1"), default=None)
    ap.add_argument("--per-worker", type=int, default=None, help="agents per shared worker (default: the scenario's)")
    ap.add_argument("--spawn-pace", type=float, default=None, help="seconds between two worker starts (default: the scenario's)")
    ap.add_argument("--out", default=None, help="also write the rows as JSON to this file")
    args = ap.parse_args()
    agg = None if args.aggregate is None else args.aggregate == "1"
    plan = []
    for item in args.plan.split(","):
        n, _, hosting = item.partition(":")
        if not n.isdigit() or int(n) < 1 or hosting not in ("shared", "sessions", "processes"):
            ap.error(f"--plan: {item!r} is not N:shared, N:sessions or N:processes")   # exit 2
        plan.append((int(n), hosting))
    rows = []
    for n, hosting in plan:
        rows.append(bringup(n, hosting, agg, args.per_worker, args.spawn_pace))
        print(json.dumps(rows[-1]), flush=True)
    if args.out:
        Path(args.out).write_text(json.dumps({"benchmark": "bringup", "rows": rows}, indent=2) + "\n")


if __name__ == "__main__":
    main()
