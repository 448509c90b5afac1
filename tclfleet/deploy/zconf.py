"""Zenoh JSON5 configurations of a secured fleet: routers, agents, workers, coordinator, harness.

The key expressions come from :mod:`tclbase.keyexpr` (the one place they are defined); this module
only decides **who may do what on them** and writes it as Zenoh 1.x ``access_control`` rules.

Principals (one Zenoh username each, and with mutual TLS the same name as certificate CN):

==================  =====================  =========================================================
principal           username / cert CN     may (ingress = what the router accepts from it)
==================  =====================  =========================================================
agent ``<id>``      ``agent-<id>``         put its own ``gossip``, ``telemetry``, ``hello``; hold its
                                           own liveliness token; subscribe to ``agent/*/gossip``, its
                                           own ``ctl``, the fleet ``ctl`` and ``cmd/state``; query
                                           ``cmd/current``; watch ``alive/*``
worker ``<name>``   ``worker-<name>``      the union of the agent rights of the ids it hosts
  on the host       ``worker-<name>``      put ``host/<name>/gossip`` and ``host/<name>/roster``,
  transport                                serve that roster, hold ``host/<name>/alive`` and its ids'
                                           tokens, put its ids' telemetry and hello; subscribe to
                                           ``host/*/gossip``, ``host/*/roster``, ``agent/*/ctl``, the
                                           fleet ``ctl`` and ``cmd/state``; query ``host/*/roster``
                                           and ``cmd/current``; watch ``alive/*``, ``host/*/alive``.
                                           Its agents' gossip is authenticated per worker: one agent
                                           of it can speak for another of the same worker, never for
                                           an agent elsewhere
bridge ``<pfx>``    ``bridge-<pfx>``       the same for the Uno's agents ``<pfx>0`` … ``<pfx>3``
coordinator         ``coordinator``        the only one that may put ``cmd/state`` and serve
                                           ``cmd/current`` and ``coord/request``; subscribe to
                                           telemetry, hello, ``alive/*``
gateway ``<name>``  ``gateway-<name>``     the MQTT gateway: subscribe to telemetry, hello, watch
                                           ``alive/*``; query ``coord/request`` (signed operator
                                           requests; it can put nothing)
harness             ``harness``            put ``ctl`` (fault injection, neighbour lists) — test
                                           rigs only: leave it out of production rosters
router ``<name>``   ``router-<name>``      everything under ``tclfleet/<fleet>/**`` (routers are
                                           trusted infrastructure; each enforces its own clients)
==================  =====================  =========================================================

Everything else is denied (``default_permission: "deny"``): a frame on a key a principal may not
use is dropped by the router and never reaches anyone. Egress rules restrict what the router
*sends* to a principal the same way, so a wildcard subscription does not widen what it receives.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from tclbase import keyexpr
from tclbase.zsession import ZENOH_MAX_MESSAGE_BYTES

ROLES = ("agent", "worker", "bridge", "coordinator", "harness", "router", "gateway")
DEFAULT_PORT = 7447
LIVELINESS = ("liveliness_token",)
LV_WATCH = ("declare_liveliness_subscriber", "liveliness_query")


class RosterError(ValueError):
    """Invalid fleet roster (message names the field)."""


@dataclass
class RouterSpec:
    name: str
    host: str                     # name or address clients and other routers use (in its cert SAN)
    port: int = DEFAULT_PORT
    listen: str = ""              # default: tls/0.0.0.0:<port>
    connect: list[str] = field(default_factory=list)   # names of routers this one connects to

    @property
    def endpoint(self) -> str:
        return f"tls/{self.host}:{self.port}"


@dataclass
class Principal:
    role: str
    name: str                     # agent id, worker name, router name; "coordinator" / "harness"
    agents: list[str] = field(default_factory=list)    # ids it acts for (agent: [name]; worker: hosted ids)
    router: str = ""              # the router it connects to (clients)
    transport: str = "agent"      # a worker's: "agent" (per-agent keys) or "host" (edge_agent.host_transport)

    @property
    def user(self) -> str:
        return self.name if self.role in ("coordinator", "harness") else f"{self.role}-{self.name}"


@dataclass
class Roster:
    fleet: str
    routers: list[RouterSpec]
    principals: list[Principal]
    mtls: bool = True
    max_sessions: int = 4000
    lease_ms: int = 3000

    def __post_init__(self) -> None:
        try:
            keyexpr.check_name(self.fleet, "fleet name")
            for r in self.routers:
                keyexpr.check_name(r.name, "router name")
            for p in self.principals:
                keyexpr.check_name(p.name, f"{p.role} name")
                for a in p.agents:
                    keyexpr.check_name(a, "agent id")
        except ValueError as e:
            raise RosterError(str(e)) from None
        if not self.routers:
            raise RosterError("a roster needs at least one router")
        names = [r.name for r in self.routers]
        if len(set(names)) != len(names):
            raise RosterError("duplicate router names")
        for r in self.routers:
            for c in r.connect:
                if c not in names or c == r.name:
                    raise RosterError(f"router {r.name!r} connects to unknown router {c!r}")
            if not 0 < r.port < 65536:
                raise RosterError(f"router {r.name!r}: port {r.port} out of range")
        if len(self.routers) > 1 and not self.mtls:
            raise RosterError("router-to-router links need mutual TLS (both ends must authenticate): drop --no-mtls")
        users = [p.user for p in self.principals]
        if len(set(users)) != len(users):
            raise RosterError(f"duplicate principals: {sorted({u for u in users if users.count(u) > 1})}")
        owner: dict[str, str] = {}
        for p in self.principals:
            if p.role not in ROLES or p.role == "router":
                raise RosterError(f"unknown client role {p.role!r}")
            if p.role == "agent" and p.agents != [p.name]:
                p.agents = [p.name]
            if p.role in ("worker", "bridge") and not p.agents:
                raise RosterError(f"worker {p.name!r} hosts no agents")
            if p.transport not in ("agent", "host") or (p.transport == "host" and p.role != "worker"):
                raise RosterError(f"{p.user}: transport {p.transport!r} (only a worker may use 'host')")
            for a in p.agents:
                if a in owner:
                    raise RosterError(f"agent {a!r} belongs to both {owner[a]} and {p.user}")
                owner[a] = p.user
            if not p.router:
                p.router = self.routers[0].name
            if p.router not in names:
                raise RosterError(f"{p.user}: unknown router {p.router!r}")

    def router(self, name: str) -> RouterSpec:
        for r in self.routers:
            if r.name == name:
                return r
        raise RosterError(f"unknown router {name!r}")

    def principal(self, user: str) -> Principal:
        for p in self.principals:
            if p.user == user:
                return p
        raise RosterError(f"unknown principal {user!r}")

    def users(self) -> list[str]:
        """Every username a router's dictionary holds: the clients and the routers."""
        return [p.user for p in self.principals] + [f"router-{r.name}" for r in self.routers]

    # ------------------------------------------------------------------------------- files
    def to_dict(self) -> dict:
        return {"fleet": self.fleet, "mtls": self.mtls, "max_sessions": self.max_sessions, "lease_ms": self.lease_ms,
                "routers": [vars(r) for r in self.routers],
                "principals": [vars(p) for p in self.principals]}

    @classmethod
    def from_dict(cls, d: dict) -> Roster:
        try:
            return cls(fleet=d["fleet"], mtls=bool(d.get("mtls", True)), max_sessions=int(d.get("max_sessions", 4000)),
                       lease_ms=int(d.get("lease_ms", 3000)),
                       routers=[RouterSpec(**r) for r in d["routers"]],
                       principals=[Principal(**p) for p in d["principals"]])
        except (KeyError, TypeError) as e:
            raise RosterError(f"roster: {e}") from None


