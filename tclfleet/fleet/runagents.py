"""The agents during a fleet run: their worker processes (spawned in paced batches, killed, stopped,
continued, respawned, joined), and what the harness sends them besides the coordinator: ctl frames
(fault specs, neighbour lists, Byzantine attacks) and the forged, replayed and leaked-key commands
the nemesis injects (:class:`AgentControl`, part of :class:`tclfleet.fleet.run.FleetRun`)."""

from __future__ import annotations

import logging
import signal
import time
from typing import Any

import numpy as np

from edge_agent import wire
from edge_agent.envelope import CommandSigner
from edge_agent.fleetkeys import generate_key
from tclbase import keyexpr, topology

from .runsetup import agent_config, worker_spec, write_spec

log = logging.getLogger("tclfleet.fleet.runagents")
WORKER_TARGET = "tclfleet.fleet.worker_main:main"


class AgentControl:
    """The agents of a :class:`~tclfleet.fleet.run.FleetRun`, on the run's state: ``sc``, ``out``,
    ``sup`` (the supervisor), ``history``, ``observer``, ``keys``, ``epoch``, ``net``,
    ``agent_host``, ``host_procs``, ``site_endpoints``, ``agent_cfg``, ``neighbours``,
    ``agent_proc``, ``proc_agents``, ``worker_site``, ``hostile``, ``next_index``."""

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
            target, extra = self.worker_entry(name, agents)
            spec = worker_spec(sc, name, endpoints, [self.agent_cfg[a] for a in agents])
            spec.update(extra)
            path = self.out / "specs" / f"{name}.json"
            if sc.transport == "host":
                # its grant: the ids this worker may speak for, signed with the fleet key (the
                # worker holds the public half only: it cannot grant itself more)
                from edge_agent.grants import sign_grant

                gpath = path.with_suffix(".grant")
                path.parent.mkdir(exist_ok=True)
                gpath.write_bytes(sign_grant(self.keys.key, sc.fleet_id, name, agents))
                spec.update(host_grant_file=str(gpath), grant_key_file=str(self.keys.pub_file),
                            # verified by the others; defences off: the transport as it was
                            verify_grants=sc.defences.enabled)
            write_spec(self.out, name, spec)
            by_prefix.setdefault(prefix, []).append(
                (name, "worker", target, [str(path)], agents, k * pace_s))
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

    def worker_entry(self, name: str, agents: list[str]) -> tuple[str, dict[str, Any]]:
        """The hook for how worker ``name`` hosts ``agents``: its entry point and what its spec
        carries besides :func:`~tclfleet.fleet.runsetup.worker_spec`'s. Device hosting
        (``[fleet] io = "mock_devices"``, :func:`tclfleet.fleet.devices.worker_entry`) also gives
        the agents' configurations their ``[io]`` tables."""
        if self.sc.io == "mock_devices":
            from .devices import worker_entry

            return worker_entry(self, name, agents)
        return WORKER_TARGET, {}

    def end_agents(self) -> None:
        """Called when the run ends, before the supervisor stops every process: device workers are
        stopped first, each given the time to write its rooms' record, which goes into the history
        (:func:`tclfleet.fleet.devices.stop_workers`)."""
        if self.sc.io == "mock_devices":
            from .devices import stop_workers

            try:
                stop_workers(self)
            except Exception:      # whatever went wrong here, the supervisor's shutdown must follow
                log.exception("device workers: their rooms' records were not collected")

    def start_agents(self) -> None:
        sc = self.sc
        ids = sc.agent_ids()
        edges = topology.make(sc.topology, sc.n, seed=sc.seed, k=int(sc.topo_opts["k"]),
                              chords=int(sc.topo_opts["chords"]), p=sc.topo_opts["p"])
        nb = topology.neighbours(sc.n, edges)
        for i, a in enumerate(ids):
            self.neighbours[a] = [ids[j] for j in nb[i]]
            self.agent_cfg[a] = agent_config(sc, i, self.neighbours[a], self.epoch, self.keys)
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
            self.agent_cfg[a] = agent_config(self.sc, i, nbrs, self.epoch, self.keys)
            self.agent_host[a] = self.sc.host_of(i)
            self.history.event("neighbours", a, nbrs=nbrs)
            for b in nbrs:  # links are symmetric: the new agent's neighbours must listen to it too
                self.neighbours[b] = sorted(set(self.neighbours.get(b, [])) | {a})
                self.send_ctl(keyexpr.agent_ctl(self.sc.fleet_id, b), "neighbours", nbrs=self.neighbours[b])
                self.history.event("neighbours", b, nbrs=self.neighbours[b])
            new.append(a)
        per = 1 if self.sc.hosting == "processes" else max(1, len(new))
        if self.sc.io == "mock_devices":   # a device worker's pins: at most agents_per_worker (<= 26)
            per = min(per, self.sc.agents_per_worker)
        self._spawn([new[k:k + per] for k in range(0, len(new), per)], pace_s=self.sc.spawn_pace_s)
        return new


    def send_ctl(self, key: str, op: str, **fields: Any) -> int:
        """Put one plain ctl frame; its seq is the harness's Unix time in ns, strictly increasing
        (agents accept a seq at most ``edge_agent.agent_intake.CTL_SEQ_AHEAD_S`` ahead of their clock)."""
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

        key = self.keys.key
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
        key = self.keys.key
        forger = CommandSigner(generate_key(key.alg, kid=key.kid), key.kid, self.sc.fleet_id)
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

