"""Zenoh figures behind the configs tclfleet writes: session limits, ACL size, TLS cost.

    .venv/bin/python benchmarks/bench_zenoh_limits.py [--quick]

Every router runs in its own process on a free loopback port; this process is the client.

* **sessions** — client sessions opened one after another to one router (in a fresh interpreter
  per trial) until ``--max`` are open or an open fails: with ``transport/shared_memory/enabled``
  on, with it off, and with Zenoh's default ``transport/unicast/max_sessions``. Why every config
  tclfleet writes has shared memory off (``tclbase.zsession.zenoh_config`` forces it) and why
  ``tclfleet deploy init`` raises ``max_sessions`` (``--max-sessions``, default 4000).
* **acl** — the router config ``tclfleet deploy`` renders for 1,000 agents (one ACL subject and
  its rules each, ``tclfleet.deploy.zconf``): its size and the time ``zenoh.Config.from_file``
  takes to load it.
* **tls** — a bundle from ``tclfleet.deploy.install`` (CA, certificates, passwords, ACL) and its
  router (``tclfleet deploy router``) against a plain TCP router without ACL: the time to open a
  client session (the first, cold, and the median of the next ones) and one publisher → one
  subscriber through the router, 20-byte payloads, deliveries per second.

Results print and go to ``benchmarks/results/zenoh_limits.json`` with the zenoh version, the CPU
count, the load average and the commit.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

RESULTS = ROOT / "benchmarks" / "results"


# one trial in a fresh interpreter: a failed trial's sessions are not reused by the next
OPEN_SESSIONS = r"""
import json, sys, time, zenoh
ep, shm, n_max = sys.argv[1], sys.argv[2], int(sys.argv[3])
sessions, error, t0 = [], None, time.monotonic()
for i in range(n_max):
    c = zenoh.Config()
    c.insert_json5("mode", '"client"')
    c.insert_json5("connect/endpoints", json.dumps([ep]))
    c.insert_json5("connect/timeout_ms", "5000")
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("transport/shared_memory/enabled", shm)
    try:
        sessions.append(zenoh.open(c))
    except Exception as e:
        error = str(e).splitlines()[0][:200]
        break