# ------------------------------------------------------------------------------------ ACL

def _rule(rid: str, messages: list[str] | tuple[str, ...], flow: str, kes: list[str]) -> dict:
    return {"id": rid, "messages": list(messages), "flows": [flow], "permission": "allow",
            "key_exprs": list(dict.fromkeys(kes))}


def _decl(fleet: str, u: str) -> dict:
    """Egress subscriber/queryable *declarations* (metadata, no data) within the fleet.

    Measured with eclipse-zenoh 1.10: a client with a declared publisher sends nothing (not even
    ``session.put`` on that key) unless the router forwards it the declarations of matching
    subscribers, and a subscriber on ``agent/*/gossip`` reaches the publisher of
    ``agent/a0/gossip`` only if the egress rule covers the wildcard itself, not just the
    publisher's key. Declarations reveal who listens to what within the fleet, never payloads."""
    return _rule(f"{u}/rx-decl", ["declare_subscriber", "declare_queryable"], "egress", [f"{keyexpr.ROOT}/{fleet}/**"])


def _client(F: str, u: str, pub: list[str], sub: list[str], ingress: tuple[dict, ...] = (),
            egress: tuple[dict, ...] = ()) -> list[dict]:
    """What every client may do, besides its own ``ingress`` / ``egress`` rules: put/delete on
    ``pub``, subscribe to ``sub`` and receive its data, watch the liveliness tokens, and get the
    declarations its publishers need (see :func:`_decl`)."""
    # a principal that may put nothing (the gateway) gets no put rule: Zenoh refuses an empty key list
    return [*([_rule(f"{u}/pub", ["put", "delete"], "ingress", pub)] if pub else []),
            _rule(f"{u}/sub", ["declare_subscriber"], "ingress", sub),
            *ingress,
            _rule(f"{u}/watch", LV_WATCH, "ingress", [keyexpr.alive_all(F)]),
            _rule(f"{u}/rx", ["put", "delete"], "egress", sub),
            *egress,
            _rule(f"{u}/rx-token", LIVELINESS, "egress", [keyexpr.alive_all(F)]),
            _decl(F, u)]


