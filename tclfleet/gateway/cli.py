"""``tclfleet mqtt-gateway``: a fleet on an MQTT broker, with Home Assistant discovery."""

from __future__ import annotations

import argparse
import math
import os
import signal
import sys
import threading
import time
from pathlib import Path
from urllib.parse import urlsplit

from tclbase.cliutil import fleet_args, load_config
from tclbase.errors import UsageError

# flag dest -> (table, field) of the --config file (tclbase/schema/gateway.py)
FILE_FIELDS = {
    "fleet": ("gateway", "fleet"), "connect": ("gateway", "connect"), "zenoh_config": ("gateway", "zenoh_config"),
    "operator_key": ("gateway", "operator_key"), "agent_interval": ("gateway", "agent_interval_s"),
    "budget": ("gateway", "budget_per_s"), "fleet_interval": ("gateway", "fleet_interval_s"),
    "request_timeout": ("gateway", "request_timeout_s"), "request_ttl": ("gateway", "request_ttl_s"),
    "broker": ("mqtt", "broker"), "username": ("mqtt", "username"), "password_file": ("mqtt", "password_file"),
    "ca_file": ("mqtt", "ca_file"), "client_id": ("mqtt", "client_id"),
    "discovery_prefix": ("mqtt", "discovery_prefix"), "base_topic": ("mqtt", "base_topic"),
    "keepalive": ("mqtt", "keepalive_s"),
}
PATH_FIELDS = ("zenoh_config", "operator_key", "password_file", "ca_file")
MAX_PASSWORD_FILE_BYTES = 4096


def register(sub: argparse._SubParsersAction) -> None:
    from tclbase.schema.gateway import GatewayTable, MqttTable

    g, m = GatewayTable(), MqttTable()
    p = sub.add_parser(
        "mqtt-gateway", help="publish a fleet to an MQTT broker with Home Assistant discovery; MQTT commands "
                             "become signed operator requests to the coordinator",
        description="Publish every agent of FLEET as a Home Assistant climate entity with a power sensor, and "
                    "fleet sensors (live agents, P_agg, regulation capacity), on an MQTT broker, rate-limited "
                    "(deltas only, a per-agent interval, a global budget). Commands on <base>/<fleet>/set/mode, "
                    "set/alpha and set/regulate are validated, signed with the operator key and sent to the "
                    "coordinator (which must trust its public half: tclfleet coordinator --operator-key); the "
                    "broker's ACL decides who may publish them. Settings come from --config FILE (tables "
                    "[gateway], [mqtt]); a flag overrides the field it names.")
    fleet_args(p, "fleet name (required here or as [gateway] fleet)", "gateway TOML file (tclbase/schema/gateway.py)")
    p.add_argument("--broker", help=f"mqtt://HOST:PORT or mqtts://HOST:PORT (default {m.broker})")
    p.add_argument("--username", help="broker user")
    p.add_argument("--password-file", help="file whose first line is the broker password (mode 0600)")
    p.add_argument("--ca-file", help="CA bundle verifying an mqtts:// broker (default: the system's CAs)")
    p.add_argument("--client-id", help="MQTT client id (default tclfleet-gw-<fleet>)")
    p.add_argument("--discovery-prefix", help=f"Home Assistant discovery prefix (default {m.discovery_prefix})")
    p.add_argument("--base-topic", help=f"topics go under BASE/<fleet>/ (default {m.base_topic})")
    p.add_argument("--keepalive", type=int, help=f"MQTT keep-alive, s (default {m.keepalive_s})")
    p.add_argument("--operator-key", metavar="FILE", help="operator key file of `tclfleet keys new` signing requests to the "
                                          "coordinator; without it the gateway is read-only")
    p.add_argument("--agent-interval", type=float,
                   help=f"least seconds between two state messages of one agent (default {g.agent_interval_s:g})")
    p.add_argument("--budget", type=float, help=f"MQTT messages per second, whole gateway (default {g.budget_per_s:g})")
    p.add_argument("--fleet-interval", type=float, help=f"period of the fleet sensors, s (default {g.fleet_interval_s:g})")
    p.add_argument("--request-timeout", type=float, help=f"seconds to wait for the coordinator (default {g.request_timeout_s:g})")
    p.add_argument("--request-ttl", type=float, help=f"validity of a signed request, s (default {g.request_ttl_s:g})")
    p.add_argument("--duration", type=float, help="stop after this many seconds (default: run until stopped)")
    p.set_defaults(func=_run, needs=("paho",))


