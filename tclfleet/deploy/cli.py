"""``tclfleet deploy``: certificates, fleet bundles, host installs and the Zenoh router."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from tclbase.cliutil import actions, command, deprecated_alias, emit, json_arg, usage_on
from tclbase.errors import UsageError


def register(sub: argparse._SubParsersAction) -> None:
    ds = actions(sub, "deploy", "secure deployment: certificates, Zenoh configs (TLS, auth, ACL), systemd units, "
                                "installs, the router",
                 "Deploy a fleet: `init` makes a bundle (roster, CA and certificates, passwords), `install` puts one "
                 "host's share of it (its Zenoh config, certificate, env file, systemd unit) under a root, `router` "
                 "runs a Zenoh router from a config file, `certs` only issues certificates. See deploy/README.md.",
                 dest="deploy_command")

    c = command(ds, "certs", _certs, "issue a CA, router certificates (SAN) and client certificates")
    c.add_argument("-o", "--out", required=True, help="directory to write")
    c.add_argument("--hosts", default="", help="comma-separated hosts of the (single) router 'router' "
                                                "(short for --router router=HOSTS)")
    c.add_argument("--router", action="append", default=[], metavar="NAME=HOST[,HOST...]",
                   help="a router certificate (repeatable)")
    c.add_argument("--client", action="append", default=[], metavar="NAME",
                   help="a client certificate with CN NAME, e.g. agent-a0 (repeatable; comma lists allowed)")
    c.add_argument("--days", type=int, default=825, help="validity of issued certificates (default 825)")
    c.add_argument("--overwrite", action="store_true", help="replace existing certificates")
    deprecated_alias(c, "--force", "--overwrite")
    json_arg(c)

    i = command(ds, "init", _init, "create a fleet bundle: roster, certificates, passwords")
    i.add_argument("--fleet", required=True, help="fleet id")
    i.add_argument("-o", "--out", required=True, help="bundle directory")
    i.add_argument("--router", action="append", default=[], required=True,
                   metavar="NAME=HOST[:PORT][@PEER,...]",
                   help="a router; @PEER makes it connect to router PEER (router-to-router, repeatable)")
    i.add_argument("--agents", action="append", default=[], metavar="ID[,ID...]",
                   help="agents (and bridges) with their own credentials; ID@ROUTER homes them on ROUTER")
    i.add_argument("--worker", action="append", default=[], metavar="NAME=ID,ID...[@ROUTER]",
                   help="a worker process hosting these agent ids under one credential")
    i.add_argument("--host-worker", action="append", default=[], metavar="NAME=ID,ID...[@ROUTER]",
                   help="a worker on the host transport (per-worker gossip and membership keys, "
                        "edge_agent.host_transport): its ACL is per worker, not per agent")
    i.add_argument("--bridge", action="append", default=[], metavar="PREFIX[@ROUTER]",
                   help="a serial bridge: the Uno's four agents PREFIX0..PREFIX3 under one credential")
    i.add_argument("--gateway", action="append", default=[], metavar="NAME[@ROUTER]",
                   help="an MQTT gateway (tclfleet mqtt-gateway): reads telemetry, puts nothing")
    i.add_argument("--io", metavar="SPEC", help="the agents' [io] table: 'emulated' or KEY=VALUE,... e.g. "
                   "relay=gpio:17,active_high=false,indoor=ds18b20,watchdog=on (tclfleet/deploy/iosetup.py; "
                   "install --role agent then writes it, udev rules and the device groups)")
    i.add_argument("--coordinator", action="store_true",
                   help="add the coordinator principal (and write the bundle's coordinator.toml)")
    i.add_argument("--coordinator-router", default="", help="router of the coordinator (default: the first)")
    i.add_argument("--harness", action="store_true",
                   help="add the test-harness principal (may put ctl: faults, neighbour lists) — not for production")
    i.add_argument("--no-mtls", action="store_true",
                   help="TLS without client certificates (single router only; ACL then matches usernames only)")
    i.add_argument("--max-sessions", type=int, default=4000, help="router transport/unicast/max_sessions")
    i.add_argument("--lease-ms", type=int, default=3000, help="link lease (liveliness loss after SIGSTOP)")
    i.add_argument("--overwrite", action="store_true", help="replace an existing bundle")
    deprecated_alias(i, "--force", "--overwrite")
    json_arg(i)

    n = command(ds, "install", _install, "install one host's role from a bundle under a root directory")
    n.add_argument("--bundle", required=True, help="bundle directory from `tclfleet deploy init`")
    n.add_argument("--role", required=True, choices=["router", "agent", "worker", "bridge", "coordinator", "gateway"])
    n.add_argument("--name", required=True,
                   help="router name, agent id (agent/bridge), worker name, gateway name, or fleet id (coordinator)")
    n.add_argument("--root", default="/", help="install root (default /)")
    n.add_argument("--path-root", help="root the installed files refer to (default: --root)")
    n.add_argument("--command-key", metavar="FILE", help="command key file from `tclfleet keys new` (agents get only the "
                                         "public half of an Ed25519 key; the coordinator the signing key)")
    n.add_argument("--agent-config", help="agent TOML to install as <role>-<name>.toml")
    n.add_argument("--serial-port", default="/dev/ttyACM0", help="bridge: the Arduino's device (default /dev/ttyACM0)")
    n.add_argument("--python", help="interpreter of the venv holding tclfleet, used by the units (default: this one)")
    n.add_argument("--group", help="services' group: secrets become root:GROUP 0640 (needs root)")
    json_arg(n)

    r = command(ds, "router", _router, "run a Zenoh router from a JSON5 config file (until SIGTERM)")
    r.add_argument("--zenoh-config", dest="config", metavar="FILE", required=True,
                   help="router's Zenoh JSON5 file (e.g. /etc/tclfleet/zenoh/router-hub.json5)")
    deprecated_alias(r, "--config", "--zenoh-config")
    r.add_argument("--zenoh-log-level", dest="log", metavar="LEVEL",
                   help="zenoh's own log level (error, warn, info, debug)")

    k = command(ds, "check", _check, "load a Zenoh config file and print its mode, endpoints, TLS and ACL summary")
    k.add_argument("config", metavar="ZENOH_CONFIG", help="Zenoh JSON5 file")
    json_arg(k)


def _split(items: list[str]) -> list[str]:
    return [x.strip() for it in items for x in it.split(",") if x.strip()]


def _certs(args: argparse.Namespace) -> int:
    """Write DIR/ca.pem+ca.key (reused if present), DIR/router-<name>.pem/.key for each --router (SAN:
    localhost, 127.0.0.1 and the hosts given) and DIR/client-<name>.pem/.key for each --client. Keys
    are 0600, writes atomic."""
    from .certs import CertError, make_certs

    routers: dict[str, list[str]] = {}
    if args.hosts or not args.router:
        routers["router"] = _split([args.hosts])
    for spec in args.router:
        name, _, hosts = spec.partition("=")
        routers[name] = _split([hosts])
    with usage_on(CertError, FileExistsError):
        made = make_certs(args.out, routers, _split(args.client), overwrite=args.overwrite, days=args.days)
    emit(args, {label: {"cert": str(w.cert), "key": str(w.key) if w.key else None} for label, w in made.items()},
         "\n".join(f"{label}: {w.cert}" + (f" (key {w.key})" if w.key else "") for label, w in made.items()))
    return 0


def parse_roster_args(args: argparse.Namespace):
    from . import zconf

    routers = []
    for spec in args.router:
        name, eq, rest = spec.partition("=")
        if not eq or not rest:
            raise UsageError(f"--router {spec!r}: expected NAME=HOST[:PORT][@PEER,...]")
        addr, _, peers = rest.partition("@")
        host, _, port = addr.partition(":")
        try:
            port_n = int(port) if port else zconf.DEFAULT_PORT
        except ValueError:
            raise UsageError(f"--router {spec!r}: port {port!r} is not a number") from None
        routers.append(zconf.RouterSpec(name=name, host=host, port=port_n, connect=_split([peers])))
    principals = []
    for a in _split(args.agents):
        aid, _, rt = a.partition("@")
        principals.append(zconf.Principal("agent", aid, router=rt))
    for flag, specs, transport in (("--worker", args.worker, "agent"), ("--host-worker", args.host_worker, "host")):
        for spec in specs:
            name, eq, rest = spec.partition("=")
            ids, _, rt = rest.partition("@")
            if not eq or not ids:
                raise UsageError(f"{flag} {spec!r}: expected NAME=ID,ID...[@ROUTER]")
            principals.append(zconf.Principal("worker", name, agents=_split([ids]), router=rt, transport=transport))
    for spec in args.bridge:
        prefix, _, rt = spec.partition("@")
        principals.append(zconf.Principal("bridge", prefix, agents=[f"{prefix}{k}" for k in range(4)], router=rt))
    for spec in getattr(args, "gateway", []):
        name, _, rt = spec.partition("@")
        principals.append(zconf.Principal("gateway", name, router=rt))
    if args.coordinator:
        principals.append(zconf.Principal("coordinator", "coordinator", router=args.coordinator_router))
    if args.harness:
        principals.append(zconf.Principal("harness", "harness"))
    with usage_on(zconf.RosterError):
        return zconf.Roster(fleet=args.fleet, routers=routers, principals=principals, mtls=not args.no_mtls,
                            max_sessions=args.max_sessions, lease_ms=args.lease_ms)


def _init(args: argparse.Namespace) -> int:
    """Make a bundle directory for a fleet. Keep it on the admin machine: it holds the CA key and every
    password. With --coordinator it also holds coordinator.toml, the coordinator's settings (α,
    load following, regulation) that `install --role coordinator` renders for its host. Example:
    tclfleet deploy init --fleet demo --out fleet-demo --router hub=10.0.0.1 --agents a0,a1,a2
    --worker w1=a3,a4 --coordinator"""
    from .certs import CertError, check_host
    from .install import InstallError, init_bundle
    from .iosetup import parse_spec

    roster = parse_roster_args(args)
    io = parse_spec(args.io) if args.io else None
    with usage_on(InstallError, CertError, FileExistsError):
        for r in roster.routers:
            check_host(r.host)
        written = init_bundle(args.out, roster, overwrite=args.overwrite, io=io)
    emit(args, {"bundle": str(args.out), "fleet": roster.fleet, "routers": [r.name for r in roster.routers],
                "principals": len(roster.principals), "mtls": roster.mtls, "written": [str(w) for w in written]},
         f"bundle {args.out}: fleet {roster.fleet}, {len(roster.routers)} router(s), "
         f"{len(roster.principals)} principal(s), mTLS {'on' if roster.mtls else 'off'}; {len(written)} files")
    print("keep it offline: it holds the CA key (certs/ca.key) and every password (secrets/passwords.json)")
    return 0


def _install(args: argparse.Namespace) -> int:
    """Copy the CA certificate, this principal's certificate/key, its rendered Zenoh config (0600), an
    environment file and the systemd unit under ROOT (default /); the coordinator also gets
    coordinator-<fleet>.toml for `tclfleet coordinator --config`. Paths inside the files use
    --path-root (default ROOT)."""
    from . import zconf
    from .install import Bundle, InstallError, install

    with usage_on(OSError, prefix="cannot install: "), usage_on(InstallError, zconf.RosterError):
        b = Bundle.load(args.bundle)
        written = install(b, args.role, args.name, root=args.root, path_root=args.path_root,
                          command_key=args.command_key, serial_port=args.serial_port, python=args.python,
                          agent_config=args.agent_config, group=args.group)
    emit(args, {"written": [str(p) for p in written], "unit": f"tclfleet-{args.role}@{args.name}"},
         "\n".join(f"wrote {p}" for p in written) or None)
    if args.command_key and args.role in ("agent", "worker", "bridge"):
        from edge_agent.fleetkeys import load_key

        if load_key(args.command_key).alg == "hmac-sha256":
            print("warning: an HMAC command key is a shared secret: this host can now sign commands for the whole "
                  "fleet. Prefer `tclfleet keys new --ed25519` (agents then hold only the public half).",
                  file=sys.stderr)
    print(f"enable with: systemctl enable --now tclfleet-{args.role}@{args.name}")
    return 0


def _router(args: argparse.Namespace) -> int:
    """Open a Zenoh router with mode "router" from the config file as it is (TLS, usrpwd dictionary,
    ACL) and keep it running; prints 'ready <zid> <endpoints>'."""
    from .router import run

    if not Path(args.config).is_file():
        raise UsageError(f"config file {args.config} not found")
    with usage_on(ValueError):
        return run(args.config, args.log)


def _check(args: argparse.Namespace) -> int:
    import zenoh

    try:
        cfg = zenoh.Config.from_file(args.config)
    except Exception as e:
        raise UsageError(f"{args.config}: {e}") from None

    def g(k: str):
        try:
            return json.loads(cfg.get_json(k))
        except Exception:
            return None
    acl = g("access_control") or {}
    info = {"mode": g("mode"), "listen": g("listen/endpoints"), "connect": g("connect/endpoints"),
            "protocols": g("transport/link/protocols"), "mtls": g("transport/link/tls/enable_mtls"),
            "ca": g("transport/link/tls/root_ca_certificate"),
            "user": g("transport/auth/usrpwd/user"), "dictionary": g("transport/auth/usrpwd/dictionary_file"),
            "acl": {"enabled": acl.get("enabled"), "default": acl.get("default_permission"),
                    "rules": len(acl.get("rules") or []), "subjects": len(acl.get("subjects") or [])},
            "shared_memory": g("transport/shared_memory/enabled")}
    emit(args, info, json.dumps(info, indent=1))   # JSON either way; --json also keeps stdout to it
    return 0
