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

Transports and the regulation load. ``N:shared+host`` is ``N:shared`` with the host transport
(``[zenoh] transport = "host"``, lean runtimes: gossip and membership per worker). ``N:regulate``
is the load a large live fleet runs (issue 30): shared hosting, the host transport, 250 agents
per worker regulating a PJM hour under Miami weather at 10x, gossip 0.25 s with the defences,
a 2-s control tick, telemetry 0.5 Hz (``fleet_weather_hosts`` without its emulated hosts and
nemesis, :func:`regulate_scenario`; default 100 s). Rows carry ``"transport"``.

Partial plans. ``--merge`` keeps the rows of ``--out`` that this plan does not re-measure (same
``n``, ``hosting`` and ``transport``) and replaces the others, so one row can be re-measured
without losing the published table. ``PYTHONPATH`` (run from outside the repository, so the
working directory does not come first) measures another tree of the same code, e.g. a copy of
the base for a before/after ratio in one sitting.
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


def regulate_scenario(n: int, duration: float | None) -> dict:
    """The regulation load of a large live fleet (the lead's ``fleet_weather_hosts``: 2,000 agents,
    4 hosts of 2 workers) on one host: ``n`` agents in workers of 250, shared sessions and the host
    transport, PJM RegD at 10x through a Miami afternoon, gossip 0.25 s with the defences, a 2-s
    tick, telemetry 0.5 Hz; synchronised 0-10 s, desynchronised 10-25 s, regulating from 25 s."""
    duration = duration or 100.0
    return {
        "name": f"bench_regulate_{n}", "description": "regulation load on the host transport", "seed": 28,
        "duration_s": duration,
        "fleet": {"n": n, "hosting": "shared", "agents_per_worker": 250, "topology": "ring_chords", "chords": 2},
        "tcl": {"P": 1.66, "Ts": 27.0, "delta": 3.0, "Ta": 32.0, "f": [0.0029, 0.0033], "d": [0.422, 0.482]},
        "weather": {"file": "pvlib:12839.tm2", "start": "07-04T14:00", "offset": [2.5, 3.5], "scale": [0.9, 1.1],
                    "solar": [0.0, 0.002]},
        "law": {"dt": 1.0, "samples_per_tick": 2, "lock_gain": 0.05, "max_rate_dev": 0.5, "guard": True,
                "guard_margin": 0.5, "arc_anchor": "start", "arc_edges": "centred", "cycle_factor": 1.25,
                "phase_clock": "integrated"},
        "consensus": {"algorithm": "ratio", "gossip_period_s": 0.25, "defences": {"anchor_tol": 0.01}},
        "clock": {"speedup": 10}, "telemetry": {"rate_hz": 0.5},
        "coordinator": {"ttl_s": 10, "resign_every_s": 2},
        "zenoh": {"lease_s": 4, "lean_runtime": True, "transport": "host"},
        "phases": [{"t_s": 0, "mode": "sync"}, {"t_s": 10, "mode": "desync"}, {"t_s": 25, "mode": "regulate"}],
        "regulation": {"signal": "pjm:2017-08-01:17", "capacity": 0.1, "period_s": 2},
        # the accounting and liveliness of the run; the regulation score needs the full hour
        "checkers": {"enabled": ["comfort", "command_safety", "liveness", "accounting"]},
    }


def scenario(n: int, hosting: str, duration: float | None) -> dict:
    if hosting == "regulate":
        return regulate_scenario(n, duration)
    if hosting.endswith("+host"):   # the same fleet with the host transport (shared sessions only)
        raw = _scenario(n, hosting.removesuffix("+host"), duration)
        raw["name"] += "_host"
        raw.setdefault("zenoh", {}).update(transport="host", lean_runtime=True)
        return raw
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
    cons = verdicts.get("consensus", {}).get("details", {})
    heals = cons.get("heals", [])
    conv = heals[0]["converged_after_s"] if heals else None
    live_s = sc.duration_s + info["spawn_s"]
    others = {r: round(v.get("cpu_s", 0.0) - info.get("resources_at_up", {}).get(r, {}).get("cpu_s", 0.0), 2)
              for r, v in info["resources"].items() if r != "worker"}
    return {"n": n, "hosting": hosting, "transport": raw.get("zenoh", {}).get("transport", "agent"),
            "scenario": ("fleet_hosts.toml (n replaced)" if hosting == "hosts" else raw["name"]
                         if n < 1000 or hosting == "regulate" else f"{scale_scenario(hosting)} (n, hosting replaced)"),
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
            "final_consensus_error": cons.get("final_error"), "wall_s": wall,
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
    ap.add_argument("--merge", action="store_true",
                    help="keep the rows of --out this plan does not re-measure (same n, hosting, transport)")
    ap.add_argument("--note", default=None, help="a note stored in each row of this run (e.g. what tree it measured)")
    args = ap.parse_args()
    try:
        plan = [(int(n), h) for n, h in (item.split(":") for item in args.plan.split(","))]
    except ValueError:
        ap.error(f"--plan: {args.plan!r} is not a list of N:HOSTING")
    for _, h in plan:
        if h.removesuffix("+host") not in ("shared", "sessions", "processes", "hosts", "regulate") or \
                (h.endswith("+host") and h != "shared+host"):
            ap.error(f"--plan: unknown hosting {h!r} (shared, sessions, processes, hosts, regulate, shared+host)")
    kept = []
    if args.merge and Path(args.out).exists():
        kept = json.loads(Path(args.out).read_text()).get("rows", [])
    rows = []
    for n, hosting in plan:
        try:
            row = measure(n, hosting, args.duration, args.keep)
        except Exception as e:
            row = {"n": n, "hosting": hosting, "error": repr(e), "trace": traceback.format_exc(limit=3), **row_start()}
        if args.note:
            row["note"] = args.note
        rows.append(row)
        print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items() if k != "trace"}),
              flush=True)
        ident = lambda r: (r.get("n"), r.get("hosting"), r.get("transport", "agent"))  # noqa: E731
        fresh = {ident(r) for r in rows}
        allrows = sorted([r for r in kept if ident(r) not in fresh] + rows,
                         key=lambda r: (r.get("n", 0), r.get("hosting", ""), r.get("transport", "agent")))
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps({
            "benchmark": "fleet", "date": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
            "machine": {"platform": platform.platform(), "cpus": __import__("os").cpu_count()},
            "rows": allrows}, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
