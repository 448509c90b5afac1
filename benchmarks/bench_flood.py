"""Flood: frames at full speed at one worker and at the coordinator; memory stays bounded, the
fleet keeps working, and every frame is accounted for.

    .venv/bin/python benchmarks/bench_flood.py [--frames 1000000] [--agents 6]

A separate process opens the Zenoh router and, from the router's own session, publishes junk as
fast as Python can with ``CongestionControl.BLOCK`` (so Zenoh drops nothing in transit: every
frame sent reaches the victim's subscription callbacks, which is what makes exact accounting
possible). This process is the victim:

* **worker** — a :class:`edge_agent.worker.Worker` (one shared session) hosting a ring of real
  agents that verify commands with an Ed25519 public key. Half the frames are junk gossip on the
  key of a configured neighbour that never comes up (``ghost``), half junk command envelopes on
  ``cmd/state`` (each unique, so none is answered from the AuthCache). The agents start their
  consensus as the flood starts. Checked: the process RSS grows by at most 50 MiB over the
  flood; the consensus reaches ε (relative error of every agent against the true mean
  frequency); for both keys, frames seen by the callbacks == frames sent, seen == queued + shed,
  and every queued frame is counted as dropped by every listening agent (``drop_malformed``,
  ``cmd_rejected_<reason>``).
* **coordinator** — a :class:`coordinator.service.Coordinator`; the frames are junk telemetry of
  100 made-up agents and hellos. Checked: RSS within +50 MiB; commands keep being re-signed;
  offered == sent and accepted + dropped + shed == offered, per kind.

Results print and go to ``benchmarks/results/flood.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from tclbase import keyexpr  # noqa: E402
from tclbase.zsession import zenoh_config  # noqa: E402
from tclfleet.fleet.procs import wait_until  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"
FLEET = "flood"
EPS = 1e-3

# router + attacker: reads "go\n", floods, prints {"sent": {key: n}, "s": seconds}
ATTACKER = r"""
import json, sys, time, zenoh
ep, plan = sys.argv[1], json.loads(sys.argv[2])
c = zenoh.Config()
c.insert_json5("mode", '"router"')
c.insert_json5("listen/endpoints", json.dumps([ep]))
c.insert_json5("scouting/multicast/enabled", "false")
c.insert_json5("transport/shared_memory/enabled", "false")
s = zenoh.open(c)
pubs = [(k, n, prefix.encode("latin-1"), s.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK))
        for k, n, prefix in plan]
print("ready", flush=True)
sys.stdin.readline()
t = time.monotonic()
sent = {}
# interleave the keys, so every key is flooded for the whole duration
todo = [[k, n, p, pub] for k, n, p, pub in pubs]
i = 0
while todo:
    for item in list(todo):
        k, n, p, pub = item
        m = min(1000, n)
        for j in range(i, i + m):
            pub.put(p + j.to_bytes(8, "little"))
        item[1] -= m
        sent[k] = sent.get(k, 0) + m
        if item[1] <= 0:
            todo.remove(item)
    i += 1000