def client_rules(fleet: str, p: Principal) -> list[dict]:
    """The allow rules of one client principal (ids prefixed with its username)."""
    F, u, ids = fleet, p.user, p.agents
    if p.role == "worker" and p.transport == "host":
        h = p.name
        own_pub = [keyexpr.host_gossip(F, h), keyexpr.host_roster(F, h), *(k for i in ids for k in (keyexpr.telemetry(F, i),
                                                                                               keyexpr.hello(F, i)))]
        sub = [keyexpr.host_gossip(F, "*"), keyexpr.host_roster(F, "*"), keyexpr.agent_ctl(F, "*"), keyexpr.fleet_ctl(F),
               keyexpr.cmd_state(F)]
        return _client(F, u, own_pub, sub,
                       ingress=(_rule(f"{u}/get", ["query"], "ingress", [keyexpr.cmd_current(F), keyexpr.host_roster(F, "*")]),
                                _rule(f"{u}/token", LIVELINESS, "ingress",
                                      [keyexpr.host_alive(F, h), *(keyexpr.alive(F, i) for i in ids)]),
                                _rule(f"{u}/serve", ["declare_queryable", "reply"], "ingress", [keyexpr.host_roster(F, h)]),
                                _rule(f"{u}/watch-hosts", LV_WATCH, "ingress", [keyexpr.host_alive(F, "*")])),
                       egress=(_rule(f"{u}/rx-reply", ["reply"], "egress", [keyexpr.cmd_current(F), keyexpr.host_roster(F, "*")]),
                               _rule(f"{u}/rx-query", ["query"], "egress", [keyexpr.host_roster(F, h)]),
                               _rule(f"{u}/rx-host-token", LIVELINESS, "egress", [keyexpr.host_alive(F, "*")])))
    if p.role in ("agent", "worker", "bridge"):
        own_pub = [k for i in ids for k in (keyexpr.gossip(F, i), keyexpr.telemetry(F, i), keyexpr.hello(F, i))]
        sub = [keyexpr.gossip(F, "*"), keyexpr.fleet_ctl(F), keyexpr.cmd_state(F), *(keyexpr.agent_ctl(F, i) for i in ids)]
        # it may also query the current command and hold its own tokens; it receives the replies
        return _client(F, u, own_pub, sub,
                       ingress=(_rule(f"{u}/get", ["query"], "ingress", [keyexpr.cmd_current(F)]),
                                _rule(f"{u}/token", LIVELINESS, "ingress", [keyexpr.alive(F, i) for i in ids])),
                       egress=(_rule(f"{u}/rx-reply", ["reply"], "egress", [keyexpr.cmd_current(F)]),))
    if p.role == "coordinator":
        # it alone publishes commands, serves the current one to joiners and takes operator requests
        served = [keyexpr.cmd_current(F), keyexpr.coord_request(F)]
        return _client(F, u, [keyexpr.cmd_state(F)], [keyexpr.telemetry_all(F), keyexpr.hello(F, "*")],
                       ingress=(_rule(f"{u}/serve", ["declare_queryable", "reply"], "ingress", served),),
                       egress=(_rule(f"{u}/rx-query", ["query"], "egress", served),))
    if p.role == "gateway":
        # reads the fleet like the coordinator; its only way in is a signed request the coordinator judges
        return _client(F, u, [], [keyexpr.telemetry_all(F), keyexpr.hello(F, "*")],
                       ingress=(_rule(f"{u}/ask", ["query"], "ingress", [keyexpr.coord_request(F)]),),
                       egress=(_rule(f"{u}/rx-reply", ["reply"], "egress", [keyexpr.coord_request(F)]),))
    if p.role == "harness":
        return _client(F, u, [keyexpr.fleet_ctl(F), keyexpr.agent_ctl(F, "*")], [keyexpr.telemetry_all(F), keyexpr.hello(F, "*")])
    return []


