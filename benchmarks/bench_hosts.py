"""What real packet loss does to gossip over TCP and over UDP: lag percentiles on emulated hosts.

    sudo .venv/bin/python benchmarks/bench_hosts.py [--n 100] [--percent 20]

Two fleet runs on 2 emulated hosts (network namespaces, ``tclfleet.fleet.netns``; one router each,
meshed), the same scenario but the transport: ``tcp`` (gossip on the sessions' TCP links) and
``udp`` (gossip best effort on a UDP link beside each session's TCP one). From 20 s to 50 s,
``--percent`` of the packets into host 1 are dropped by nftables (``numgen``; host-to-host
traffic only). Measured from each run's history, for the agents of host 1: the gossip lag (the
sender's clock at send to delivery; agents report the median and the 99th percentile of their
last 256 frames, ``lag_p50_ms`` / ``lag_p99_ms``) before the loss (8-18 s) and during it
(30-50 s), the frames they accepted per second in both windows, what nftables dropped, and whether
the consensus checker passed (each run ends 20 s after the heal). TCP turns loss into
retransmission delay, UDP into frame loss that ratio consensus absorbs.

Prints and writes ``benchmarks/results/hosts.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
RESULTS = ROOT / "benchmarks" / "results"

from coordinator.store import TelemetryStore  # noqa: E402
from tclfleet.fleet.run import run_fleet  # noqa: E402
from tclfleet.fleet.scenario import parse_fleet_scenario  # noqa: E402

BEFORE, DURING = (8.0, 18.0), (30.0, 50.0)


def scenario(n: int, transport: str, percent: float) -> dict:
    return {"name": f"bench_hosts_{transport}", "seed": 2, "duration_s": 70.0,
            "hosts": {"count": 2, "spread": "block", "transport": transport},
            "fleet": {"n": n, "hosting": "shared", "agents_per_worker": n // 2, "topology": "ring_chords"},
            "law": {"lock_gain": 0.05, "max_rate_dev": 0.5}, "consensus": {"gossip_period_s": 0.1},
            "clock": {"speedup": 20}, "telemetry": {"rate_hz": 4}, "zenoh": {"lease_s": 4},
            "phases": [{"t_s": 0, "mode": "desync"}],
            "nemesis": [{"t_s": 20.0, "fault": "net_loss", "host": 1, "percent": percent, "duration_s": 30.0}],
            "checkers": {"enabled": ["consensus", "liveness"], "converge_within_s": 18}}


def window_stats(tm: list[dict], t0: float, hosts: dict, lo: float, hi: float) -> dict:
    host1 = {a for a, h in hosts["agents"].items() if h == 1}
    p50, p99, acc = [], [], {}
    for r in tm:
        t = r["ts"] - t0
        if r["agent"] not in host1 or not lo <= t <= hi:
            continue
        c = r.get("cnt") or {}
        if "lag_p50_ms" in c:
            p50.append(c["lag_p50_ms"])
            p99.append(c["lag_p99_ms"])
        acc.setdefault(r["agent"], []).append((t, c.get("gossip_accepted", 0)))
    rate = [(v[-1][1] - v[0][1]) / (v[-1][0] - v[0][0]) for v in acc.values() if len(v) > 1 and v[-1][0] > v[0][0]]
    return {"lag_p50_ms_median": float(np.median(p50)) if p50 else None,
            "lag_p99_ms_median": float(np.median(p99)) if p99 else None,
            "lag_p99_ms_max": float(np.max(p99)) if p99 else None,
            "accepted_per_agent_per_s": float(np.mean(rate)) if rate else None}


def measure(n: int, transport: str, percent: float) -> dict:
    sc = parse_fleet_scenario(scenario(n, transport, percent))
    with tempfile.TemporaryDirectory() as d:
        ok, out = run_fleet(sc, Path(d) / "run", progress=False)
        verdicts = {v["name"]: v for v in json.loads((out / "verdicts.json").read_text())["verdicts"]}
        with TelemetryStore(out / "history.sqlite", readonly=True) as st:
            run = st.run()
            meta, rid = run["meta"], run["id"]
            tm = st.telemetry(rid)
            ev = st.events(rid)
    healed = [e for e in ev if e["kind"] == "heal" and e["detail"]["fault"] == "net_loss"]
    dropped = sum(r["packets"] for r in healed[0]["detail"]["dropped"]) if healed else None
    return {"transport": transport, "n": n, "percent": percent, "passed": ok,
            "consensus": verdicts["consensus"]["summary"], "nft_dropped_packets": dropped,
            "before": window_stats(tm, meta["t0"], meta["hosts"], *BEFORE),
            "during": window_stats(tm, meta["t0"], meta["hosts"], *DURING)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=100, help="agents (half on each host)")
    ap.add_argument("--percent", type=float, default=20.0, help="packets into host 1 dropped, %%")
    ap.add_argument("--out", type=Path, default=RESULTS / "hosts.json")
    args = ap.parse_args()
    if os.geteuid() != 0:
        sys.exit("bench_hosts: emulated hosts need root (ip netns, nft)")
    rows = []
    for transport in ("tcp", "udp"):
        row = measure(args.n, transport, args.percent)
        rows.append(row)
        print(json.dumps(row), flush=True)
    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"benchmark": "hosts", "commit": commit, "date": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
                                    "machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                                                "loadavg": os.getloadavg()},
                                    "rows": rows}, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
