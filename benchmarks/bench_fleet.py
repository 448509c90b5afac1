"""Fleet-harness scale: spawn time, PSS and CPU per agent, gossip deliveries/s, time to converge.

    .venv/bin/python benchmarks/bench_fleet.py [--plan 500:shared,500:sessions,500:processes,...]
                                               [--duration S] [--out FILE]

Each entry of the plan is a real fleet run (router + coordinator + agents as processes over
Zenoh, no nemesis) of ``duration`` seconds after every agent is live. Measured from the run:
spawn time (first process start to all liveliness tokens seen), PSS and private memory of the
agent processes (from /proc/*/smaps_rollup, at the end of the run) per agent, steady-state CPU
seconds of the agent processes per agent per second (from "all live" to the end; the figure with
the spawn included is given too), CPU of the router, coordinator and fork server over the run,
accepted gossip deliveries per second (agents' own counters), and the time from "all live" until
every agent is within 1e-6 of the live mean. Prints and writes JSON to
benchmarks/results/fleet.json — every row of the file from this one run, on one build (there is no
merging of older rows: a partial plan writes a partial table; give ``--out`` to keep the published
one). Each row carries the commit, date and load average at its start and ``"overloaded"`` when
that load average exceeded the core count (``provenance.row_start``). A plan entry that fails is
recorded with its error. Fleets of 1,000 and more use the shipped scale scenarios.
``N:hosts`` runs ``tclfleet/scenarios/fleet_hosts.toml`` (emulated hosts, its nemesis of real
packet faults; root) with N agents: its row carries ``"hosts": 4``.
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
import traceback
from pathlib import Path

from provenance import row_start

from tclfleet.fleet.run import run_fleet
from tclfleet.fleet.scenario import parse_fleet_scenario
from tclfleet.sim.scenario import read_toml

RESULTS = Path(__file__).parent / "results"


SCENARIOS = Path(__file__).parent.parent / "tclfleet" / "scenarios"


def scale_scenario(hosting: str) -> str:
    """The shipped scale scenario a hosting starts from (sessions and shared share one)."""
    return f"fleet_scale_{'processes' if hosting == 'processes' else 'shared'}.toml"


def scenario(n: int, hosting: str, duration: float | None) -> dict:
    if hosting == "hosts":   # the shipped emulated-hosts scenario (real packet faults), n replaced
        raw = read_toml(SCENARIOS / "fleet_hosts.toml")
        raw["fleet"]["n"] = n
        raw["fleet"]["agents_per_worker"] = max(1, n // raw["hosts"]["count"])
        if duration is not None:
            raw["duration_s"] = duration
        return raw
    return _scenario(n, hosting, duration)


def _scenario(n: int, hosting: str, duration: float | None) -> dict:
    """Fleets of 1,000 and more, and every fleet of agent processes, run the shipped scale scenarios
    (``fleet_scale_processes.toml``, ``fleet_scale_shared.toml``: slower gossip and telemetry, long
    leases, lean Zenoh runtimes) with ``n`` and ``hosting`` replaced; smaller shared and sessions
    fleets a quicker profile. The quick profile (gossip 0.2 s, a 20x clock) costs an agent process
    ~3.8 ms of CPU a second: 500 of them needed ~2 cores and failed their checkers on this
    2-core machine, a measure of the machine rather than of the fleet."""
    if n >= 1000 or hosting == "processes":
        raw = read_toml(SCENARIOS / scale_scenario(hosting))
        raw["name"] = f"bench_{hosting}_{n}"
        raw["fleet"].update(n=n, hosting=hosting)
        if hosting != "shared":   # the host transport is for shared sessions only
            raw.get("zenoh", {}).pop("transport", None)
        if hosting != "processes":
            raw["fleet"]["agents_per_worker"] = 1000 if n >= 5000 else 100
            raw["fleet"]["spawn_pace_s"] = 1.0 if n >= 5000 else 0.2
        if duration is not None:
            raw["duration_s"] = duration
            raw["checkers"]["converge_within_s"] = duration - 5
        return raw
    duration = duration or 40.0
    return {
        "name": f"bench_{hosting}_{n}", "seed": 1, "duration_s": duration,
        "fleet": {"n": n, "hosting": hosting, "agents_per_worker": 100, "topology": "ring_chords",
                  "spawn_pace_s": 0.02 if hosting == "processes" else 0.2},
        "law": {"lock_gain": 0.05, "max_rate_dev": 0.5},
        "consensus": {"gossip_period_s": 0.2}, "clock": {"speedup": 20}, "telemetry": {"rate_hz": 1.0},
        "coordinator": {"ttl_s": 20, "resign_every_s": 5},
        "phases": [{"t_s": 0, "mode": "desync"}],
        "checkers": {"enabled": ["consensus", "accounting"], "converge_within_s": duration * 0.9},
    }


def measure(n: int, hosting: str, duration: float | None, keep: Path | None = None) -> dict:
    prov = row_start(quiet_s=180.0)   # the row before may have left a load of hundreds
    raw = scenario(n, hosting, duration)
    sc = parse_fleet_scenario(raw)
    with tempfile.TemporaryDirectory() as d:
        t = time.perf_counter()
        # with --keep the run folder (history, report, logs) stays for inspection
        ok, out = run_fleet(sc, (keep / raw["name"]) if keep else Path(d) / "run", progress=False,
                            overwrite=keep is not None)
        wall = time.perf_counter() - t
        info = json.loads((out / "run.json").read_text())
        verdicts = {v["name"]: v for v in json.loads((out / "verdicts.json").read_text())["verdicts"]}
    w = info["resources"].get("worker", {})
    w0 = info.get("resources_at_up", {}).get("worker", {})
    agents = max(w.get("agents", 0), 1)
    tot = verdicts["accounting"]["details"]["totals"]
    heals = verdicts["consensus"]["details"]["heals"]
    conv = heals[0]["converged_after_s"] if heals else None
    live_s = sc.duration_s + info["spawn_s"]
    others = {r: round(v.get("cpu_s", 0.0) - info.get("resources_at_up", {}).get(r, {}).get("cpu_s", 0.0), 2)
              for r, v in info["resources"].items() if r != "worker"}
    return {"n": n, "hosting": hosting,
            "scenario": ("fleet_hosts.toml (n replaced)" if hosting == "hosts" else raw["name"] if n < 1000
                         else f"{scale_scenario(hosting)} (n, hosting replaced)"),
            "hosts": raw.get("hosts", {}).get("count", 1),
            "worker_processes": w.get("processes", 0), "passed": ok, "spawn_s": info["spawn_s"],
            "pss_MiB_per_agent": w.get("pss_MiB", 0.0) / agents,
            "private_MiB_per_agent": w.get("private_MiB", 0.0) / agents, "pss_MiB_total": w.get("pss_MiB", 0.0),
            # steady state: CPU between "every agent live" and the end, per agent per wall second
            "cpu_s_per_agent_per_s": (w.get("cpu_s", 0.0) - w0.get("cpu_s", 0.0)) / agents / sc.duration_s,
            "cpu_s_per_agent_per_s_incl_spawn": w.get("cpu_s", 0.0) / agents / live_s,
            "cpu_s_other_roles_during_run": others,
            "gossip_period_s": sc.gossip_period_s, "deliveries_per_s": tot["accepted"] / live_s,
            "converge_s": conv, "duration_s": sc.duration_s,
            "final_consensus_error": verdicts["consensus"]["details"]["final_error"], "wall_s": wall,
            "failed_checkers": {k: v["summary"] for k, v in verdicts.items() if not v["passed"]}, **prov}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--plan", default="500:shared,500:sessions,500:processes,2000:shared,2000:processes,"
                                      "10000:shared")
    ap.add_argument("--duration", type=float, default=None,
                    help="seconds after the fleet is up (default: 40, or the scale scenario's)")
    ap.add_argument("--out", default=str(RESULTS / "fleet.json"))
    ap.add_argument("--keep", type=Path, default=None, metavar="DIR",
                    help="keep each run folder as DIR/bench_<hosting>_<n> (history, report, plots, logs)")
    args = ap.parse_args()
    plan = [(int(n), h) for n, h in (item.split(":") for item in args.plan.split(","))]
    rows = []
    for n, hosting in plan:
        try:
            row = measure(n, hosting, args.duration, args.keep)
        except Exception as e:
            row = {"n": n, "hosting": hosting, "error": repr(e), "trace": traceback.format_exc(limit=3), **row_start()}
        rows.append(row)
        print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items() if k != "trace"}),
              flush=True)
        allrows = sorted(rows, key=lambda r: (r.get("n", 0), r.get("hosting", "")))
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps({
            "benchmark": "fleet", "date": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
            "machine": {"platform": platform.platform(), "cpus": __import__("os").cpu_count()},
            "rows": allrows}, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
