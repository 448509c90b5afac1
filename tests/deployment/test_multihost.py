"""Two routers (hub, site) linked router-to-router over mutual TLS, each enforcing its own
clients' ACL: agents on both hosts gossip with each other, the real coordinator on the hub
commands both, and an attacker on the site cannot reach the hub's agents with a fake command."""

from __future__ import annotations

import time

from helpers.zenoh_net import free_port

from coordinator.service import Coordinator
from coordinator.service_config import CoordinatorConfig
from edge_agent.config import AgentConfig
from edge_agent.fleetkeys import generate_key, save_key
from edge_agent.worker import Worker
from tclbase import keyexpr
from tclbase.zsession import zenoh_config
from tclfleet.deploy import zconf
from tclfleet.deploy.install import Bundle, init_bundle, install

from .conftest import start_router, stop, wait_for

F = "multi"


def test_two_routers(tmp_path):
    ph, ps = free_port(), free_port()
    ro = zconf.Roster(fleet=F, routers=[zconf.RouterSpec("hub", "127.0.0.1", ph, listen=f"tls/127.0.0.1:{ph}"),
                                        zconf.RouterSpec("site", "localhost", ps, listen=f"tls/127.0.0.1:{ps}",
                                                         connect=["hub"])],
                      principals=[zconf.Principal("agent", "a0"), zconf.Principal("agent", "a1", router="site"),
                                  zconf.Principal("agent", "x", router="site"),
                                  zconf.Principal("coordinator", "coordinator")])
    init_bundle(tmp_path / "b", ro)
    b = Bundle.load(tmp_path / "b")
    key = generate_key("ed25519", kid="k")
    save_key(key, tmp_path / "cmd.key")
    root = tmp_path / "root"
    for r in ("hub", "site"):
        install(b, "router", r, root=root)
    for a in ("a0", "a1", "x"):
        install(b, "agent", a, root=root, command_key=tmp_path / "cmd.key")
    install(b, "coordinator", F, root=root, command_key=tmp_path / "cmd.key")
    etc = root / "etc/tclfleet"
    routers = [start_router(etc / "zenoh/router-hub.json5"), start_router(etc / "zenoh/router-site.json5")]
    workers = []
    coord = None
    try:
        ags = []
        for a, n in (("a0", "a1"), ("a1", "a0")):
            w = Worker(lambda a=a: zenoh_config(etc / f"zenoh/agent-{a}.json5"), session_mode="per_agent").start()
            workers.append(w)
            ags.append(w.add_agent(AgentConfig(id=a, fleet=F, neighbours=[n], f=0.003 if a == "a0" else 0.0032,
                                               d=0.45, command_key_file=str(etc / "keys/command.key.pub"))))
        assert wait_for(lambda: all(len(a.live) == 1 for a in ags), 10.0), [a.live for a in ags]
        assert wait_for(lambda: all(abs(a.estimate - 0.0031) < 1e-6 for a in ags), 10.0), [a.estimate for a in ags]
        coord = Coordinator(CoordinatorConfig(fleet=F, key=str(etc / "keys/command.key"), mode="desync", speedup=10.0,
                                              ttl_s=30.0, resign_every_s=1.0),
                            lambda: zenoh_config(etc / "zenoh/coordinator.json5")).start()
        assert wait_for(lambda: all(a.counters.get("cmd_applied", 0) >= 1 for a in ags), 10.0), \
            [a.counters for a in ags]
        assert wait_for(lambda: coord.view.live >= {"a0", "a1"} and set(coord.view.latest) >= {"a0", "a1"}, 10.0)
        assert all(a.mode == "desync" for a in ags)
        # an authenticated attacker on the site host: its fake command never leaves its router
        xs = __import__("zenoh").open(zenoh_config(etc / "zenoh/agent-x.json5"))
        try:
            for _ in range(5):
                xs.put(keyexpr.cmd_state(F), b"\x80")     # would be counted as cmd_rejected_unsigned if delivered
            time.sleep(1.5)
        finally:
            xs.close()
        rejected = [{k: v for k, v in a.counters.items() if k.startswith("cmd_rejected_") and k != "cmd_rejected_replayed"}
                    for a in ags]
        assert rejected == [{}, {}], rejected
    finally:
        if coord is not None:
            coord.stop()
        for w in workers:
            w.stop()
        for r in routers:
            stop(r)