def settings(args: argparse.Namespace) -> argparse.Namespace:
    """Flags over the --config file's fields over the defaults; a bad file is a UsageError naming the field."""
    import msgspec

    from tclbase.schema import SchemaError, convert
    from tclbase.schema.gateway import GatewayFile

    doc, base = load_config(args.config, GatewayFile)
    out = argparse.Namespace(**vars(args))
    for dest, (table, name) in FILE_FIELDS.items():
        if getattr(args, dest) is not None:
            continue
        v = getattr(getattr(doc, table), name)
        if v is msgspec.UNSET:
            v = None
        elif args.config and dest in PATH_FIELDS:
            v = str(base / v)
        setattr(out, dest, list(v) if dest == "connect" and v is not None else v)
    src = f" or in {args.config}" if args.config else ""
    if out.fleet is None:
        raise UsageError(f"give --fleet NAME (or [gateway] fleet{src})")
    if not out.zenoh_config and not out.connect:
        raise UsageError(f"give --connect ENDPOINT or --zenoh-config FILE (or [gateway] connect{src})")
    # the flags' values pass the same declaration as the file's (ranges, names)
    table = {"fleet": out.fleet, "agent_interval_s": out.agent_interval, "budget_per_s": out.budget,
             "fleet_interval_s": out.fleet_interval, "request_timeout_s": out.request_timeout,
             "request_ttl_s": out.request_ttl}
    flags = {"fleet": "--fleet", "agent_interval_s": "--agent-interval", "budget_per_s": "--budget",
             "fleet_interval_s": "--fleet-interval", "request_timeout_s": "--request-timeout",
             "request_ttl_s": "--request-ttl"}
    mq = {"discovery_prefix": out.discovery_prefix, "base_topic": out.base_topic, "keepalive_s": out.keepalive}
    mflags = {"discovery_prefix": "--discovery-prefix", "base_topic": "--base-topic", "keepalive_s": "--keepalive"}
    try:
        convert({"gateway": table, "mqtt": mq}, GatewayFile, "settings")
    except SchemaError as e:
        field = e.path.partition(".")[2]
        raise UsageError(f"{flags.get(field) or mflags.get(field) or e.path}: {e.message}") from None
    return out


def parse_broker(url: str) -> tuple[str, int, bool]:
    """``(host, port, tls)`` of ``mqtt://HOST[:PORT]`` / ``mqtts://HOST[:PORT]``; UsageError otherwise.
    Credentials in the URL are refused: a password on a command line is visible to every user."""
    try:
        u = urlsplit(url)
        port = u.port
    except ValueError as e:
        raise UsageError(f"--broker {url!r}: {e}") from None
    if u.scheme not in ("mqtt", "mqtts"):
        raise UsageError(f"--broker {url!r}: use mqtt://HOST:PORT or mqtts://HOST:PORT")
    if u.username is not None or u.password is not None:
        raise UsageError("--broker: no credentials in the URL; use --username and --password-file")
    if not u.hostname or (u.path not in ("", "/")) or u.query or u.fragment:
        raise UsageError(f"--broker {url!r}: expected mqtt[s]://HOST:PORT and nothing else")
    tls = u.scheme == "mqtts"
    return u.hostname, port or (8883 if tls else 1883), tls


