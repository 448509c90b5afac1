"""What one put costs, by how its key is declared and what the router knows beside it (issue 17).

    .venv/bin/python benchmarks/bench_zenoh_routes.py [--subscribers 0,1000,5000] [--puts 3000]
                                                      [--out FILE]

A router process (tclfleet's, on a free loopback port) and three client sessions in this process,
laid out like one shared-session worker of a fleet run:

* **worker** holds ``S`` exact subscribers on ``tclfleet/f/agent/<i>/gossip`` (its agents'
  neighbours) and is the session that puts;
* **listener** holds one wildcard subscriber on the put keys' pattern (the coordinator's and the
  harness's ``agent/*/telemetry``) and counts what arrives;
* **other** is idle (a second worker's session).

For each ``S`` and each case, ``--puts`` samples of 60 bytes go round-robin over 1,000 keys, in
bursts of 500 with a 20-ms pause; the row gives the router's CPU and this process's CPU per put
(the putting session, its local deliveries and the listener's). Cases: the put key is a
**gossip** key (an exact subscriber declares it, so the router holds a resource for it) or a
**telemetry** key (only the wildcard listener matches it: the router holds no resource for it),
put with a bare ``Session.put`` on the key string (``plain``), on a key expression declared once
(``declared``: ``edge_agent.agent.KeyPut``) or through a declared ``publisher``.

What it showed (zenoh 1.10, docs/benchmarks.md "Fleet bring-up"): a telemetry put costs the router
microseconds with no exact subscribers around and about a millisecond with 5,000 of them, whether
plain or declared, because each put without a router resource is routed anew against every
``agent/<id>`` key; a publisher makes the router keep the route. The putting session pays the
same scan for a plain put (its own subscribers), which a declared key expression avoids.

Results print and go to ``benchmarks/results/zenoh_routes.json``, each row with its provenance.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench_zenoh_limits import free_port, plain_router  # noqa: E402
from provenance import row_start  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"
KEYS = 1000
PAYLOAD = b"x" * 60
LEAVES = {"gossip": "tclfleet/f/agent/{i}/gossip", "telemetry": "tclfleet/f/agent/{i}/telemetry",
          # the same put in a subtree of its own: no per-agent key beside it to match against
          "telemetry_subtree": "tclfleet/f/telemetry/{i}"}
MODES = ("plain", "declared", "publisher")


def client(ep: str):
    import zenoh

    c = zenoh.Config()
    c.insert_json5("mode", '"client"')
    c.insert_json5("connect/endpoints", json.dumps([ep]))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("transport/shared_memory/enabled", "false")
    return zenoh.open(c)


def cpu_of(pid: int) -> float:
    """CPU seconds (user + system) of process ``pid`` so far."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def self_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def measure(ep: str, router_pid: int, worker, leaf: str, mode: str, puts: int) -> dict:
    """One case: a fresh listener on the leaf's wildcard, ``puts`` puts from ``worker``."""
    import zenoh

    got, done = [0], threading.Event()

    def on_sample(_s):
        got[0] += 1
        if got[0] >= puts:
            done.set()
    listener = client(ep)
    sub = listener.declare_subscriber(LEAVES[leaf].format(i="*"), zenoh.handlers.Callback(on_sample, indirect=False))
    names = [LEAVES[leaf].format(i=i) for i in range(KEYS)]
    decls: list = []
    if mode == "declared":
        decls = [worker.declare_keyexpr(k) for k in names]
        targets = [(lambda p, k=k: worker.put(k, p)) for k in decls]
    elif mode == "publisher":
        decls = [worker.declare_publisher(k) for k in names]
        targets = [d.put for d in decls]
    else:
        targets = [(lambda p, k=k: worker.put(k, p)) for k in names]
    time.sleep(2.0)   # declarations settle at the router
    r0, s0, t0 = cpu_of(router_pid), self_cpu(), time.perf_counter()
    for j in range(puts):
        targets[j % KEYS](PAYLOAD)
        if j % 500 == 499:
            time.sleep(0.02)   # bursts: the default congestion control drops puts a full queue refuses
    done.wait(60.0)
    wall = time.perf_counter() - t0
    time.sleep(0.3)
    r1, s1 = cpu_of(router_pid), self_cpu()
    for d in decls:
        try:
            worker.undeclare(d) if mode == "declared" else d.undeclare()
        except Exception:
            pass
    sub.undeclare()
    listener.close()
    return {"leaf": leaf, "mode": mode, "puts": puts, "received": got[0], "wall_s": round(wall, 3),
            "router_us_per_put": round((r1 - r0) / puts * 1e6, 1),
            "sessions_us_per_put": round((s1 - s0) / puts * 1e6, 1)}


def run(subscribers: int, puts: int, leaves=tuple(LEAVES), modes=MODES) -> list[dict]:
    import zenoh

    ep = f"tcp/127.0.0.1:{free_port()}"
    rows = []
    with plain_router(ep) as router:
        worker, other = client(ep), client(ep)
        subs = [worker.declare_subscriber(LEAVES["gossip"].format(i=i), zenoh.handlers.Callback(lambda s: None))
                for i in range(subscribers)]
        time.sleep(2.0)
        for leaf in leaves:
            for mode in modes:
                prov = row_start()
                row = {"subscribers": subscribers, **measure(ep, router.p.pid, worker, leaf, mode, puts), **prov}
                print(json.dumps(row), flush=True)
                rows.append(row)
        for s in subs:
            s.undeclare()
        worker.close()
        other.close()
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--subscribers", default="0,1000,5000",
                    help="comma-separated counts of exact gossip subscribers in the putting session")
    ap.add_argument("--puts", type=int, default=3000, help="puts per case")
    ap.add_argument("--leaves", default=",".join(LEAVES), help=f"comma-separated put keys, of {', '.join(LEAVES)}")
    ap.add_argument("--modes", default=",".join(MODES), help=f"comma-separated put modes, of {', '.join(MODES)}")
    ap.add_argument("--out", default=str(RESULTS / "zenoh_routes.json"))
    a = ap.parse_args(argv)
    try:
        counts = [int(x) for x in a.subscribers.split(",") if x.strip()]
        if not counts or min(counts) < 0:
            raise ValueError
    except ValueError:
        ap.error(f"--subscribers: expected comma-separated counts >= 0, got {a.subscribers!r}")
    leaves = [x.strip() for x in a.leaves.split(",") if x.strip()]
    modes = [x.strip() for x in a.modes.split(",") if x.strip()]
    for flag, got, known in (("--leaves", leaves, LEAVES), ("--modes", modes, MODES)):
        bad = [x for x in got if x not in known]
        if bad or not got:
            ap.error(f"{flag}: unknown {', '.join(bad) or 'empty list'}; known: {', '.join(known)}")
    if a.puts < 1:
        ap.error("--puts: expected at least 1")
    import zenoh

    rows = []
    for s in counts:
        rows += run(s, a.puts, leaves, modes)
    out = {"zenoh": getattr(zenoh, "__version__", "?"), "keys": KEYS, "payload_bytes": len(PAYLOAD), "rows": rows}
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
