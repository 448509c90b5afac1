"""A real afternoon on the simulator (issue 28): eight PJM hours through Miami's July weather.

    python benchmarks/bench_afternoon.py [--quick] [--out benchmarks/results/regulation.json]

For each shipped PJM day (2017-08-01/02) the afternoon fleet (``tclfleet/scenarios/regulation_afternoon.toml``,
N = 1000, Miami TMY2 from 14:00, regulating 16:00–24:00) regulates continuously, every hour scored against
the true counterfactual (the same fleet, weather and seed without regulation), beside the same fleet at a
constant ambient. Then the N = 10,000 fleet runs the same afternoons, and its wall time is compared with a
plain desynchronisation run of the same fleet, weather and length in the same process (the ratio is the
figure of merit). Merges ``{"afternoon": {"rows": [...], "summary": ..., "n10000": [...]}}`` into the
results file (its other keys are kept).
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

from benchmarks.provenance import row_start  # noqa: E402
from coordinator.regsignal import parse_signal  # noqa: E402
from tclfleet.sim.population import simulate  # noqa: E402
from tclfleet.sim.regulate import load_raw, regulate  # noqa: E402
from tclfleet.sim.scenario import parse_scenario  # noqa: E402

SCENARIO = ROOT / "tclfleet" / "scenarios" / "regulation_afternoon.toml"
DAYS = ("2017-08-01", "2017-08-02")
HOUR_KEYS = ("composite", "accuracy", "delay", "precision", "composite_vs_estimate", "baseline_true_kW",
             "baseline_est_kW", "baseline_error_pct_base", "baseline_error_pct_capacity", "capacity_kW",
             "capacity_wanted_kW", "offer_up_kW", "offer_down_kW", "saturated", "ambient_mean_C")
RUN_KEYS = ("composite", "composite_min", "comfort_violation_tcl_min", "comfort_worst_excursion_C", "switch_ratio",
            "lockout_violations", "guard_overrides", "flexibility_exhausted_ticks", "saturated_hours",
            "baseline_error_pct_base_max", "counterfactual")
BARS = {"composite_min": 0.95, "baseline_error_pct_base_max": 2.0, "comfort_violation_tcl_min": 0.0,
        "lockout_violations": 0, "switch_ratio": 1.5}


def afternoon(raw: dict, day: str, ambient: str) -> tuple[dict, list[dict], float]:
    sig = parse_signal(f"pjm:{day}:16-24")
    prov = row_start()
    t0 = time.perf_counter()
    r = regulate(raw, sig, "tclfleet")
    wall = time.perf_counter() - t0
    m = r.metrics
    run = {"day": day, "ambient": ambient, "n": m["n"], **{k: m[k] for k in RUN_KEYS}, "wall_s": wall, **prov}
    run["bars_met"] = bars_met(run)
    hours = [{"hour": f"pjm:{day}:{16 + h['hour']:02d}", "ambient": ambient, "n": m["n"],
              **{k: h[k] for k in HOUR_KEYS}, "commit": prov["commit"], "date": prov["date"],
              "loadavg": prov["loadavg"]} for h in m["hours"]]
    return run, hours, wall


def bars_met(run: dict) -> dict:
    """Each target of issue 28 against this run (True: met)."""
    return {"composite_min >= 0.95": run["composite_min"] >= BARS["composite_min"],
            "baseline error <= 2 % of base": run["baseline_error_pct_base_max"] <= BARS["baseline_error_pct_base_max"],
            "0 TCL-min beyond deadband + margin": run["comfort_violation_tcl_min"] <= 0.0,
            "0 lock-out breaks": run["lockout_violations"] == 0,
            "switchings <= 1.5x free": run["switch_ratio"] <= BARS["switch_ratio"]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "regulation.json"))
    ap.add_argument("--quick", action="store_true", help="the first day at N = 1000 only")
    args = ap.parse_args()
    from tqdm import tqdm

    base = load_raw(SCENARIO)
    const = copy.deepcopy(base)
    const.pop("weather")
    days = DAYS[:1] if args.quick else DAYS
    runs, rows = [], []
    for day in tqdm(days, desc="afternoons", unit="day", disable=None):
        for ambient, raw in (("weather", base), ("constant", const)):
            run, hours, _ = afternoon(raw, day, ambient)
            runs.append(run)
            rows.extend(hours)
    big_runs = []
    if not args.quick:
        for day in days:
            big = copy.deepcopy(base)
            big["fleet"]["n"] = 10_000
            big["name"] = "regulation_afternoon_n10000"
            run, hours, t_reg = afternoon(big, day, "weather")
            rows.extend(hours)
            # the same fleet, weather and length, plain desynchronisation (no controller), same process
            plain = copy.deepcopy(big)
            plain.pop("regulation")
            plain["time"]["duration"] = run_duration(big)
            plain["time"]["steady_after"] = 7200.0
            t0 = time.perf_counter()
            simulate(parse_scenario(plain, str(SCENARIO)), progress=False)
            t_desync = time.perf_counter() - t0
            run.update(wall_desync_s=t_desync, wall_ratio=t_reg / t_desync)
            run["bars_met"]["wall <= 3x desync"] = run["wall_ratio"] <= 3.0
            big_runs.append(run)
    out_path = Path(args.out)
    out = json.loads(out_path.read_text()) if out_path.exists() else {"rows": []}
    out["afternoon"] = {"scenario": str(SCENARIO.relative_to(ROOT)), "runs": runs + big_runs, "rows": rows}
    out_path.write_text(json.dumps(out, indent=1) + "\n")
    for run in runs + big_runs:
        hrs = [f"{x['composite']:.3f}" for x in rows if x["hour"].startswith(f"pjm:{run['day']}")
               and x["ambient"] == run["ambient"] and x["n"] == run["n"]]
        print(f"{run['day']} N={run['n']:>6} {run['ambient']:<8} hours {' '.join(hrs)}  comfort "
              f"{run['comfort_violation_tcl_min']:.1f} TCL-min  switch {run['switch_ratio']:.2f}  baseline err "
              f"{run['baseline_error_pct_base_max']:.2f} %  wall {run['wall_s']:.1f} s"
              + (f" ({run['wall_ratio']:.2f}x desync)" if "wall_ratio" in run else ""))
        print("   bars:", {k: v for k, v in run["bars_met"].items()})
    print("wrote", out_path)
    return 0


def run_duration(raw: dict) -> float:
    """The length :func:`tclfleet.sim.regulate.regulate` simulates for this scenario, s."""
    import math

    from tclfleet.sim.controllers import SCORE_TAIL
    reg, tm = raw["regulation"], raw["time"]
    total = reg["start"] + reg["duration"] + SCORE_TAIL
    return math.ceil(total / tm["control_step"]) * tm["control_step"]


if __name__ == "__main__":
    raise SystemExit(main())
