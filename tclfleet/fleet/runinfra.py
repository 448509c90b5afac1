"""The fleet's infrastructure during a run: its Zenoh routers (one, a few linked "sites", or one per
emulated host), the emulated hosts themselves (:mod:`tclfleet.fleet.netns`) and the coordinator;
started, killed and restarted as the run and its nemesis ask (:class:`InfraControl`, part of
:class:`tclfleet.fleet.run.FleetRun`)."""

from __future__ import annotations

import json
import signal
import time
from pathlib import Path
from typing import Any

from edge_agent.fleetkeys import load_key

from .priority import INFRA_NICE
from .procs import free_port, wait_port
from .runsetup import coordinator_spec, write_spec


class InfraControl:
    """Routers, emulated hosts and the coordinator of a :class:`~tclfleet.fleet.run.FleetRun`, on the
    run's state: ``sc``, ``out``, ``sup`` (the supervisor), ``history``, ``keys``,
    ``signing_key_file``, ``endpoint``, ``port``, ``site_ports``, ``site_endpoints``, ``net``,
    ``host_procs``, ``agent_host``, ``proc_agents``, ``epoch``, ``t0``."""

    def start_hosts(self) -> None:
        """``[hosts]``: K network namespaces joined by a bridge (tclfleet.fleet.netns), named after
        the run; each gets its own router, its workers, and (host 0) the coordinator."""
        import hashlib
        import tempfile

        from .netfaults import TestNet

        k = self.sc.hosts.count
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
        return [f"tcp/{a}:7447"] + ([f"udp/{a}:7447"] if self.sc.hosts.transport == "udp" else [])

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
        links = ["--max-links", "2"] if self.sc.hosts.transport == "udp" else []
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
            for i in range(self.sc.hosts.count):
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
        """The emulated hosts (``tclfleet.fleet.netfaults.TestNet``), or ``None`` without ``[hosts]``."""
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


    def start_coordinator(self) -> None:
        spec = coordinator_spec(self.sc, self.endpoint, self.signing_key_file, self.epoch, self.t0, self.out)
        path = write_spec(self.out, "coordinator", spec)
        self.sup.python("coordinator", "coordinator", "tclfleet.fleet.coord_main", str(path),
                        prefix=self.net.exec_prefix(0) if self.net is not None else None)
        if self.net is not None:
            self.host_procs.setdefault(0, []).append("coordinator")
        self.history.event("process_start", None, process="coordinator")

    def rotate_key(self) -> dict[str, str]:
        """The key rotation (nemesis ``rotate_key``): the coordinator's spec names the next key
        (a restarted coordinator keeps it) and SIGHUP makes the running one sign with it from now
        on; every agent was provisioned with its public half. Returns ``{"from", "to"}`` key ids."""
        if self.keys.next_key_file is None:
            raise RuntimeError("rotate_key: no next key provisioned")
        path = self.out / "specs" / "coordinator.json"
        spec = json.loads(path.read_text())
        old = load_key(spec["key_file"]).kid
        self.signing_key_file = self.keys.next_key_file     # a restarted coordinator starts on it too
        spec["key_file"] = str(self.signing_key_file)
        path.write_text(json.dumps(spec))
        self.sup.signal("coordinator", signal.SIGHUP)
        return {"from": old, "to": load_key(self.signing_key_file).kid}

    def kill_coordinator(self) -> None:
        self.sup.kill("coordinator")
        self.history.event("process_kill", None, process="coordinator")

