"""What membership and declarations cost a fleet's bring-up, in raw zenoh (issue 17).

    .venv/bin/python benchmarks/bench_zenoh_membership.py [--sessions 10] [--per-session 1000]
                                                          [--modes host_watch_all,host_watch_one,...]
                                                          [--out FILE]

A router (tclfleet's, on a free loopback port), an observer session in this process watching
``alive/*`` (what the harness and the coordinator do), and ``--sessions`` client processes of
``--per-session`` agents each, laid out like the shared-session workers of the 10,000-agent scale
scenario (ring with two chords per node). Each session declares, depending on the mode:

* ``agent_keys``: the agent transport — an exact subscriber per neighbour's gossip key and per
  agent's ctl key, two declared key expressions and a liveliness token per agent;
* ``host_watch_all``: the host transport's few subscribers, a key expression per agent's
  telemetry and a token per agent, every session also watching ``alive/*`` with history (what
  the agent transport's shared sessions did to learn their neighbours' departures);
* ``host_watch_one``: the same with only the first session watching ``alive/*``;
* ``host_exact``: the same, each session watching its agents' remote neighbours by exact key
  (history) instead;
* ``host``: the same with no session watching agents' tokens (the host transport: membership
  from host tokens and rosters).

The row gives the time until the observer has seen every token, the router's, the sessions' and
the observer's CPU. What it showed (zenoh 1.10, docs/benchmarks.md "Fleet bring-up"): a session taking in N
tokens spends time growing as N², so W sessions each watching every token dominate a bring-up,
and exact-key watches cost the router more still.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from provenance import row_start  # noqa: E402

from tclbase import topology  # noqa: E402
from tclfleet.fleet.procs import free_port  # noqa: E402
from tclfleet.fleet.spec import LEAN_RUNTIME  # noqa: E402

MODES = ("agent_keys", "host_watch_all", "host_watch_one", "host_exact", "host")
F = "tclfleet/m"


def _config(ep: str):
    from tclbase.zsession import zenoh_config
    return zenoh_config(mode="client", connect=[ep])


def _cpu(pid: int) -> float:
    st = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    return (int(st[11]) + int(st[12])) / os.sysconf("SC_CLK_TCK")


def _session(k: int, mode: str, a: int, ep: str, nbrs: list, q, go) -> None:
    """One worker-like session: declare what ``mode`` says, report, then idle until killed."""
    import zenoh

    go.wait()
    t0, c0 = time.monotonic(), time.process_time()
    s = zenoh.open(_config(ep))
    keep = []

    def cb():
        return zenoh.handlers.Callback(lambda _s: None, indirect=False)
    ids = range(k * a, (k + 1) * a)
    if mode == "agent_keys":
        for n in sorted({n for i in ids for n in nbrs[i]}):
            keep.append(s.declare_subscriber(f"{F}/agent/a{n}/gossip", cb()))
        for i in ids:
            keep.append(s.declare_subscriber(f"{F}/agent/a{i}/ctl", cb()))
            keep.append(s.declare_keyexpr(f"{F}/agent/a{i}/gossip"))
            keep.append(s.declare_keyexpr(f"{F}/telemetry/a{i}"))
    else:
        for key in (f"{F}/host/*/gossip", f"{F}/host/*/roster", f"{F}/agent/*/ctl"):
            keep.append(s.declare_subscriber(key, cb()))
        keep.append(s.declare_keyexpr(f"{F}/host/w{k}/gossip"))
        keep.append(s.liveliness().declare_subscriber(f"{F}/host/*/alive", cb(), history=True))
        for i in ids:
            keep.append(s.declare_keyexpr(f"{F}/telemetry/a{i}"))
        if mode == "host_watch_all" or (mode == "host_watch_one" and k == 0):
            keep.append(s.liveliness().declare_subscriber(f"{F}/alive/*", cb(), history=True))
        elif mode == "host_exact":
            for n in sorted({n for i in ids for n in nbrs[i] if not k * a <= n < (k + 1) * a}):
                keep.append(s.liveliness().declare_subscriber(f"{F}/alive/a{n}", cb(), history=True))
        keep.append(s.liveliness().declare_token(f"{F}/host/w{k}/alive"))
    for key in ("ctl", "cmd/state", "cmd/signal"):
        keep.append(s.declare_subscriber(f"{F}/{key}", cb()))
    for i in ids:
        keep.append(s.liveliness().declare_token(f"{F}/alive/a{i}"))
    q.put((k, time.monotonic() - t0, time.process_time() - c0))
    time.sleep(3600)


def measure(mode: str, w: int, a: int, timeout: float = 900.0) -> dict:
    prov = row_start()
    n = w * a
    nbrs = topology.neighbours(n, topology.make("ring_chords", n, seed=1, chords=2))
    ep = f"tcp/127.0.0.1:{free_port()}"
    env = {**os.environ, "ZENOH_RUNTIME": LEAN_RUNTIME}
    router = subprocess.Popen([sys.executable, "-m", "tclfleet.fleet.router", "--listen", ep, "--lease-s", "60"],
                              stdout=subprocess.PIPE, text=True, cwd=ROOT, env=env)
    procs = []
    try:
        router.stdout.readline()   # "ready ..."
        # sessions are forked before this process opens one (a forked Zenoh runtime would hang)
        ctx = mp.get_context("fork")
        q, go = ctx.Queue(), ctx.Event()
        os.environ["ZENOH_RUNTIME"] = LEAN_RUNTIME
        procs = [ctx.Process(target=_session, args=(k, mode, a, ep, nbrs, q, go), daemon=True) for k in range(w)]
        for p in procs:
            p.start()
        import zenoh

        obs = zenoh.open(_config(ep))
        seen: set[str] = set()
        t_all: list[float] = []
        t0 = time.monotonic()

        def on(sample):
            if sample.kind == zenoh.SampleKind.PUT:
                seen.add(str(sample.key_expr))
                if len(seen) >= n and not t_all:
                    t_all.append(time.monotonic() - t0)
        sub = obs.liveliness().declare_subscriber(f"{F}/alive/*", zenoh.handlers.Callback(on, indirect=False))
        c_obs = time.process_time()
        go.set()
        declared = [q.get(timeout=timeout) for _ in range(w)]
        while not t_all and time.monotonic() - t0 < timeout:
            time.sleep(0.05)
        row = {"mode": mode, "sessions": w, "per_session": a, "tokens": n,
               "all_seen_s": round(t_all[0], 2) if t_all else None, "seen": len(seen),
               "declare_wall_s_max": round(max(d[1] for d in declared), 2),
               "declare_cpu_s_mean": round(sum(d[2] for d in declared) / w, 3),
               "router_cpu_s": round(_cpu(router.pid), 2),
               "sessions_cpu_s": round(sum(_cpu(p.pid) for p in procs), 2),
               "first_session_cpu_s": round(_cpu(procs[0].pid), 2),
               "observer_cpu_s": round(time.process_time() - c_obs, 2), **prov}
        sub.undeclare()
        obs.close()
        return row
    finally:
        for p in procs:
            p.kill()
        router.kill()
        router.wait()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sessions", type=int, default=10)
    ap.add_argument("--per-session", type=int, default=1000)
    ap.add_argument("--modes", default=",".join(MODES))
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/zenoh_membership.json"))
    a = ap.parse_args(argv)
    modes = [m for m in a.modes.split(",") if m]
    bad = [m for m in modes if m not in MODES]
    if bad or a.sessions < 1 or a.per_session < 1:
        ap.error(f"unknown mode(s) {bad}; choose from {MODES}" if bad else "--sessions and --per-session must be >= 1")
    rows = []
    for m in modes:
        # each mode in a fresh process: a forked session must not inherit a runtime
        out = subprocess.run([sys.executable, __file__, "--_one", m, str(a.sessions), str(a.per_session)],
                             capture_output=True, text=True, cwd=ROOT)
        row = json.loads(out.stdout.strip().splitlines()[-1]) if out.returncode == 0 else \
            {"mode": m, "error": out.stderr[-500:]}
        print(json.dumps(row), flush=True)
        rows.append(row)
    Path(a.out).write_text(json.dumps({"benchmark": "zenoh_membership", "rows": rows}, indent=1) + "\n")
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    if len(sys.argv) == 5 and sys.argv[1] == "--_one":
        print(json.dumps(measure(sys.argv[2], int(sys.argv[3]), int(sys.argv[4]))))
        os._exit(0)   # the idle sessions are killed; skip Zenoh's teardown
    sys.exit(main())