def read_password(path: str) -> str:
    """The first line of a password file that only its owner (and the service's group) may read,
    like key files (:func:`edge_agent.fleetkeys.secret_mode_problem`)."""
    from edge_agent.fleetkeys import secret_mode_problem

    p = Path(path)
    try:
        with open(p, "rb") as f:
            st = os.fstat(f.fileno())
            data = f.read(MAX_PASSWORD_FILE_BYTES + 1)
    except OSError as e:
        raise UsageError(f"--password-file {p}: cannot read: {e.strerror}") from None
    why = secret_mode_problem(st)
    if why is not None:
        raise UsageError(f"--password-file {p}: {why}; run `chmod 600 {p}` (or 640 with the service's group) and "
                         "change the password if others could read it")
    if len(data) > MAX_PASSWORD_FILE_BYTES:
        raise UsageError(f"--password-file {p}: larger than {MAX_PASSWORD_FILE_BYTES} bytes")
    try:
        line = data.decode("utf-8").splitlines()[0] if data.strip() else ""
    except UnicodeDecodeError:
        raise UsageError(f"--password-file {p}: not UTF-8 text") from None
    if not line:
        raise UsageError(f"--password-file {p}: empty")
    return line


def build(args: argparse.Namespace):
    """The :class:`~tclfleet.gateway.mqtt.GatewaySettings` of parsed (and merged) arguments."""
    from tclfleet.keyflag import load_key_flag

    from .mqtt import GatewaySettings

    host, port, tls = parse_broker(args.broker)
    if args.ca_file and not tls:
        raise UsageError("--ca-file is for mqtts:// brokers")
    if args.ca_file and not Path(args.ca_file).is_file():
        raise UsageError(f"--ca-file {args.ca_file}: no such file")
    if args.password_file and not args.username:
        raise UsageError("--password-file needs --username")
    password = read_password(args.password_file) if args.password_file else None
    op = None
    if args.operator_key:
        op = load_key_flag("--operator-key", args.operator_key)
        if not op.can_sign or op.alg != "ed25519":
            raise UsageError(f"--operator-key {args.operator_key}: needs an Ed25519 private key "
                             "(`tclfleet keys new`; give the coordinator its .pub)")
    return GatewaySettings(fleet=args.fleet, host=host, port=port, tls=tls, ca_file=args.ca_file,
                           username=args.username, password=password, client_id=args.client_id,
                           discovery_prefix=args.discovery_prefix, base_topic=args.base_topic,
                           keepalive_s=args.keepalive, operator_key=op, agent_interval_s=args.agent_interval,
                           budget_per_s=args.budget, fleet_interval_s=args.fleet_interval,
                           request_timeout_s=args.request_timeout, request_ttl_s=args.request_ttl)


def _run(args: argparse.Namespace) -> int:
    from tclbase.errors import ConfigError
    from tclbase.zsession import zenoh_config

    from .mqtt import Gateway

    args = settings(args)
    gs = build(args)
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise UsageError("--duration must be a positive number of seconds")
    try:
        zenoh_config(args.zenoh_config)
    except ConfigError as e:
        raise UsageError(str(e)) from None
    done = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: done.set())
    gw = Gateway(gs, lambda: zenoh_config(args.zenoh_config, mode=None if args.zenoh_config else "client",
                                          connect=args.connect or None)).start()
    mode = "read-only" if gs.operator_key is None else f"operator key {gs.operator_key.kid}"
    print(f"mqtt-gateway of fleet {gs.fleet!r} up: broker {gs.host}:{gs.port}{' (TLS)' if gs.tls else ''}, "
          f"topics {gw.topics.root}/, discovery {gs.discovery_prefix}/, {mode}", flush=True)
    t0 = time.monotonic()
    failed = False
    try:
        while not done.wait(1.0):
            if not gw.healthy():   # a thread ended: exit non-zero so that the supervisor restarts the gateway
                failed = True
                print("mqtt-gateway: a worker thread ended unexpectedly (see the log); exiting 1", file=sys.stderr,
                      flush=True)
                break
            if args.duration is not None and time.monotonic() - t0 >= args.duration:
                break
    finally:
        gw.stop()
    if failed:
        return 1
    st = gw.stats()
    print(f"mqtt-gateway stopped: {st.get('mqtt_published', 0)} messages published, "
          f"{st.get('mqtt_coalesced', 0)} coalesced, {st.get('req_acked', 0)} requests acknowledged", flush=True)
    return 0