print(json.dumps({"opened": len(sessions), "error": error, "open_s": round(time.monotonic() - t0, 2)}), flush=True)
import os
os._exit(0)   # closing hundreds of sessions one by one takes longer than the trial
"""


def free_port() -> int:
    from tclfleet.fleet.procs import free_port as fp

    return fp()


class Router:
    """A router process: ``argv`` prints ``ready`` once it listens; killed on exit."""

    def __init__(self, argv: list[str]) -> None:
        self.p = subprocess.Popen(argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                  text=True, env=dict(os.environ, PYTHONPATH=str(ROOT)))
        if not self.p.stdout.readline().startswith("ready"):
            self.p.kill()
            raise RuntimeError(f"router did not start: {self.p.stderr.read()[-2000:]}")

    def __enter__(self) -> Router:
        return self

    def __exit__(self, *exc) -> None:
        self.p.kill()
        self.p.wait(10)


def plain_router(ep: str, shm: bool = False, max_sessions: str = "10000") -> Router:
    """A router of Zenoh's own settings but these (no TLS, no ACL; shared memory as asked; the
    default ``max_sessions`` with ``"default"``), run by tclfleet's one router process
    (``tclfleet.deploy.router``, which loads a config file as it is)."""
    cfg = {"mode": "router", "listen": {"endpoints": [ep]}, "scouting": {"multicast": {"enabled": False}},
           "transport": {"shared_memory": {"enabled": shm}}}
    if max_sessions != "default":
        cfg["transport"]["unicast"] = {"max_sessions": int(max_sessions)}
    fd, path = tempfile.mkstemp(suffix=".json5", prefix="router-")
    with os.fdopen(fd, "w") as fh:
        json.dump(cfg, fh)
    return Router([sys.executable, "-m", "tclfleet.deploy.router", path])


def sessions(n_max: int, shm: bool, max_sessions: str) -> dict:
    ep = f"tcp/127.0.0.1:{free_port()}"
    with plain_router(ep, shm, max_sessions):
        r = subprocess.run([sys.executable, "-c", OPEN_SESSIONS, ep, "true" if shm else "false", str(n_max)],
                           capture_output=True, text=True, timeout=900)
    out = json.loads(r.stdout.strip().splitlines()[-1])
    return {"shared_memory": shm, "router_max_sessions": max_sessions, "tried": n_max, **out}


def acl(n_agents: int, tmp: Path) -> dict:
    import zenoh

    from tclfleet.deploy import zconf

    ro = zconf.Roster(fleet="big", routers=[zconf.RouterSpec("hub", "127.0.0.1")],
                      principals=[zconf.Principal("agent", f"a{i}") for i in range(n_agents)]
                      + [zconf.Principal("coordinator", "coordinator")])
    path = tmp / "router-big.json5"
    path.write_text(zconf.dumps(zconf.router_config(ro, "hub", "pw"), "bench"))
    t0 = time.perf_counter()
    cfg = zenoh.Config.from_file(str(path))
    took = time.perf_counter() - t0
    rules = len(json.loads(cfg.get_json("access_control"))["rules"])
    return {"agents": n_agents, "bytes": path.stat().st_size, "load_s": took, "rules": rules}


def _open_times(make_config, n: int) -> dict:
    import zenoh

    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        s = zenoh.open(make_config())
        times.append(time.perf_counter() - t0)
        s.close()
    return {"first_ms": 1e3 * times[0], "median_ms": 1e3 * statistics.median(times[1:]), "opens": n}


def _throughput(pub_config, sub_config, key_pub: str, key_sub: str, seconds: float) -> dict:
    import zenoh

    got = [0]
    sub_s, pub_s = zenoh.open(sub_config()), zenoh.open(pub_config())
    try:
        sub = sub_s.declare_subscriber(key_sub, zenoh.handlers.Callback(lambda _s: got.__setitem__(0, got[0] + 1),
                                                                        indirect=False))
        pub = pub_s.declare_publisher(key_pub)
        time.sleep(0.5)                    # declarations propagate
        payload = b"x" * 20
        sent, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            for _ in range(1000):
                pub.put(payload)
            sent += 1000
        time.sleep(0.5)                    # in flight
        elapsed = time.perf_counter() - t0 - 0.5
        sub.undeclare()
    finally:
        pub_s.close()
        sub_s.close()
    return {"sent": sent, "delivered": got[0], "deliveries_per_s": got[0] / elapsed, "seconds": elapsed}


def tls(tmp: Path, opens: int, seconds: float) -> dict:
    from edge_agent.fleetkeys import generate_key, save_key
    from tclbase import keyexpr
    from tclbase.zsession import zenoh_config
    from tclfleet.deploy import zconf
    from tclfleet.deploy.install import Bundle, init_bundle, install_many

    port = free_port()
    ro = zconf.Roster(fleet="bench", routers=[zconf.RouterSpec("hub", "127.0.0.1", port,
                                                                listen=f"tls/127.0.0.1:{port}")],
                      principals=[zconf.Principal("agent", "a0"), zconf.Principal("agent", "a1")])
    init_bundle(tmp / "bundle", ro)
    b = Bundle.load(tmp / "bundle")
    save_key(generate_key("ed25519", kid="k"), tmp / "cmd.key")
    install_many(b, [("router", "hub"), ("agent", "a0"), ("agent", "a1")], tmp / "root", command_key=tmp / "cmd.key")
    etc = tmp / "root/etc/tclfleet"
    out: dict = {}
    with Router([sys.executable, "-m", "tclfleet.cli", "deploy", "router", "--zenoh-config",
                 str(etc / "zenoh/router-hub.json5")]):
        a0, a1 = (lambda: zenoh_config(etc / "zenoh/agent-a0.json5")), (lambda: zenoh_config(etc / "zenoh/agent-a1.json5"))
        out["tls_mtls_password_acl"] = {**_open_times(a0, opens),
                                        **_throughput(a0, a1, keyexpr.gossip("bench", "a0"), keyexpr.gossip("bench", "*"),
                                                      seconds)}
    ep = f"tcp/127.0.0.1:{free_port()}"
    with plain_router(ep):
        c = lambda: zenoh_config(mode="client", connect=[ep])   # noqa: E731
        out["plain_tcp"] = {**_open_times(c, opens),
                            **_throughput(c, c, keyexpr.gossip("bench", "a0"), keyexpr.gossip("bench", "*"), seconds)}
    return out


def provenance() -> dict:
    """bench_regulation's (commit, dirty tree, load average) with the zenoh version and CPU count."""
    from importlib.metadata import version

    sys.path.insert(0, str(ROOT / "benchmarks"))
    from bench_regulation import provenance as base

    return {"zenoh": version("eclipse-zenoh"), "cpus": os.cpu_count(), **base(),
            "when": time.strftime("%Y-%m-%d %H:%M:%S")}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer sessions and shorter throughput runs")
    args = ap.parse_args()
    q = args.quick
    res: dict = {**provenance()}
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        res["sessions"] = [sessions(200 if q else 600, shm=True, max_sessions="10000"),
                           sessions(200 if q else 600, shm=False, max_sessions="10000"),
                           sessions(200 if q else 1010, shm=False, max_sessions="default")]
        res["acl"] = acl(100 if q else 1000, tmp)
        res["tls"] = tls(tmp, 6 if q else 21, 1.0 if q else 3.0)
    print(json.dumps(res, indent=1))
    if not q:
        RESULTS.mkdir(parents=True, exist_ok=True)
        (RESULTS / "zenoh_limits.json").write_text(json.dumps(res, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
