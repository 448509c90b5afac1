"""Every shipped fleet scenario at its shipped size, judged: the verdict of each checker, per run.

    .venv/bin/python benchmarks/bench_scenarios.py [--only fleet_hosts,fleet_demo] [--runs 3]
                                                   [--out FILE] [--keep DIR] [--append]

Runs each ``tclfleet/scenarios/fleet_*.toml`` unchanged (n, duration, nemesis and thresholds as
shipped; ``fleet_hosts`` needs root for its network namespaces) ``--runs`` times, one fleet at a
time, and writes ``benchmarks/results/scenarios.json``: one row per run with the scenario, the run's
index, whether every checker passed, each checker's verdict and summary, the headline figures
(final consensus error, regulation composite), wall time, and the provenance of
``provenance.row_start`` (commit, date, load average at the start, ``overloaded``), plus the load
average at the end. A scenario that cannot run (no root for emulated hosts) is recorded with its
error. ``--append`` keeps the rows already in ``--out`` (e.g. a scale scenario measured once on its
own) and adds these. The file is rewritten after every run, so a killed benchmark keeps what it
measured. Exit code 0 iff every recorded run passed every checker.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
import traceback
from pathlib import Path

from provenance import row_start

from tclfleet.fleet.run import run_fleet
from tclfleet.fleet.scenario import parse_fleet_scenario
from tclfleet.sim.scenario import read_toml

RESULTS = Path(__file__).parent / "results"
REGULATION_KEYS = ("composite", "accuracy", "delay", "precision", "rmse_pct", "samples", "capacity_kW", "baseline_kW",
                   "baseline_true_kW", "baseline_est_kW", "baseline_err_pct_base", "baseline_err_pct_cap",
                   "baseline_err_max_pct_base", "ambient_mean_C", "scored_against")
SCENARIOS = Path(__file__).parent.parent / "tclfleet" / "scenarios"


def shipped() -> list[str]:
    """The shipped fleet scenarios, by name (``fleet_*.toml``)."""
    return sorted(p.stem for p in SCENARIOS.glob("fleet_*.toml"))


def measure(name: str, index: int, keep: Path | None = None) -> dict:
    prov = row_start(quiet_s=120.0)   # a scale scenario before may have left a load of hundreds
    raw = read_toml(SCENARIOS / f"{name}.toml")
    sc = parse_fleet_scenario(raw)
    with tempfile.TemporaryDirectory() as d:
        t = time.perf_counter()
        ok, out = run_fleet(sc, (keep / f"{name}-{index}") if keep else Path(d) / "run", progress=False,
                            overwrite=keep is not None)
        wall = time.perf_counter() - t
        verdicts = {v["name"]: v for v in json.loads((out / "verdicts.json").read_text())["verdicts"]}
    det = lambda k: verdicts.get(k, {}).get("details", {})  # noqa: E731
    return {"scenario": name, "run": index, "n": sc.n, "hosting": sc.hosting,
            "hosts": (raw.get("hosts") or {}).get("count", 1), "duration_s": sc.duration_s, "passed": ok,
            "verdicts": {k: {"passed": v["passed"], "summary": v["summary"]} for k, v in verdicts.items()},
            "final_consensus_error": det("consensus").get("final_error"),
            "consensus_staleness": det("consensus").get("staleness"),
            "regulation_composite": det("regulation").get("composite"),
            # the regulation verdict's figures (bench_regulation.py --from-scenarios makes them regulation.json rows)
            "regulation": {k: det("regulation")[k] for k in REGULATION_KEYS if k in det("regulation")} or None,
            "comfort_worst_dm_per_h": det("comfort").get("worst_dm_per_h"),
            "comfort_worst_excursion_C": det("comfort").get("worst_C"),
            "wall_s": round(wall, 1), **prov, "loadavg_end": [round(x, 2) for x in os.getloadavg()]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", default=None, help="comma-separated scenario names (default: every fleet_*.toml)")
    ap.add_argument("--runs", type=int, default=3, help="runs of each scenario (default 3)")
    ap.add_argument("--out", default=str(RESULTS / "scenarios.json"))
    ap.add_argument("--keep", type=Path, default=None, metavar="DIR", help="keep each run folder as DIR/<name>-<i>")
    ap.add_argument("--append", action="store_true", help="keep the rows already in --out")
    args = ap.parse_args()
    names = args.only.split(",") if args.only else shipped()
    unknown = sorted(set(names) - set(shipped()))
    if unknown:
        print(f"bench_scenarios: no shipped scenario {', '.join(unknown)} (shipped: {', '.join(shipped())})",
              file=sys.stderr)
        return 2
    out = Path(args.out)
    rows = json.loads(out.read_text())["rows"] if args.append and out.exists() else []
    for name in names:
        done = sum(r["scenario"] == name for r in rows)   # --append numbers on from the runs recorded
        for i in range(done + 1, done + args.runs + 1):
            try:
                row = measure(name, i, args.keep)
            except Exception as e:
                row = {"scenario": name, "run": i, "passed": False, "error": repr(e),
                       "trace": traceback.format_exc(limit=3), **row_start()}
            rows.append(row)
            print(json.dumps({k: row.get(k) for k in ("scenario", "run", "passed", "final_consensus_error",
                                                      "regulation_composite", "loadavg", "loadavg_end", "error")
                              if k in row}), flush=True)
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_text(json.dumps({
                "benchmark": "scenarios", "date": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
                "machine": {"platform": platform.platform(), "cpus": os.cpu_count()},
                "summary": summarise(rows), "rows": rows}, indent=2) + "\n")
    print(f"wrote {out}")
    return 0 if all(r.get("passed") for r in rows) else 1


def summarise(rows: list[dict]) -> dict:
    """Per scenario: runs passed of runs recorded, and the checkers that failed in any of them."""
    out: dict[str, dict] = {}
    for r in rows:
        s = out.setdefault(r["scenario"], {"passed": 0, "runs": 0, "failed_checkers": {}})
        s["runs"] += 1
        s["passed"] += bool(r.get("passed"))
        for k, v in (r.get("verdicts") or {}).items():
            if not v["passed"]:
                s["failed_checkers"][k] = s["failed_checkers"].get(k, 0) + 1
        if "error" in r:
            s["failed_checkers"]["error"] = s["failed_checkers"].get("error", 0) + 1
    return out


if __name__ == "__main__":
    sys.exit(main())
