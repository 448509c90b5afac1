"""Fleet-harness scale: spawn time, PSS and CPU per agent, gossip deliveries/s, time to converge.

    .venv/bin/python benchmarks/bench_fleet.py [--plan 500:shared,500:sessions,500:processes,...]
                                               [--duration 40]

Each entry of the plan is a real fleet run (router + coordinator + agents as processes over
Zenoh, no nemesis) of ``duration`` seconds after every agent is live. Measured from the run:
spawn time (first process start to all liveliness tokens seen), PSS of the agent processes (from
/proc/*/smaps_rollup, at the end of the run) per agent, CPU seconds of the agent processes per
agent per second, accepted gossip deliveries per second (agents' own counters), and the time from
"all live" until every agent is within 1e-6 of the live mean. Prints and writes JSON to
benchmarks/results/fleet.json. A plan entry that fails is recorded with its error.
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
import traceback
from pathlib import Path

from tclfleet.fleet.run import run_fleet
from tclfleet.fleet.scenario import parse_fleet_scenario

RESULTS = Path(__file__).parent / "results"


def scenario(n: int, hosting: str, duration: float) -> dict:
    per = 1000 if n >= 5000 else 100
    return {
        "name": f"bench_{hosting}_{n}", "seed": 1, "duration_s": duration,
        "fleet": {"n": n, "hosting": hosting, "agents_per_worker": per, "topology": "ring_chords",
                  "spawn_pace_s": 0.02 if hosting == "processes" else 0.2},
        "law": {"lock_gain": 0.05, "max_rate_dev": 0.5},
        # bigger fleets gossip and report less often: 2 cores must carry every agent's timers
        "consensus": {"gossip_period_s": 0.2 if n < 1000 else (1.0 if hosting == "processes" else 0.5)},
        "clock": {"speedup": 20}, "telemetry": {"rate_hz": 1.0 if n < 1000 else 0.5},
        "coordinator": {"ttl_s": 20, "resign_every_s": 5},
        "phases": [{"t_s": 0, "mode": "desync"}],
        "checkers": {"enabled": ["consensus", "accounting"], "converge_within_s": duration * 0.9},
    }


def measure(n: int, hosting: str, duration: float) -> dict:
    sc = parse_fleet_scenario(scenario(n, hosting, duration))
    with tempfile.TemporaryDirectory() as d:
        t = time.perf_counter()
        ok, out = run_fleet(sc, Path(d) / "run", progress=False)
        wall = time.perf_counter() - t
        info = json.loads((out / "run.json").read_text())
        verdicts = {v["name"]: v for v in json.loads((out / "verdicts.json").read_text())["verdicts"]}
    w = info["resources"].get("worker", {})
    agents = max(w.get("agents", 0), 1)
    tot = verdicts["accounting"]["details"]["totals"]
    heals = verdicts["consensus"]["details"]["heals"]
    conv = heals[0]["converged_after_s"] if heals else None
    live_s = duration + info["spawn_s"]
    return {"n": n, "hosting": hosting, "worker_processes": w.get("processes", 0), "passed": ok,
            "spawn_s": info["spawn_s"], "pss_MiB_per_agent": w.get("pss_MiB", 0.0) / agents,
            "pss_MiB_total": w.get("pss_MiB", 0.0),
            "cpu_s_per_agent_per_s": w.get("cpu_s", 0.0) / agents / live_s,
            "deliveries_per_s": tot["accepted"] / live_s, "converge_s": conv,
            "final_consensus_error": verdicts["consensus"]["details"]["final_error"], "wall_s": wall,
            "failed_checkers": {k: v["summary"] for k, v in verdicts.items() if not v["passed"]}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--plan", default="500:shared,500:sessions,500:processes,2000:shared,2000:processes,"
                                      "10000:shared")
    ap.add_argument("--duration", type=float, default=40.0)
    ap.add_argument("--out", default=str(RESULTS / "fleet.json"))
    args = ap.parse_args()
    rows = []
    for item in args.plan.split(","):
        n, hosting = item.split(":")
        try:
            row = measure(int(n), hosting, args.duration)
        except Exception as e:
            row = {"n": int(n), "hosting": hosting, "error": repr(e), "trace": traceback.format_exc(limit=3)}
        rows.append(row)
        print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items() if k != "trace"}),
              flush=True)
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps({
            "benchmark": "fleet", "date": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
            "machine": {"platform": platform.platform(), "cpus": __import__("os").cpu_count()},
            "duration_s": args.duration, "rows": rows}, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
