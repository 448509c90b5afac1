"""Regulation benchmark: every shipped PJM hour, three methods, on the simulator.

    python benchmarks/bench_regulation.py [--quick] [--out benchmarks/results/regulation.json]

For each hour of the two shipped days (2017-08-01/02, 16:00–24:00) the Case 1 fleet (N = 1000,
capacity 10 % of Σ P d, ``tclfleet/scenarios/regulation_case1.toml``) is scored by PJM Manual 12
with tclfleet regulation, the paper's α load following and the set-point broadcast baseline.
Then the N = 10,000 fleet runs one hour, and its wall time is compared with a plain
desynchronisation run of the same fleet and length in the same process (the ratio is the figure
of merit, not the seconds). Writes ``{"rows": [...], "n10000": {...}}``.
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tclfleet.sim.population import simulate  # noqa: E402
from tclfleet.sim.regulate import load_raw, pjm_hours, pjm_signal, regulate  # noqa: E402
from tclfleet.sim.scenario import parse_scenario  # noqa: E402

KEYS = ("composite", "accuracy", "delay", "precision", "rmse_pct", "comfort_violation_tcl_min",
        "comfort_worst_excursion_C", "switch_ratio", "lockouts", "lockout_violations", "capacity_kW",
        "flexibility_exhausted_ticks")


def provenance() -> dict:
    """The commit measured and the load the machine was under (wall-time ratios depend on it)."""
    import os
    import subprocess

    try:
        commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True,
                                check=True).stdout.strip()
        dirty = bool(subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain"], capture_output=True,
                                    text=True).stdout.strip())
    except (OSError, subprocess.CalledProcessError):
        commit, dirty = "unknown", None
    return {"commit": commit, "dirty": dirty, "loadavg": list(os.getloadavg())}


def row(host: str, method: str, n: int, hour: str, m: dict, wall: float) -> dict:
    return {"host": host, "method": method, "n": n, "hour": hour, **{k: m[k] for k in KEYS}, "wall_s": wall,
            **provenance()}


def fleet_row() -> dict:
    """The live fleet scenario, run for real; its regulation checker's score as a row."""
    import tempfile

    from tclfleet.fleet.run import run_fleet
    from tclfleet.fleet.scenario import load_fleet_scenario

    sc = load_fleet_scenario(ROOT / "tclfleet" / "scenarios" / "fleet_regulation.toml")
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        ok, out = run_fleet(sc, Path(tmp) / sc.name, progress=False)
        wall = time.perf_counter() - t0
        verdicts = {v["name"]: v for v in json.loads((out / "verdicts.json").read_text())["verdicts"]}
    d = verdicts["regulation"]["details"]
    return {"host": "fleet", "method": "tclfleet", "n": sc.n, "hour": sc.regulation.signal,
            **{k: d.get(k) for k in ("composite", "accuracy", "delay", "precision", "rmse_pct", "capacity_kW")},
            "comfort_worst_excursion_C": verdicts["comfort"]["details"].get("worst_C"),
            "all_checkers_passed": ok, "checkers": {k: v["passed"] for k, v in verdicts.items()},
            "nemesis": "20 % gossip loss for 40 s, one worker (50 agents) SIGKILLed", "wall_s": wall,
            **provenance()}


def describe_nemesis(sc) -> str:
    """The scenario's faults in a phrase, from its ``[[nemesis]]`` list (the row says what it was scored under)."""
    parts = []
    for f in sc.nemesis:
        p, dur = f.params, f.params.get("duration_s", 0)
        if f.fault == "links":
            parts.append(f"{p.get('drop', 0) * 100:g} % gossip loss for {dur:g} s")
        elif f.fault == "kill_worker":
            parts.append(f"{p.get('count', 1)} worker(s) SIGKILLed")
        elif f.fault == "net_loss":
            parts.append(f"{p.get('percent', 0):g} % of host {p.get('host')}'s packets dropped for {dur:g} s")
        elif f.fault == "net_partition":
            parts.append(f"hosts {p.get('groups')} cut for {dur:g} s")
        else:
            parts.append(f.fault)
    return ", ".join(parts) + f" (wall s, {sc.speedup:g}x)" if parts else "none"


