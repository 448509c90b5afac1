"""Edge-agent fleet over Zenoh: gossip throughput, end-to-end lag, RSS, rounds to ε.

    .venv/bin/python benchmarks/bench_agents.py [--sizes 500 2000] [--modes per_agent shared] [--duration 10]

For each fleet size N (ring with chords) and session arrangement (one Zenoh client session per
agent, or one session shared by the agents of this worker process), all in this process, against
a Zenoh router running in a separate process on loopback:

* **raw** — the same sessions and the same subscription graph, but bare zenoh-python: every
  "agent" ``put``s a 58-byte payload (the size of a gossip frame) on its key as fast as one Python
  thread can, and each neighbour's ``Callback(indirect=False)`` only counts. Deliveries/s is the
  ceiling the agent stack is compared with (target: agents ≥ 50 % of it).
* **agents** — N real :class:`edge_agent.agent.Agent`s (validation, fault layer, ratio consensus,
  law ticks at ``--speedup`` (default 60: a 10 s control tick every 1/6 s), telemetry at 1 Hz)
  gossiping every ``gossip_period`` s (0.05 s for N ≤ 500, else 0.2 s):
  delivered gossip frames/s (frames that reached an agent's receive path), end-to-end lag
  (sender's ``time.time()`` in the frame to consensus update, median and p99), RSS per agent
  (process RSS growth / N; target ≤ 1 MB). Then **saturated**: every agent's period is set to
  1 ms, so the scheduler runs flat out; delivered frames/s there is the stack's capacity and is
  what is compared with raw (lag then includes queueing).
* **rounds to ε** — every agent is restarted at once into a fresh round; the rounds each agent
  gossiped until all are within ε = 1e-6 (relative) of the true mean are compared with the
  prediction ``ln(ε0/ε) / −ln |λ₂(P)|`` for the ratio-consensus matrix
  ``P = (I + A)(I + D)^{-1}`` of the graph (same spectrum as the symmetric
  ``(I+D)^{-1/2}(I+A)(I+D)^{-1/2}``), beside the Laplacian spectral gap λ₂(L)
  (``edge_agent.law.consensus.spectral_gap``).

Results print and go to ``benchmarks/results/agents.json``. Numbers depend on the machine's load;
the JSON records the CPU count and the load average at start.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from edge_agent.config import AgentConfig  # noqa: E402
from edge_agent.law import LawConfig  # noqa: E402
from edge_agent.law.consensus import laplacian, spectral_gap  # noqa: E402
from edge_agent.worker import Worker  # noqa: E402
from tclbase import topology  # noqa: E402
from tclbase.zsession import open_session, zenoh_config  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"


def rss_mb() -> float:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def free_port() -> int:
    import socket
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_router() -> tuple[subprocess.Popen, str]:
    ep = f"tcp/127.0.0.1:{free_port()}"
    p = subprocess.Popen([sys.executable, "-m", "tclfleet.fleet.router", "--listen", ep, "--max-sessions", "10000"],
                         stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, cwd=ROOT)
    assert p.stdout.readline().startswith("ready"), "the router did not come up"
    return p, ep


def client(ep: str):
    return lambda: zenoh_config(mode="client", connect=[ep])


def graph(n: int, seed: int = 1):
    edges = topology.ring_chords(n, 1, seed)
    return edges, topology.neighbours(n, edges)


def bench_raw(n: int, mode: str, ep: str, duration: float) -> dict:
    """Bare zenoh-python: put → Callback(indirect=False) counting, same fan-out as the fleet."""
    import zenoh

    _, nb = graph(n)
    sessions = []
    shared = open_session(client(ep)) if mode == "shared" else None

    def sess():
        if shared is not None:
            return shared
        s = open_session(client(ep))
        sessions.append(s)
        time.sleep(0.002)
        return s
    count = [0]

    def cb(_s):
        count[0] += 1
    subs, pubs = [], []
    for i in range(n):
        s = sess()
        pubs.append(s.declare_publisher(f"bench/raw/{i}"))
        for j in nb[i]:
            subs.append(s.declare_subscriber(f"bench/raw/{j}", zenoh.handlers.Callback(cb, indirect=False)))
    time.sleep(2.0 + n / 1000)
    phase(f"raw: {n} publishers, {len(subs)} subscribers declared")
    payload = b"x" * 58
    t0 = time.perf_counter()
    c0 = count[0]
    puts = 0
    while time.perf_counter() - t0 < duration:
        for p in pubs:
            p.put(payload)
        puts += n
    elapsed = time.perf_counter() - t0
    time.sleep(0.5)
    delivered = count[0] - c0
    for x in subs + pubs:
        x.undeclare()
    for s in sessions + ([shared] if shared else []):
        s.close()
    fanout = sum(len(x) for x in nb)
    return {"puts_per_s": puts / elapsed, "deliveries_per_s": delivered / (elapsed + 0.5),
            "delivered_fraction": delivered / max(puts * fanout / n, 1)}


def phase(msg: str) -> None:
    print(f"  [{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def bench_agents(n: int, mode: str, ep: str, duration: float, period: float, speedup: float = 1.0) -> dict:
    edges, nb = graph(n)
    rng = np.random.default_rng(7)
    f = rng.uniform(0.0029, 0.0033, n)
    law = LawConfig(dt=1.0, samples_per_tick=10, lock_gain=0.01, max_rate_dev=0.2)
    rss0 = rss_mb()
    w = Worker(client(ep), session_mode=mode, open_pace_s=0.002).start()
    t_open = time.perf_counter()
    agents = [w.add_agent(AgentConfig(id=f"b{i}", fleet=f"bench{n}{mode}", neighbours=[f"b{j}" for j in nb[i]],
                                      f=float(f[i]), d=0.45, gossip_period_s=period, speedup=speedup,
                                      telemetry_hz=1.0, law=law)) for i in range(n)]
    t_open = time.perf_counter() - t_open
    phase(f"{n} agents opened in {t_open:.1f} s")
    truth = float(f.mean())
    err = lambda: max(abs(a.estimate - truth) / truth for a in agents)  # noqa: E731
    # wait until membership is complete (every agent sees all its neighbours) and rounds settle
    t_end = time.monotonic() + 30 + n / 50
    while time.monotonic() < t_end and sum(a.degree for a in agents) < 2 * len(edges):
        time.sleep(0.5)
    phase(f"membership: {sum(a.degree for a in agents)} of {2 * len(edges)} live links seen")
    time.sleep(3.0)
    rss1 = rss_mb()
    for a in agents:
        a.lags.clear()
    c0 = sum(a.counters.get("rx_gossip", 0) for a in agents)
    tx0 = sum(a.counters.get("tx_gossip", 0) for a in agents)
    k0, l0 = sum(a.counters.get("ticks", 0) for a in agents), w.law_calls
    t0 = time.perf_counter()
    time.sleep(duration)
    el = time.perf_counter() - t0
    c1 = sum(a.counters.get("rx_gossip", 0) for a in agents)
    tx1 = sum(a.counters.get("tx_gossip", 0) for a in agents)
    k1, l1 = sum(a.counters.get("ticks", 0) for a in agents), w.law_calls
    lags = np.concatenate([np.asarray(a.lags) for a in agents if a.lags]) if any(a.lags for a in agents) else []
    out = {"agents": n, "gossip_period_s": period, "open_s": t_open,
           "live_links_seen": sum(a.degree for a in agents), "links_expected": 2 * len(edges),
           "tx_gossip_per_s": (tx1 - tx0) / el, "offered_deliveries_per_s": 2 * len(edges) / period,
           "delivered_gossip_per_s": (c1 - c0) / el,
           "lag_median_ms": float(np.median(lags) * 1e3) if len(lags) else None,
           "lag_p99_ms": float(np.percentile(lags, 99) * 1e3) if len(lags) else None,
           "rss_per_agent_mb": (rss1 - rss0) / n, "scheduler_errors": w.errors, "speedup": speedup,
           "law_ticks_per_s": (k1 - k0) / el, "law_calls_per_s": (l1 - l0) / el}
    phase("nominal phase done")
    # capacity: every agent gossips as often as the scheduler allows (period 1 ms)
    for a in agents:
        a.cfg.gossip_period_s = 1e-3
    time.sleep(1.0)
    for a in agents:
        a.lags.clear()
    c0 = sum(a.counters.get("rx_gossip", 0) for a in agents)
    t0 = time.perf_counter()
    time.sleep(duration)
    el = time.perf_counter() - t0
    c1 = sum(a.counters.get("rx_gossip", 0) for a in agents)
    sat = np.concatenate([np.asarray(a.lags) for a in agents if a.lags]) if any(a.lags for a in agents) else []
    out["saturated_delivered_gossip_per_s"] = (c1 - c0) / el
    out["saturated_lag_median_ms"] = float(np.median(sat) * 1e3) if len(sat) else None
    out["saturated_lag_p99_ms"] = float(np.percentile(sat, 99) * 1e3) if len(sat) else None
    for a in agents:
        a.cfg.gossip_period_s = period
    time.sleep(2.0)
    phase("saturated phase done")
    # rounds to ε from a simultaneous fresh start
    eps = 1e-6
    r_new = max(a.cons.round for a in agents) + 1
    txs: dict[str, int] = {}

    def restart(a):   # on the scheduler thread: restart and note the rounds gossiped so far, atomically
        if a.cons.round < r_new:   # it may have adopted r_new from a neighbour already: keep that mass
            a.cons.restart(r_new)
        txs[a.id] = a.counters.get("tx_gossip", 0)
    for a in agents:
        w.post(restart, a)
    t_wait = time.monotonic() + 60
    while len(txs) < n and time.monotonic() < t_wait:
        time.sleep(0.005)
    eps0 = float(np.max(np.abs(f - truth)) / truth)
    t0 = time.perf_counter()
    ok = False
    while time.perf_counter() - t0 < 60:
        if err() < eps:
            ok = True
            break
        time.sleep(0.1)
    out["time_to_eps_s"] = time.perf_counter() - t0 if ok else None
    out["rounds_to_eps"] = float(np.mean([a.counters.get("tx_gossip", 0) - txs[a.id] for a in agents])) \
        if ok else None
    out["restarts_during_eps_run"] = int(sum(a.cons.round != r_new for a in agents))
    out["final_rel_err"] = err()
    out["eps0"] = eps0
    phase(f"rounds to eps done ({out['time_to_eps_s']}); stopping")
    t_stop = time.perf_counter()
    w.stop()
    out["stop_s"] = time.perf_counter() - t_stop
    return out


def prediction(n: int, eps: float, eps0: float) -> dict:
    edges, nb = graph(n)
    L = laplacian(n, edges)
    lam2 = spectral_gap(L)
    deg = np.array([len(x) for x in nb], dtype=float)
    A = (np.diag(deg) - L.toarray())
    s = 1.0 / np.sqrt(1.0 + deg)
    M = s[:, None] * (np.eye(n) + A) * s[None, :]
    ev = np.sort(np.abs(np.linalg.eigvalsh(M)))
    slem = float(ev[-2])
    return {"spectral_gap_lambda2_L": lam2, "slem_P": slem,
            "predicted_rounds_to_eps": math.log(eps0 / eps) / -math.log(slem)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[500, 2000])
    ap.add_argument("--modes", nargs="+", default=["per_agent", "shared"])
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--speedup", type=float, default=60.0, help="fleet clock speed-up (law ticks every 10/speedup s)")
    ap.add_argument("--out", default=str(RESULTS / "agents.json"))
    args = ap.parse_args()
    router, ep = start_router()
    res = {"machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                       "loadavg_at_start": os.getloadavg()}, "runs": []}
    try:
        for n in args.sizes:
            period = 0.05 if n <= 500 else 0.2
            for mode in args.modes:
                print(f"--- N={n} sessions={mode}", flush=True)
                raw = bench_raw(n, mode, ep, args.duration / 2)
                print("raw   ", json.dumps(raw), flush=True)
                ag = bench_agents(n, mode, ep, args.duration, period, args.speedup)
                pred = prediction(n, 1e-6, ag["eps0"])
                ratio = ag["saturated_delivered_gossip_per_s"] / raw["deliveries_per_s"]
                row = {"n": n, "sessions": mode, "raw": raw, "agents": ag, "prediction": pred,
                       "agents_vs_raw": ratio,
                       "targets": {"throughput_ge_50pct_raw": ratio >= 0.5,
                                   "rss_le_1mb_per_agent": ag["rss_per_agent_mb"] <= 1.0}}
                print("agents", json.dumps(ag), flush=True)
                print("pred  ", json.dumps(pred), f"agents/raw = {ratio:.2f}", flush=True)
                res["runs"].append(row)
                Path(args.out).parent.mkdir(parents=True, exist_ok=True)
                Path(args.out).write_text(json.dumps(res, indent=1) + "\n")
    finally:
        router.stdin.close()
        router.terminate()
        router.wait(10)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
