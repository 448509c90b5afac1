"""One fleet run: router, coordinator and agents as real processes, the nemesis, the history.

:func:`run_fleet` starts everything (paced), waits until every agent is live, runs the phase and
nemesis schedules for ``duration_s`` with a progress display, stops every process it started,
then runs the checkers and writes the report. Its return value says whether all checkers passed.
"""

from __future__ import annotations

import json
import logging
import math
import signal
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from edge_agent import wire
from edge_agent.envelope import CommandSigner
from edge_agent.fleetkeys import generate_key, load_key, save_key
from tclbase import keyexpr, topology

from .history import HISTORY_FILE, History
from .nemesis import Nemesis
from .observer import Observer
from .priority import INFRA_NICE
from .procs import Supervisor, free_port, wait_port
from .scenario import FleetScenario

log = logging.getLogger("tclfleet.fleet.run")


class FleetRun:
    """One run of ``sc`` into folder ``out`` (:meth:`execute`, then always :meth:`close`).

    ``progress``: bars on stderr (terminal only) for the spawn and the run. ``metrics_port``: serve
    the run's OpenMetrics (:mod:`coordinator.openmetrics`, over the observer's intake) on
    ``127.0.0.1:PORT`` while it runs (0: a free port, :attr:`metrics_url`). The harness logs JSON
    lines to ``out/logs/harness.jsonl``, and every child process to ``out/logs/<name>.jsonl``
    (:mod:`tclfleet.logs`)."""

    def __init__(self, sc: FleetScenario, out: Path, progress: bool = True, metrics_port: int | None = None) -> None:
        from tclfleet import logs

        self.sc = sc
        self.out = out
        self.progress = progress
        self.metrics_port = metrics_port
        self.exporter = None
        self.metrics_url: str | None = None
        self.sup = Supervisor(log_dir=out / "logs", env=logs.child_env(out / "logs"))
        self.t0 = math.inf
        self.port = None
        self.endpoint = sc.router_endpoint
        self.key_file = out / "fleet.key"
        save_key(generate_key(kid=f"{sc.fleet_id}-key"), self.key_file)
        self.key = load_key(self.key_file)
        # agents verify with the public half only (Ed25519, the default of generate_key)
        self.pub_file = self.key_file.with_name(self.key_file.name + ".pub")
        # the key a rotation moves to (nemesis rotate_key), provisioned to every agent ahead
        # ([command] next_key_file) as a real fleet would be before its coordinator switches
        self.next_key_file: Path | None = None
        self.signing_key_file = self.key_file      # the coordinator's (rotate_key moves it to the next key)
        if any(f.fault == "rotate_key" for f in sc.nemesis):
            self.next_key_file = out / "fleet.next.key"
            save_key(generate_key(kid=f"{sc.fleet_id}-key2"), self.next_key_file)
        self.history = History(out / HISTORY_FILE, t0=time.time(), name=sc.name)
        self.agent_proc: dict[str, str] = {}       # agent -> process name
        self.proc_agents: dict[str, list[str]] = {}
        self.hostile: set[str] = set()      # agents the Byzantine nemesis turned
        self.agent_cfg: dict[str, dict] = {}
        self.neighbours: dict[str, list[str]] = {}
        self.next_index = sc.n
        self._ctl_seq = time.time_ns()
        self._worker_no = 0
        self.worker_site: dict[str, str] = {}
        self.site_ports: list[int] = []
        self.site_endpoints: list[str] = []
        self.epoch = time.time()
        self.net = None                             # emulated hosts ([hosts]): tclfleet.fleet.netns.TestNet
        self.agent_host: dict[str, int] = {}        # agent -> its emulated host
        self.host_procs: dict[int, list[str]] = {}  # host -> names of the processes running there
        # last: close() removes it, and nothing above may fail leaving it on the root logger
        self._root_level = logging.getLogger().level     # add_jsonl lowers it to INFO for the file; close restores it
        self._log_handler = logs.add_jsonl(out / "logs" / "harness.jsonl", process="harness")

    # ------------------------------------------------------------------ time
    def t_run(self) -> float:
        return time.time() - self.t0

    # ------------------------------------------------------------------ router
    # ------------------------------------------------------------------ emulated hosts
    def start_hosts(self) -> None:
        """``[hosts]``: K network namespaces joined by a bridge (tclfleet.fleet.netns), named after
        the run; each gets its own router, its workers, and (host 0) the coordinator."""
        import hashlib
        import tempfile

        from .netns import TestNet

        k = self.sc.hosts["count"]
        tag = hashlib.sha1(f"{self.out}:{time.time_ns()}".encode()).hexdigest()[:6]
        self.net = TestNet(tag, k)
        # unix sockets (≤ 108 bytes of path) in a short folder of their own: the harness, in the
        # root namespace, reaches each host's router through its socket and no interface
        self.sock_dir = Path(tempfile.mkdtemp(prefix=f"tf-{tag}-"))
        self.history.event("hosts_up", None, tag=tag, subnet=str(self.net.net),
                           hosts=[{"host": i, "ns": self.net.ns(i), "addr": self.net.addr(i)} for i in range(k)])

    def host_endpoints(self, i: int) -> list[str]:
        """The endpoints agents of host ``i`` use to reach its router (TCP, and UDP with
        ``transport = "udp"``: a best-effort link beside the reliable one)."""
        a = self.net.addr(i)
        return [f"tcp/{a}:7447"] + ([f"udp/{a}:7447"] if self.sc.hosts["transport"] == "udp" else [])

    def host_socket(self, i: int) -> str:
        return f"unixsock-stream/{self.sock_dir / f'r{i}.sock'}"

    def _start_host_router(self, i: int) -> None:
        name = "router" if i == 0 else f"router{i}"
        c = self.sup.children.get(name)
        if c is not None and c.alive():
            return
        path = self.sock_dir / f"r{i}.sock"
        path.unlink(missing_ok=True)
        listen = [x for ep in self.host_endpoints(i) + [self.host_socket(i)] for x in ("--listen", ep)]
        # a mesh: every router links to every other (i to all j < i), so any set of hosts that a
        # partition leaves together still reaches each other
        # (with transport = "udp" the routers link over UDP too: gossip crosses hosts best effort)
        connect = [x for j in range(i) for ep in self.host_endpoints(j) for x in ("--connect", ep)]
        links = ["--max-links", "2"] if self.sc.hosts["transport"] == "udp" else []
        self.sup.python(name, "router", "tclfleet.fleet.router", *listen, *connect, *links,
                        *self._router_flags(),
                        "--label", str(self.out), prefix=self.net.exec_prefix(i))
        self.host_procs.setdefault(i, []).append(name)
        end = time.monotonic() + 20
        while not path.exists():
            if time.monotonic() > end:
                raise RuntimeError(f"the router of host {i} did not come up")
            time.sleep(0.05)
        self.history.event("process_start", None, process=name, host=i, endpoints=self.host_endpoints(i))

    def _router_flags(self) -> list[str]:
        """What every router of this run is started with: room for its sessions, the lease, and a
        priority ahead of the agents (tclfleet.fleet.priority)."""
        return ["--max-sessions", str(self.sc.n * 2 + 200), "--lease-s", str(self.sc.lease_s),
                "--priority", str(INFRA_NICE)]

    def start_router(self) -> None:
        """Router 0 (the fleet's; restarted by the nemesis on the same port) and, for a multi-host
        layout, routers 1… ("sites") linked to it router-to-router; workers are spread over all.
        With emulated hosts, one router per host, inside its namespace."""
        if self.net is not None:
            for i in range(self.sc.hosts["count"]):
                self._start_host_router(i)
            self.endpoint = self.host_endpoints(0)[0]
            return
        if self.sc.router_endpoint is not None:
            self.site_endpoints = [self.sc.router_endpoint]
            return
        if self.port is None:
            self.port = free_port()
            self.endpoint = f"tcp/127.0.0.1:{self.port}"
            self.site_ports = [free_port() for _ in range(self.sc.routers - 1)]
            self.site_endpoints = [self.endpoint] + [f"tcp/127.0.0.1:{p}" for p in self.site_ports]
        self.sup.python("router", "router", "tclfleet.fleet.router", "--listen", self.endpoint,
                        *self._router_flags(), "--label", str(self.out))
        if not wait_port(self.port, timeout=20):
            raise RuntimeError("the Zenoh router did not come up")
        self.history.event("process_start", None, process="router", endpoint=self.endpoint)
        for i, (port, ep) in enumerate(zip(self.site_ports, self.site_endpoints[1:]), start=1):
            name = f"router{i}"
            c = self.sup.children.get(name)
            if c is not None and c.alive():
                continue
            self.sup.python(name, "router", "tclfleet.fleet.router", "--listen", ep, "--connect", self.endpoint,
                            *self._router_flags(), "--label", str(self.out))
            if not wait_port(port, timeout=20):
                raise RuntimeError(f"site router {i} did not come up")
            self.history.event("process_start", None, process=name, endpoint=ep, linked_to=self.endpoint)

    def network(self):
        """The emulated hosts (``tclfleet.fleet.netns.TestNet``), or ``None`` without ``[hosts]``."""
        return self.net

    def kill_host(self, host: int) -> dict[str, Any]:
        """SIGKILL every process of emulated host ``host``: those the supervisor started there, then
        whatever else still runs in its namespace."""
        names = [n for n in self.host_procs.get(host, []) if (c := self.sup.children.get(n)) is not None and c.alive()]
        for name in names:
            self.sup.kill(name)
            self.history.event("process_kill", None, process=name, host=host,
                               agents=self.proc_agents.get(name, []))
        rest = self.net.host_kill(host)
        return {"processes": names, "other_pids": rest}

    def restart_host(self, host: int) -> None:
        """Bring back what ``kill_host`` took: the host's router, its agents, the coordinator on host 0."""
        self._start_host_router(host)
        self.respawn_agents([a for a, h in self.agent_host.items() if h == host])
        c = self.sup.children.get("coordinator")
        if host == 0 and c is not None and not c.alive():
            self.start_coordinator()

    def kill_router(self, host: int = 0) -> None:
        name = "router" if host == 0 else f"router{host}"
        self.sup.kill(name)
        self.history.event("process_kill", None, process=name, host=host)

    # ------------------------------------------------------------------ coordinator
    def start_coordinator(self) -> None:
        spec = {"endpoints": [self.endpoint], "fleet": self.sc.fleet_id, "key_file": str(self.signing_key_file),
                "speedup": self.sc.speedup, "epoch": self.epoch, "ttl_s": self.sc.ttl_s,
                "resign_every_s": self.sc.resign_every_s, "seq_file": str(self.out / "coordinator.seq"),
                "t0": self.t0, "phases": [(p.t_s, p.mode, p.alpha) for p in self.sc.phases],
                "lease_s": self.sc.lease_s, "regulation": self.sc.regulation, "priority": INFRA_NICE}
        path = self.out / "specs" / "coordinator.json"
        path.parent.mkdir(exist_ok=True)
        path.write_text(json.dumps(spec))
        self.sup.python("coordinator", "coordinator", "tclfleet.fleet.coord_main", str(path),
                        prefix=self.net.exec_prefix(0) if self.net is not None else None)
        if self.net is not None:
            self.host_procs.setdefault(0, []).append("coordinator")
        self.history.event("process_start", None, process="coordinator")

    def rotate_key(self) -> dict[str, str]:
        """The key rotation (nemesis ``rotate_key``): the coordinator's spec names the next key
        (a restarted coordinator keeps it) and SIGHUP makes the running one sign with it from now
        on; every agent was provisioned with its public half. Returns ``{"from", "to"}`` key ids."""
        if self.next_key_file is None:
            raise RuntimeError("rotate_key: no next key provisioned")
        path = self.out / "specs" / "coordinator.json"
        spec = json.loads(path.read_text())
        old = load_key(spec["key_file"]).kid
        self.signing_key_file = self.next_key_file     # a restarted coordinator starts on it too
        spec["key_file"] = str(self.next_key_file)
        path.write_text(json.dumps(spec))
        self.sup.signal("coordinator", signal.SIGHUP)
        return {"from": old, "to": load_key(self.next_key_file).kid}

    def kill_coordinator(self) -> None:
        self.sup.kill("coordinator")
        self.history.event("process_kill", None, process="coordinator")

    # ------------------------------------------------------------------ agents
    def agent_config(self, i: int, neighbours: list[str]) -> dict:
        sc = self.sc
        tcl = sc.draw_tcl(i)
        return {"id": f"a{i}", "fleet": sc.fleet_id, "neighbours": neighbours, "seed": sc.seed + i,
                "initial_mode": "free", **tcl, "law": dict(sc.law), "algorithm": sc.algorithm,
                "gossip_period_s": sc.gossip_period_s, "speedup": sc.speedup, "epoch": self.epoch,
                "telemetry_hz": sc.telemetry_hz, "command_key_file": str(self.pub_file), "totals": sc.totals,
                **({"command_next_key_file": str(self.next_key_file) + ".pub"} if self.next_key_file else {}),
                "defences": dict(sc.defences),
                # the harness drives its agents over ctl: fault injection, neighbour lists at run time
                "harness_control": "open", **self.clock_bounds(),
                # over UDP links (emulated hosts, transport = "udp") a lost gossip frame stays lost
                "gossip_reliability": "best_effort" if sc.hosts and sc.hosts["transport"] == "udp" else "reliable"}

    def aggregate_keys(self) -> dict[str, list[str]]:
        """Zenoh aggregation for a worker's session (``[zenoh] aggregate``): it declares one wildcard
        subscriber / publisher for all its agents' gossip, ctl and telemetry keys instead of one each,
        so the router matches a few declarations per worker instead of thousands (Zenoh's
        ``aggregation/subscribers`` and ``aggregation/publishers`` session settings)."""
        f = self.sc.fleet_id
        return {"subscribers": [keyexpr.gossip(f, "*"), keyexpr.agent_ctl(f, "*")],
                "publishers": [keyexpr.gossip(f, "*"), keyexpr.telemetry(f, "*")]}

    def clock_bounds(self) -> dict[str, float]:
        """The agents' bounds on ctl clock faults: the defaults, widened to the scenario's skews."""
        from edge_agent.config import MAX_CLOCK_OFFSET_DEFAULT_S, MAX_CLOCK_SKEW_DEFAULT_PPM

        sk = [f.params for f in self.sc.nemesis if f.fault == "skew"]
        return {"max_clock_offset_s": max([MAX_CLOCK_OFFSET_DEFAULT_S] + [abs(p.get("offset_s", 0.0)) for p in sk]),
                "max_clock_skew_ppm": max([MAX_CLOCK_SKEW_DEFAULT_PPM] + [abs(p.get("skew_ppm", 0.0)) for p in sk])}

    def _spawn(self, groups: list[list[str]], pace_s: float = 0.0) -> list[str]:
        """One worker process per group of agents, forked in one batch; worker ``k`` waits
        ``k · pace_s`` before it opens its sessions (a burst of opens against one router fails some:
        see :mod:`edge_agent.worker`). With emulated hosts a group is split by host, and each
        host's workers are forked by that host's fork server, inside its namespace."""
        sc = self.sc
        if self.net is not None:
            groups = [[a for a in g if self.agent_host[a] == h] for g in groups for h in sorted({self.agent_host[a]
                                                                                            for a in g})]
        by_prefix: dict[tuple[str, ...], list[tuple]] = {}
        for k, agents in enumerate(groups):
            name = f"w{self._worker_no}"
            self._worker_no += 1
            if self.net is not None:
                host = self.agent_host[agents[0]]
                endpoints, prefix = self.host_endpoints(host), tuple(self.net.exec_prefix(host))
                self.host_procs.setdefault(host, []).append(name)
            else:
                endpoints, prefix = [self.site_endpoints[self._worker_no % len(self.site_endpoints)]], ()
            spec = {"endpoints": endpoints, "session_mode": "shared" if sc.hosting == "shared" else "per_agent",
                    "open_pace_s": 0.005, "agents": [self.agent_cfg[a] for a in agents],
                    "lease_s": sc.lease_s, "lean_runtime": sc.lean_runtime,
                    "aggregate": self.aggregate_keys() if sc.aggregate else None,
                    "transport": sc.transport, "host_name": name,
                    "max_links": 2 if len(endpoints) > 1 else None,
                    # the harness waits for the fleet up to wait_live's timeout: so may a worker's opens
                    "open_deadline_s": 60.0 + 0.05 * sc.n}
            path = self.out / "specs" / f"{name}.json"
            path.parent.mkdir(exist_ok=True)
            if sc.transport == "host":
                # its grant: the ids this worker may speak for, signed with the fleet key (the
                # worker holds the public half only: it cannot grant itself more)
                from edge_agent.grants import sign_grant

                gpath = path.with_suffix(".grant")
                gpath.write_bytes(sign_grant(self.key, sc.fleet_id, name, agents))
                spec.update(host_grant_file=str(gpath), grant_key_file=str(self.pub_file),
                            # verified by the others; defences off: the transport as it was
                            verify_grants=bool(sc.defences.get("enabled", True)))
            path.write_text(json.dumps(spec))
            by_prefix.setdefault(prefix, []).append(
                (name, "worker", "tclfleet.fleet.worker_main:main", [str(path)], agents, k * pace_s))
            self.worker_site[name] = endpoints[0]
        entries = [e for prefix, es in by_prefix.items() for e in es]
        for prefix, es in by_prefix.items():
            self.sup.fork_many(es, prefix=list(prefix) or None)
        for name, _, _, _, agents, _ in entries:
            for a in agents:
                self.agent_proc[a] = name
            self.proc_agents[name] = list(agents)
            self.history.event("process_start", None, process=name, agents=agents)
        return [e[0] for e in entries]

    def start_agents(self) -> None:
        sc = self.sc
        ids = sc.agent_ids()
        edges = topology.make(sc.topology, sc.n, seed=sc.seed, k=int(sc.topo_opts["k"]),
                              chords=int(sc.topo_opts["chords"]), p=sc.topo_opts["p"])
        nb = topology.neighbours(sc.n, edges)
        for i, a in enumerate(ids):
            self.neighbours[a] = [ids[j] for j in nb[i]]
            self.agent_cfg[a] = self.agent_config(i, self.neighbours[a])
            self.agent_host[a] = sc.host_of(i)
        per = 1 if sc.hosting == "processes" else sc.agents_per_worker
        self._spawn([ids[k:k + per] for k in range(0, sc.n, per)], pace_s=sc.spawn_pace_s)

    def live_agents(self) -> list[str]:
        with self.observer.lock:
            return sorted(self.observer.live)

    def kill_agents(self, agents: list[str]) -> list[str]:
        procs = sorted({self.agent_proc[a] for a in agents if a in self.agent_proc})
        for name in procs:
            self.sup.kill(name)
            self.history.event("process_kill", None, process=name, agents=self.proc_agents.get(name, []))
        return procs

    def kill_workers(self, count: int, rng: np.random.Generator) -> list[str]:
        """Kill ``count`` live worker processes, honest ones (no hostile agent) while there are
        any: a dead honest host beside a compromised one is what the Byzantine checks judge."""
        alive = sorted(c.name for c in self.sup.by_role("worker") if c.alive())
        honest = [w for w in alive if not set(self.proc_agents.get(w, [])) & self.hostile]
        alive = honest or alive
        pick = [alive[i] for i in rng.choice(len(alive), min(count, len(alive)), replace=False)] if alive else []
        for name in pick:
            self.sup.kill(name)
            self.history.event("process_kill", None, process=name, agents=self.proc_agents.get(name, []))
        return pick

    def signal_agents(self, agents: list[str], stop: bool) -> list[str]:
        procs = sorted({self.agent_proc[a] for a in agents if a in self.agent_proc})
        for name in procs:
            self.sup.signal(name, signal.SIGSTOP if stop else signal.SIGCONT)
            self.history.event("process_stop" if stop else "process_cont", None, process=name,
                               agents=self.proc_agents.get(name, []))
        return procs

    def continue_processes(self, names: list[str]) -> None:
        for name in names:
            self.sup.signal(name, signal.SIGCONT)
            self.history.event("process_cont", None, process=name, agents=self.proc_agents.get(name, []))

    def respawn_agents(self, agents: list[str]) -> None:
        # a killed process took all its agents: bring back exactly what it hosted
        procs = sorted({self.agent_proc[a] for a in agents if a in self.agent_proc})
        for name in procs:
            c = self.sup.children.get(name)
            if c is not None and not c.alive():
                self._spawn([self.proc_agents[name]])

    def join_agents(self, count: int, rng: np.random.Generator) -> list[str]:
        live = self.live_agents()
        new = []
        for _ in range(count):
            i = self.next_index
            self.next_index += 1
            a = f"a{i}"
            nbrs = [live[j] for j in rng.choice(len(live), min(3, len(live)), replace=False)] if live else []
            self.neighbours[a] = nbrs
            self.agent_cfg[a] = self.agent_config(i, nbrs)
            self.agent_host[a] = self.sc.host_of(i)
            self.history.event("neighbours", a, nbrs=nbrs)
            for b in nbrs:  # links are symmetric: the new agent's neighbours must listen to it too
                self.neighbours[b] = sorted(set(self.neighbours.get(b, [])) | {a})
                self.send_ctl(keyexpr.agent_ctl(self.sc.fleet_id, b), "neighbours", nbrs=self.neighbours[b])
                self.history.event("neighbours", b, nbrs=self.neighbours[b])
            new.append(a)
        per = 1 if self.sc.hosting == "processes" else max(1, len(new))
        self._spawn([new[k:k + per] for k in range(0, len(new), per)], pace_s=self.sc.spawn_pace_s)
        return new

    # ------------------------------------------------------------------ control messages
    def send_ctl(self, key: str, op: str, **fields: Any) -> int:
        """Put one plain ctl frame; its seq is the harness's Unix time in ns, strictly increasing
        (agents accept a seq at most ``edge_agent.agent.CTL_SEQ_AHEAD_S`` ahead of their clock)."""
        self._ctl_seq = max(self._ctl_seq + 1, time.time_ns())
        frame = wire.encode_ctl(op, self._ctl_seq, **fields)
        for s in self.observer.sessions:   # emulated hosts: through every host's router, cut apart or not
            s.put(key, frame)
        return self._ctl_seq

    def publish_faults(self, spec: dict) -> int:
        seq = self.send_ctl(keyexpr.fleet_ctl(self.sc.fleet_id), "faults", faults=spec)
        self.history.event("faults_installed", None, spec=spec, seq=seq)
        return seq

    def confirm_wait_s(self) -> float:
        """How long the nemesis waits for every agent to report a fault spec: a few telemetry periods."""
        return max(5.0, 4.0 / self.sc.telemetry_hz + 2.0)

    def reported_faults_seq(self, agents: list[str]) -> dict[str, int]:
        """The seq of the fault spec each agent last reported in force (telemetry ``ctl_faults_seq``)."""
        with self.observer.lock:
            latest = {a: self.observer.latest.get(a) for a in agents}
        return {a: int(tm["cnt"].get("ctl_faults_seq", -1)) for a, tm in latest.items() if tm is not None}

    def turn_hostile(self, assign: dict[str, str]) -> None:
        """The Byzantine nemesis: each agent of ``assign`` runs its attack (``"honest"``: none) from
        now on, inside its own process (ctl ``op = "byzantine"`` on its own ctl key)."""
        for a, attack in assign.items():
            self.send_ctl(keyexpr.agent_ctl(self.sc.fleet_id, a), "byzantine", attack=attack)
            (self.hostile.discard if attack == "honest" else self.hostile.add)(a)

    def leaked_key_commands(self, count: int) -> dict[str, int]:
        """``count`` commands signed with the fleet's own key (as a leaked key would sign them)
        under a sequence number 10⁶ s in the future and an α no valid command carries; every agent
        must reject them as ``future`` and go on obeying the coordinator."""
        from edge_agent.envelope import seal
        from edge_agent.fleetkeys import load_key

        key = load_key(self.key_file)
        live = self.live_agents()
        now = time.time()
        body = {"epoch": self.epoch, "speedup": self.sc.speedup, "alpha": 2.345678, "mode": "sync",
                "n": max(1, len(live)), "slots": {a: 0 for a in live}}
        for i in range(count):
            raw = seal(key, {"kind": "cmd", "fleet": self.sc.fleet_id, "seq": int((now + 1e6) * 1e6) + i,
                             "issued": now, "expires": now + 60.0, "body": body})
            for s in self.observer.sessions:
                s.put(keyexpr.cmd_state(self.sc.fleet_id), raw)
        return {"leaked": count, "alpha": body["alpha"]}

    def forge_commands(self, count: int) -> dict[str, int]:
        """Put ``count`` forged commands (signed with a stranger's key under the fleet's kid, an α
        no valid command carries) and as many replays of the last valid command; returns
        ``{"forged": n, "replayed": m}``. Every live agent must reject each (``command_safety``)."""
        forger = CommandSigner(generate_key(self.key.alg, kid=self.key.kid), self.key.kid, self.sc.fleet_id)
        live = self.live_agents()
        body = {"epoch": self.epoch, "speedup": self.sc.speedup, "alpha": 1.234567, "mode": "sync",
                "n": max(1, len(live)), "slots": {a: 0 for a in live}}
        key = keyexpr.cmd_state(self.sc.fleet_id)
        sent = {"forged": 0, "replayed": 0}
        started = time.time()   # the burst's time: a report sent during the burst already counts some rejections
        for _ in range(count):   # through every host's router (emulated hosts): cut apart or not, all hear it
            forged = forger.sign(body, ttl=30.0)
            for s in self.observer.sessions:
                s.put(key, forged)
            sent["forged"] += 1
            if self.observer.last_valid is not None:
                for s in self.observer.sessions:
                    s.put(key, self.observer.last_valid)  # a replay
                sent["replayed"] += 1
        self.history.event("forged", None, ts=started, sent=sent["forged"] + sent["replayed"], alpha=body["alpha"],
                           mode=body["mode"], **sent)
        return sent

    # ------------------------------------------------------------------ the run
    def wait_live(self, n: int, timeout: float) -> bool:
        """True once ``n`` agents are live, False after ``timeout`` s; a bar shows agents live of
        ``n``, the rate they come up and the ETA."""
        from tclfleet.progress import bar

        end = time.monotonic() + timeout
        with bar(n, "spawn", unit="agent", enabled=self.progress, leave=False) as pb:
            while True:
                k = len(self.observer.live)
                if k > pb.n:                   # tqdm's rate and ETA need increments; a leave does not undo one
                    pb.update(min(k, n) - pb.n)
                if k >= n:
                    return True
                if time.monotonic() >= end:
                    log.warning("%d of %d agents live after %.0f s", k, n, timeout)
                    return False
                time.sleep(0.1)

    def start_metrics(self) -> None:
        """The OpenMetrics exporter over the observer's intake: commands sent = the valid commands
        the observer verified; signal frames and telemetry (the metered live score) seen through a
        history tap."""
        from coordinator.openmetrics import FleetCollector, RecordTap, serve

        # a bin is metered once every agent has reported past it: three telemetry periods of fleet time
        tap = RecordTap(speedup=self.sc.speedup, epoch=self.epoch,
                        margin_s=max(30.0, 3 * self.sc.speedup / self.sc.telemetry_hz))
        self.history.taps.append(tap)
        try:
            self.exporter = serve(FleetCollector(self.observer.intake, commands=lambda: tap.commands, tap=tap),
                                  self.metrics_port, "127.0.0.1")
        except OSError as e:   # a port in use is the caller's choice gone wrong: exit 2 naming the flag
            from tclbase.errors import UsageError

            raise UsageError(f"--metrics-port {self.metrics_port}: {e}") from None
        self.metrics_url = self.exporter.url
        self.history.event("metrics_up", None, url=self.metrics_url)
        log.info("metrics on %s", self.metrics_url, extra={"url": self.metrics_url})
        if self.progress:
            print(f"metrics: {self.metrics_url}", file=sys.stderr, flush=True)

    def execute(self) -> dict[str, Any]:
        sc = self.sc
        if sc.hosts is not None:
            self.start_hosts()
        self.start_router()
        # the observer verifies what the agents verify: the fleet key and the key a rotation moves to
        ring = self.key if self.next_key_file is None else [self.key, load_key(self.next_key_file)]
        if self.net is not None:
            self.observer = Observer(sc.fleet_id, [], self.history, ring,
                                     host_endpoints=[[self.host_socket(i)] for i in range(sc.hosts["count"])],
                                     host_of=self.agent_host).start()
        else:
            self.observer = Observer(sc.fleet_id, [self.endpoint], self.history, ring).start()
        if self.metrics_port is not None:
            self.start_metrics()
        t_spawn = time.time()
        log.info("spawning %d agents (%s hosting)", sc.n, sc.hosting, extra={"agents": sc.n, "hosting": sc.hosting})
        self.start_agents()
        # each agent process imports numpy and zenoh (~0.3 s of CPU): allow for it on small machines
        up = self.wait_live(sc.n, timeout=60 + (0.5 if sc.hosting == "processes" else 0.05) * sc.n)
        spawn_s = time.time() - t_spawn
        self.history.event("fleet_up", None, live=len(self.observer.live), spawn_s=spawn_s)
        log.info("fleet up: %d live in %.1f s", len(self.observer.live), spawn_s,
                 extra={"live": len(self.observer.live), "spawn_s": round(spawn_s, 3)})
        if not up:
            raise RuntimeError(f"only {len(self.observer.live)} of {sc.n} agents came up in time")
        self.t0 = time.time()
        res_up = self.sup.resources()   # steady-state costs are end minus this
        self.history.meta("t0", self.t0)
        self.history.meta("scenario", sc.source)
        self.history.meta("agents", self.agent_cfg)
        if self.net is not None:
            self.history.meta("hosts", {"agents": self.agent_host, "count": sc.hosts["count"],
                                        "addrs": [self.net.addr(i) for i in range(sc.hosts["count"])],
                                        "transport": sc.hosts["transport"]})
        self.start_coordinator()
        schedule = list(sc.nemesis)
        if "command_safety" in sc.enabled_checkers and not any(f.fault == "forge" for f in schedule):
            # the checker requires every live agent to reject forged and replayed commands: send some
            from .scenario import Fault
            schedule.append(Fault(min(sc.duration_s / 2, max(sc.duration_s - 5.0, 0.0)), "forge", {"count": 1}))
        nem = Nemesis(self, schedule, sc.seed).start()
        bar = None
        if self.progress:
            from tqdm import tqdm
            bar = tqdm(total=int(sc.duration_s), desc=f"fleet {sc.name}", unit="s", disable=None,
                       bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} s {postfix}", file=sys.stderr)
        shown = 0
        try:
            while self.t_run() < sc.duration_s:
                time.sleep(0.25)
                if bar is not None:
                    el = int(min(self.t_run(), sc.duration_s))
                    bar.update(el - shown)
                    shown = el
                    lat = self.observer.intake.live_frames()
                    if lat:
                        p = sum(tm["P"] for tm in lat)
                        modes = {tm["mode"] for tm in lat}
                        bar.set_postfix_str(f"live {len(lat)}  P_agg {p:.0f} kW  mode {'/'.join(sorted(modes))}")
        finally:
            if bar is not None:
                bar.close()
            nem.stop()
        info = {"spawn_s": spawn_s, "nemesis_errors": nem.errors, "resources": self.sup.resources(),
                "resources_at_up": res_up, "observer_counters": dict(self.observer.counters),
                "observer_inbox": self.observer.inbox_stats(), "history_shed": self.history.shed,
                "valid_alphas": sorted(self.observer.valid_alphas), "endpoint": self.endpoint,
                "sites": self.site_endpoints, "worker_site": self.worker_site,
                "hosts": None if self.net is None else {"tag": self.net.tag if hasattr(self.net, "tag") else None,
                                                        "namespaces": self.net.names(),
                                                        "agents_per_host": {h: sum(1 for x in self.agent_host.values()
                                                                                   if x == h)
                                                                            for h in range(sc.hosts["count"])}}}
        return info

    def close(self) -> None:
        if self.exporter is not None:
            self.exporter.close()
            self.exporter = None
        for c in self.sup.by_role("worker"):
            if c.stopped:
                self.sup.signal(c.name, signal.SIGCONT)
        self.sup.shutdown(timeout=10.0)
        if hasattr(self, "observer"):
            self.observer.stop()
        if self.net is not None:
            import shutil

            self.net.close()
            shutil.rmtree(self.sock_dir, ignore_errors=True)
            self.history.event("hosts_down", None)
        self.history.close()
        logging.getLogger().removeHandler(self._log_handler)
        logging.getLogger().setLevel(self._root_level)
        self._log_handler.close()