def scenario_rows(path: Path) -> list[dict]:
    """``benchmarks/results/scenarios.json``'s runs of a fleet scenario that regulates, as regulation rows
    (one per run, measured by ``bench_scenarios.py``: its commit, date and load average)."""
    from tclfleet.fleet.scenario import load_fleet_scenario

    out = []
    for r in json.loads(path.read_text())["rows"]:
        reg = r.get("regulation")
        if not reg or "composite" not in reg:
            continue
        sc = load_fleet_scenario(ROOT / "tclfleet" / "scenarios" / f"{r['scenario']}.toml")
        out.append({"host": "fleet", "method": "tclfleet", "n": r["n"], "hour": sc.regulation.signal,
                    "scenario": r["scenario"], "run": r["run"], **reg,
                    "comfort_worst_excursion_C": r.get("comfort_worst_excursion_C"),
                    "all_checkers_passed": r["passed"],
                    "checkers": {k: v["passed"] for k, v in r["verdicts"].items()},
                    "hosts": r.get("hosts"), "weather": sc.weather is not None, "nemesis": describe_nemesis(sc),
                    "wall_s": r.get("wall_s"), "commit": r.get("commit"), "date": r.get("date"),
                    "loadavg": r.get("loadavg"), "overloaded": r.get("overloaded")})
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "regulation.json"))
    ap.add_argument("--quick", action="store_true", help="two hours, no N = 10,000 run")
    ap.add_argument("--fleet", action="store_true",
                    help="also run the live fleet (tclfleet/scenarios/fleet_regulation.toml: 300 agents over Zenoh, "
                         "20 %% gossip loss, a killed worker; ~4 min) and add its row")
    ap.add_argument("--fleet-only", action="store_true", help="only the live fleet row, merged into --out")
    ap.add_argument("--from-scenarios", type=Path, default=None, metavar="FILE",
                    help="only merge the regulating scenarios' runs recorded by bench_scenarios.py (FILE: its "
                         "scenarios.json) into --out as live rows, replacing the rows of those scenarios")
    args = ap.parse_args()
    if args.from_scenarios is not None:
        new = scenario_rows(args.from_scenarios)
        names = {x["scenario"] for x in new}
        out = json.loads(Path(args.out).read_text()) if Path(args.out).exists() else {"rows": []}
        out["rows"] = [x for x in out["rows"] if x.get("scenario") not in names] + new
        Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
        for x in new:
            print(json.dumps({k: x.get(k) for k in ("scenario", "run", "n", "composite", "all_checkers_passed", "commit")}))
        print(f"merged {len(new)} live rows ({', '.join(sorted(names)) or 'none'}) into {args.out}")
        return 0
    from tqdm import tqdm

    if args.fleet_only:
        out = json.loads(Path(args.out).read_text()) if Path(args.out).exists() else {"rows": []}
        out["rows"] = [x for x in out["rows"] if x["host"] != "fleet"] + [fleet_row()]
        Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
        print(json.dumps(out["rows"][-1]))
        return 0
    raw = load_raw(ROOT / "tclfleet" / "scenarios" / "regulation_case1.toml")
    hours = pjm_hours()[:2] if args.quick else pjm_hours()
    rows = []
    for day, hour in tqdm(hours, desc="hours", unit="h", disable=None):
        sig = pjm_signal(day, hour)
        for method in ("tclfleet", "alpha", "setpoint"):
            t0 = time.perf_counter()
            r = regulate(raw, sig, method)
            rows.append(row("simulator", method, r.metrics["n"], sig.label, r.metrics, time.perf_counter() - t0))
    out = {"rows": rows, "scenario": "tclfleet/scenarios/regulation_case1.toml"}
    ours = [x for x in rows if x["method"] == "tclfleet"]
    worst = min(ours, key=lambda x: x["composite"])
    out["worst_hour"] = {"hour": worst["hour"], "composite": worst["composite"]}
    out["summary"] = {m: {"composite_min": min(x["composite"] for x in rows if x["method"] == m),
                          "composite_mean": sum(x["composite"] for x in rows if x["method"] == m) / len(hours)}
                      for m in ("tclfleet", "alpha", "setpoint")}
    if not args.quick:
        # load the compiled ticks first (numba, ~1 s once per process): the ratio compares runs, not start-up
        warm = copy.deepcopy(raw)
        warm.pop("regulation")
        warm["time"].update(duration=600.0, steady_after=300.0)
        from tclfleet.sim import kernels
        if kernels.AVAILABLE:
            kernels.load()
        simulate(parse_scenario(warm), progress=False)
        big = copy.deepcopy(raw)
        big["fleet"]["n"] = 10_000
        big["name"] = "regulation_case1_n10000"
        sig = pjm_signal("2017-08-01", 17)
        t0 = time.perf_counter()
        r = regulate(big, sig, "tclfleet")
        t_reg = time.perf_counter() - t0
        # the same fleet and length, plain desynchronisation (no controller), same process
        plain = copy.deepcopy(big)
        plain.pop("regulation")
        plain["time"]["duration"] = r.sim.scenario.duration
        plain["time"]["steady_after"] = r.sim.scenario.steady_after
        t0 = time.perf_counter()
        simulate(parse_scenario(plain), progress=False)
        t_desync = time.perf_counter() - t0
        rows.append(row("simulator", "tclfleet", 10_000, sig.label, r.metrics, t_reg))
        out["n10000"] = {"hour": sig.label, "composite": r.metrics["composite"],
                         "comfort_violation_tcl_min": r.metrics["comfort_violation_tcl_min"],
                         "switch_ratio": r.metrics["switch_ratio"], "wall_regulate_s": t_reg,
                         "wall_desync_s": t_desync, "wall_ratio": t_reg / t_desync}
    if args.fleet:
        rows.append(fleet_row())
    prev = json.loads(Path(args.out).read_text()) if Path(args.out).exists() else {}
    if not args.fleet:   # the live fleet's row and other benchmarks' sections stay as they were measured
        rows.extend(x for x in prev.get("rows", []) if x.get("host") == "fleet")
    out.update({k: v for k, v in prev.items() if k not in out and k != "rows"})
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
    print(f"{'hour':<20} " + " ".join(f"{m:>9}" for m in ("tclfleet", "alpha", "setpoint")) + "   comfort  switch")
    for day, hour in hours:
        lab = f"pjm:{day}:{hour:02d}"
        sel = {x["method"]: x for x in rows if x["hour"] == lab and x["n"] == 1000}
        print(f"{lab:<20} " + " ".join(f"{sel[m]['composite']:9.3f}" for m in ("tclfleet", "alpha", "setpoint"))
              + f"   {sel['tclfleet']['comfort_violation_tcl_min']:7.1f}  {sel['tclfleet']['switch_ratio']:6.2f}")
    print("worst hour (tclfleet):", out["worst_hour"])
    if "n10000" in out:
        print("N = 10,000:", json.dumps(out["n10000"]))
    print("wrote", args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