ALL_MESSAGES = ["put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
                *LIVELINESS, *LV_WATCH]


def access_control(roster: Roster, router: RouterSpec) -> dict:
    """The ``access_control`` block of one router: default deny, one subject per principal.

    A subject names the username and (with mutual TLS) the certificate CN: both must match, so a
    stolen password without the device's private key (or the reverse) is not enough. Only the
    clients homed on this router get a subject here; other routers get the router rule."""
    F = roster.fleet
    rules: list[dict] = []
    subjects: list[dict] = []
    policies: list[dict] = []
    for p in roster.principals:
        if p.router != router.name:
            continue
        rs = client_rules(F, p)
        rules += rs
        subj: dict = {"id": p.user, "usernames": [p.user]}
        if roster.mtls:
            subj["cert_common_names"] = [p.user]
        subjects.append(subj)
        policies.append({"id": p.user, "rules": [x["id"] for x in rs], "subjects": [p.user]})
    peers = [r for r in roster.routers if r.name != router.name and (r.name in router.connect or router.name in r.connect)]
    if peers:
        fleet_all = [f"{keyexpr.ROOT}/{F}/**"]
        rules += [_rule("routers/in", ALL_MESSAGES, "ingress", fleet_all),
                  _rule("routers/out", ALL_MESSAGES, "egress", fleet_all)]
        # the router that opened the link authenticated with its username; the one that accepted
        # it is known only by its certificate: match routers by CN (mutual TLS is mandatory here)
        subjects.append({"id": "routers", "cert_common_names": [f"router-{r.name}" for r in peers]})
        policies.append({"id": "routers", "rules": ["routers/in", "routers/out"], "subjects": ["routers"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


# ----------------------------------------------------------------------------- configs

@dataclass(frozen=True)
class Paths:
    """Where an installed host keeps its files (absolute paths written into the configs)."""

    etc: str = "/etc/tclfleet"

    @property
    def certs(self) -> str:
        return f"{self.etc}/certs"

    @property
    def users(self) -> str:
        return f"{self.etc}/secrets/zenoh-users.txt"


def _common(roster: Roster) -> dict:
    return {
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {
            "shared_memory": {"enabled": False},
            # rx max_message_size: Zenoh reassembles up to 1 GiB by default; tclfleet's largest
            # message is a command of the largest fleet (tclbase.zsession.ZENOH_MAX_MESSAGE_BYTES)
            "link": {"protocols": ["tls"], "tx": {"lease": roster.lease_ms},
                     "rx": {"max_message_size": ZENOH_MAX_MESSAGE_BYTES}},
        },
    }


def router_config(roster: Roster, name: str, password: str, paths: Paths = Paths()) -> dict:
    """Config of router ``name``: TLS listener, user/password dictionary, ACL, router links."""
    r = roster.router(name)
    c = _common(roster)
    c["mode"] = "router"
    c["listen"] = {"endpoints": [r.listen or f"tls/0.0.0.0:{r.port}"]}
    c["connect"] = {"endpoints": [roster.router(o).endpoint for o in r.connect],
                    "timeout_ms": -1, "exit_on_failure": False}
    tls = {"root_ca_certificate": f"{paths.certs}/ca.pem",
           "listen_certificate": f"{paths.certs}/router-{name}.pem",
           "listen_private_key": f"{paths.certs}/router-{name}.key",
           "enable_mtls": roster.mtls,
           "verify_name_on_connect": True}
    if roster.mtls:
        tls["connect_certificate"] = f"{paths.certs}/router-{name}.pem"
        tls["connect_private_key"] = f"{paths.certs}/router-{name}.key"
    c["transport"]["link"]["tls"] = tls
    c["transport"]["unicast"] = {"max_sessions": roster.max_sessions}
    auth = {"dictionary_file": paths.users}
    if r.connect:
        auth.update({"user": f"router-{name}", "password": password})
    c["transport"]["auth"] = {"usrpwd": auth}
    c["access_control"] = access_control(roster, r)
    c["adminspace"] = {"enabled": False}
    return c


def client_config(roster: Roster, user: str, password: str, paths: Paths = Paths()) -> dict:
    """Config of a client principal (agent, worker, bridge, coordinator, harness)."""
    p = roster.principal(user)
    c = _common(roster)
    c["mode"] = "client"
    # a client fails its open after timeout_ms (the worker retries; systemd restarts the unit) and
    # reconnects by itself with this back-off once connected
    c["connect"] = {"endpoints": [roster.router(p.router).endpoint], "timeout_ms": 5000,
                    "retry": {"period_init_ms": 250, "period_max_ms": 4000, "period_increase_factor": 1.5}}
    tls = {"root_ca_certificate": f"{paths.certs}/ca.pem"}
    if roster.mtls:
        tls["connect_certificate"] = f"{paths.certs}/client-{user}.pem"
        tls["connect_private_key"] = f"{paths.certs}/client-{user}.key"
        tls["enable_mtls"] = True    # without it the client never presents its certificate
    c["transport"]["link"]["tls"] = tls
    c["transport"]["auth"] = {"usrpwd": {"user": user, "password": password}}
    return c


def dumps(cfg: dict, title: str) -> str:
    """JSON5 text (JSON plus a comment header), loadable by ``zenoh.Config.from_file``."""
    head = (f"// {title}\n// Rendered by tclfleet/deploy/zconf.py (`tclfleet deploy install`); reference: deploy/README.md.\n"
            "// Zenoh 1.x (eclipse-zenoh 1.10); load with zenoh.Config.from_file or `tclfleet deploy router`.\n")
    return head + json.dumps(cfg, indent=2) + "\n"


def dictionary(passwords: dict[str, str]) -> str:
    """The router's ``usrpwd`` dictionary file: one ``user:password`` line per principal."""
    for u, pw in passwords.items():
        if ":" in u or "\n" in u or "\n" in pw:
            raise RosterError(f"username/password for {u!r} holds ':' or a newline")
    return "".join(f"{u}:{pw}\n" for u, pw in sorted(passwords.items()))


def load_roster(path: str | Path) -> Roster:
    try:
        return Roster.from_dict(json.loads(Path(path).read_text()))
    except (OSError, json.JSONDecodeError) as e:
        raise RosterError(f"{path}: {e}") from None


# ---------------------------------------------------------------------------- examples

def example_roster() -> Roster:
    """The roster behind ``deploy/zenoh/secure/``: two hosts, agents, a worker, a worker on the host
    transport, a bridge, a coordinator, an MQTT gateway."""
    return Roster(fleet="demo", routers=[RouterSpec("hub", "hub.example.lan"),
                                         RouterSpec("site", "site.example.lan", connect=["hub"])],
                  principals=[Principal("agent", "a0"), Principal("agent", "a1", router="site"),
                              Principal("worker", "w1", agents=[f"e{i}" for i in range(4)], router="site"),
                              Principal("worker", "w2", agents=[f"g{i}" for i in range(4)], transport="host"),
                              Principal("bridge", "uno", agents=[f"uno{i}" for i in range(4)]),
                              Principal("coordinator", "coordinator"), Principal("gateway", "ha")])


def render_examples(out: str | Path) -> list[Path]:
    """Write the example configs (placeholder passwords, ``/etc/tclfleet`` paths) to ``out``."""
    out = Path(out)
    ro = example_roster()
    pw = {u: f"CHANGE-ME-{u}" for u in ro.users()}
    files = {f"router-{r.name}.json5": dumps(router_config(ro, r.name, pw[f"router-{r.name}"]),
                                             f"router {r.name} (example; real ones come from `tclfleet deploy install`)")
             for r in ro.routers}
    for p in ro.principals:
        files[f"{p.user}.json5"] = dumps(client_config(ro, p.user, pw[p.user]),
                                         f"{p.role} {p.name} (example; real ones come from `tclfleet deploy install`)")
    files["roster.json"] = json.dumps(ro.to_dict(), indent=1) + "\n"
    written = []
    for name, text in files.items():
        (out / name).write_text(text)
        written.append(out / name)
    return written