print(json.dumps({"sent": sent, "s": time.monotonic() - t}), flush=True)
sys.stdin.readline()
s.close()
"""


def rss_mib() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


class RssSampler:
    """Peak RSS of this process, sampled every ``period`` s on a thread."""

    def __init__(self, period: float = 0.02) -> None:
        self.period, self.peak = period, rss_mib()
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.wait(self.period):
            self.peak = max(self.peak, rss_mib())

    def __enter__(self) -> RssSampler:
        self._t.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._t.join()
        self.peak = max(self.peak, rss_mib())


class Attacker:
    def __init__(self, endpoint: str, plan: list[tuple[str, int, str]]) -> None:
        self.p = subprocess.Popen([sys.executable, "-c", ATTACKER, endpoint, json.dumps(plan)],
                                  stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        line = self.p.stdout.readline()
        if line.strip() != "ready":
            raise RuntimeError(f"attacker failed to start: {line!r}")
        self.result: dict | None = None

    def go(self) -> None:
        self.p.stdin.write("go\n")
        self.p.stdin.flush()

    def wait(self, timeout: float = 600.0) -> dict:
        done = threading.Event()
        out: list[str] = []
        threading.Thread(target=lambda: (out.append(self.p.stdout.readline()), done.set()), daemon=True).start()
        if not done.wait(timeout):
            raise TimeoutError("the attacker did not finish")
        self.result = json.loads(out[0])
        return self.result

    def close(self) -> None:
        try:
            self.p.stdin.write("bye\n")
            self.p.stdin.flush()
            self.p.wait(10)
        except Exception:
            self.p.kill()
            self.p.wait()


def _settle(read, timeout: float = 60.0, quiet_s: float = 1.0):
    """Poll ``read()`` until it stops changing for ``quiet_s`` (frames in flight have landed)."""
    last, since, end = read(), time.monotonic(), time.monotonic() + timeout
    while time.monotonic() < end:
        time.sleep(0.05)
        now = read()
        if now != last:
            last, since = now, time.monotonic()
        elif time.monotonic() - since >= quiet_s:
            return now, True
    return last, False


def _junk_envelope_prefix() -> str:
    """A command envelope head with an unknown kid: decoded (within limits) and refused per frame."""
    return "\x85\xa1v\x01\xa3alg\xa7ed25519\xa3kid\xa5rogue\xa3sig\xc4\x40" + "s" * 64 + "\xa1p\xc4\x08"


def flood_worker(frames: int, n_agents: int = 6, key_dir: Path | None = None, stall_s: float = 0.0) -> dict:
    """``frames`` junk frames (half gossip, half commands) at a worker hosting ``n_agents``.

    ``stall_s``: the worker's scheduler is kept busy that long as the flood starts, so its
    per-key bounds are reached whatever the machine's speed (a fast scheduler would otherwise
    keep up with a slow flood and shed nothing)."""
    import tempfile

    import numpy as np

    from edge_agent.config import AgentConfig
    from edge_agent.fleetkeys import generate_key, save_key
    from edge_agent.law import LawConfig
    from edge_agent.worker import Worker
    from tclfleet.fleet.procs import free_port

    tmp = Path(key_dir or tempfile.mkdtemp(prefix="flood-"))
    save_key(generate_key(kid="flood"), tmp / "fleet.key", overwrite=True)
    pub = str(tmp / "fleet.key.pub")
    ep = f"tcp/127.0.0.1:{free_port()}"
    ghost_key, cmd_key = keyexpr.gossip(FLEET, "ghost"), keyexpr.cmd_state(FLEET)
    n_g = frames // 2
    # junk gossip: not msgpack at all (0xc1 is never used) -> decode drops it as malformed
    plan = [(ghost_key, n_g, "\xc1" * 52), (cmd_key, frames - n_g, _junk_envelope_prefix())]
    att = Attacker(ep, plan)
    w = Worker(lambda: zenoh_config(mode="client", connect=[ep]), session_mode="shared").start()
    try:
        rng = np.random.default_rng(5)
        f = np.round(rng.uniform(0.0029, 0.0033, n_agents), 7)
        law = LawConfig(dt=1.0, samples_per_tick=10, lock_gain=0.01, max_rate_dev=0.2)
        ids = [f"a{i}" for i in range(n_agents)]
        cfgs = [AgentConfig(id=ids[i], fleet=FLEET, seed=i, f=float(f[i]), d=0.45, law=law, speedup=100.0,
                            neighbours=[ids[(i - 1) % n_agents], ids[(i + 1) % n_agents]] + (["ghost"] if i == 0 else []),
                            gossip_period_s=0.05, telemetry_hz=1.0, command_key_file=pub)
                for i in range(n_agents)]
        truth = float(np.mean(f))
        agents = [w.add_agent(c) for c in cfgs]
        for a in agents:   # held until the flood starts; then a fresh consensus round
            a.hold(True)
        time.sleep(1.0)    # subscriptions reach the router, neighbours see each other
        rss0 = rss_mib()
        first_eps: list[float] = []
        stop = threading.Event()

        def watch_eps() -> None:   # the first time every agent is within ε during the flood
            while not stop.wait(0.02):
                if max(abs(a.estimate - truth) / truth for a in agents) < EPS:
                    first_eps.append(time.monotonic() - t0)
                    return
        with RssSampler() as rss:
            att.go()
            t0 = time.monotonic()
            if stall_s > 0:
                w.post(time.sleep, stall_s)
            for a in agents:
                w.post(a._new_round, "flood")
                a.hold(False)
            threading.Thread(target=watch_eps, daemon=True).start()
            res = att.wait()
            t_flood = time.monotonic() - t0
            err_at_end = max(abs(a.estimate - truth) / truth for a in agents)
            _, drained = _settle(lambda: (w.key_stats(ghost_key), w.key_stats(cmd_key)))
            converged = wait_until(lambda: max(abs(a.estimate - truth) / truth for a in agents) < EPS, 30)
            stop.set()
            t_eps = first_eps[0] if first_eps else None
        err = max(abs(a.estimate - truth) / truth for a in agents)
        g, c = w.key_stats(ghost_key), w.key_stats(cmd_key)
        snap = {a.id: dict(a.counters) for a in agents}
        a0 = snap["a0"]
        cmd_rej = {a: sum(v for k, v in cnt.items() if k.startswith("cmd_rejected_")) for a, cnt in snap.items()}
        out = {
            "frames": frames, "agents": n_agents, "sent": res["sent"], "attacker_s": res["s"],
            "flood_rate_hz": frames / res["s"], "flood_wall_s": t_flood,
            "rss_base_mib": rss0, "rss_peak_mib": rss.peak, "rss_growth_mib": rss.peak - rss0,
            "ghost": g, "cmd": c, "worker": w.rx_stats(), "drained": drained,
            "a0_drop_malformed": a0.get("drop_malformed", 0),
            "cmd_rx": {a: cnt.get("cmd_rx", 0) for a, cnt in snap.items()}, "cmd_rejected": cmd_rej,
            "cmd_applied": sum(cnt.get("cmd_applied", 0) for cnt in snap.values()),
            "err_at_flood_end": err_at_end, "err": err, "eps": EPS, "converged": converged,
            "time_to_eps_s": t_eps, "eps_during_flood": t_eps is not None and t_eps <= t_flood, "gossip_accepted": sum(cnt.get("gossip_accepted", 0) for cnt in snap.values()),
        }
        out["accounted"] = (g["seen"] == res["sent"][ghost_key] and c["seen"] == res["sent"][cmd_key]
                            and g["seen"] == g["queued"] + g["shed"] and c["seen"] == c["queued"] + c["shed"]
                            and out["a0_drop_malformed"] == g["queued"]
                            and all(v == c["queued"] for v in out["cmd_rx"].values())
                            and all(v == c["queued"] for v in cmd_rej.values()))
        return out
    finally:
        w.stop()
        att.close()


def flood_coordinator(frames: int, inbox_items: int = 50_000) -> dict:
    """``frames`` junk telemetry and hello frames at a coordinator."""
    from coordinator.service import Coordinator
    from coordinator.service_config import CoordinatorConfig
    from edge_agent.fleetkeys import generate_key
    from tclfleet.fleet.procs import free_port

    ep = f"tcp/127.0.0.1:{free_port()}"
    per_key = frames * 9 // 1000       # 90 % telemetry of 100 made-up agents, the rest hellos; not msgpack
    plan = [(keyexpr.telemetry(FLEET, f"fake{i}"), per_key, "\xc1" * 60) for i in range(100)]
    plan.append((keyexpr.hello(FLEET, "fake0"), frames - 100 * per_key, "\xc1" * 60))
    att = Attacker(ep, plan)
    co = Coordinator(CoordinatorConfig(fleet=FLEET, key=generate_key(kid="c"), ttl_s=5.0, resign_every_s=0.5,
                                       inbox_items=inbox_items),
                     lambda: zenoh_config(mode="client", connect=[ep])).start()
    try:
        time.sleep(1.0)
        rss0 = rss_mib()
        cmds0 = co.view.commands
        with RssSampler() as rss:
            att.go()
            res = att.wait()
            _, drained = _settle(lambda: (co._q.stats()["offered"], co._q.stats()["items"]))
        st = co._q.stats()
        with co.lock:
            cnt = dict(co.view.counters)
            cmds = co.view.commands - cmds0
        sent_tm = sum(v for k, v in res["sent"].items() if "/telemetry/" in k)
        sent_h = sum(v for k, v in res["sent"].items() if "/hello/" in k)
        tm_dropped, tm_ok = cnt.get("tm_dropped", 0), cnt.get("tm_accepted", 0)
        h_dropped = sum(v for k, v in cnt.items() if k.startswith("hello_drop_"))
        out = {"frames": frames, "sent_tm": sent_tm, "sent_hello": sent_h, "attacker_s": res["s"],
               "flood_rate_hz": frames / res["s"], "rss_base_mib": rss0, "rss_peak_mib": rss.peak,
               "rss_growth_mib": rss.peak - rss0, "inbox": st, "counters": cnt, "drained": drained,
               "commands_during_flood": cmds}
        out["accounted"] = (st["offered"].get("tm", 0) == sent_tm and st["offered"].get("hello", 0) == sent_h
                            and tm_ok + tm_dropped + st["shed"].get("tm", 0) == sent_tm
                            and h_dropped + st["shed"].get("hello", 0) == sent_h
                            and cnt.get("inbox_shed_tm", 0) == st["shed"].get("tm", 0))
        return out
    finally:
        co.stop()
        att.close()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=1_000_000)
    ap.add_argument("--agents", type=int, default=6)
    a = ap.parse_args()
    load = os.getloadavg()
    wk = flood_worker(a.frames, a.agents)
    print(json.dumps({k: v for k, v in wk.items() if k not in ("cmd_rx", "cmd_rejected")}, indent=1))
    co = flood_coordinator(a.frames)
    print(json.dumps({k: v for k, v in co.items() if k != "counters"}, indent=1))
    ok = (wk["rss_growth_mib"] <= 50 and wk["converged"] and wk["accounted"]
          and co["rss_growth_mib"] <= 50 and co["accounted"] and co["commands_during_flood"] > 0)
    RESULTS.mkdir(parents=True, exist_ok=True)
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                                text=True).stdout.strip()
        dirty = bool(subprocess.run(["git", "status", "--porcelain"], cwd=ROOT, capture_output=True,
                                    text=True).stdout.strip())
    except OSError:
        commit, dirty = "", None
    (RESULTS / "flood.json").write_text(json.dumps(
        {"worker": wk, "coordinator": co, "pass": ok, "cpus": os.cpu_count(), "loadavg_at_start": load,
         "python": platform.python_version(), "commit": commit, "dirty": dirty, "ts": time.time()},
        indent=1, default=str) + "\n")
    print("PASS" if ok else "FAIL")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