def run_fleet(sc: FleetScenario, out: Path, progress: bool = True, overwrite: bool = False,
              dashboard: dict[str, Any] | None = None, metrics_port: int | None = None) -> tuple[bool, Path]:
    """Run a scenario into run folder ``out``; returns ``(all checkers passed, out)``.

    ``dashboard``: serve the live dashboard of the run (``{"host", "port", "linger_s", "on_url"}``;
    ``on_url(url, run_folder)`` is called once it listens, with the folder the run writes into),
    fed by the history as it is written; the checkers' verdicts appear on it, and it stays up
    ``linger_s`` seconds after the report. ``metrics_port``: OpenMetrics of the run on that port."""
    from tclbase.runfolder import atomic_dir, write_json

    from .checkers import run_checkers
    from .report import write_report

    with atomic_dir(out, overwrite=overwrite) as tmp:
        run = FleetRun(sc, tmp, progress=progress, metrics_port=metrics_port)
        server = _start_dashboard(run, sc, tmp, dashboard) if dashboard is not None else None
        try:
            try:
                info = run.execute()
            finally:
                run.close()
            write_json(tmp / "run.json", info)
            verdicts = run_checkers(tmp / HISTORY_FILE, sc, progress=progress)
            ok = all(v.passed for v in verdicts)
            if server is not None:
                server.board.verdicts(verdicts)
            write_report(tmp, sc, verdicts, info, progress=progress)
            if server is not None and dashboard.get("linger_s"):
                time.sleep(float(dashboard["linger_s"]))
        finally:
            if server is not None:
                server.stop()
    return ok, out


def _start_dashboard(run: FleetRun, sc: FleetScenario, folder: Path, opts: dict[str, Any]):
    """The live dashboard of ``run``: a board tapping its history, served until the run ends."""
    from tclfleet.dashboard.board import Board
    from tclfleet.dashboard.server import DashboardServer

    board = Board(sc.fleet_id, agents=sc.agent_ids(), title=sc.name)
    run.history.taps.append(board.feed)
    server = DashboardServer(board, opts.get("host", "127.0.0.1"), int(opts.get("port", 0)),
                             info={"run_folder": str(folder), "scenario": sc.name}).start()
    on_url = opts.get("on_url")
    if on_url is not None:
        on_url(server.url, folder)
    return server
