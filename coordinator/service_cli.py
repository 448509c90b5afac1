"""``tclfleet coordinator``: run the networked coordinator of a fleet until Ctrl-C / SIGTERM."""

from __future__ import annotations

import argparse
import math
import signal
import sys
import threading
import time
from pathlib import Path

from tclbase.cliutil import (
    Unreachable,
    check_endpoints,
    connect_timeout,
    connect_timeout_arg,
    deprecated_alias,
    one_line,
    reach,
)
from tclbase.errors import UsageError
from tclbase.modes import MODES

# flag dest -> (table, field) of the --config file (tclbase/schema/coordinator.py)
FILE_FIELDS = {
    "fleet": ("coordinator", "fleet"), "key": ("coordinator", "key"), "store": ("coordinator", "store"),
    "name": ("coordinator", "name"), "seq_file": ("coordinator", "seq_file"),
    "operator_pub": ("coordinator", "operators"),
    "zenoh_config": ("zenoh", "config"), "connect": ("zenoh", "connect"),
    "mode": ("commands", "mode"), "alpha": ("commands", "alpha"), "speedup": ("commands", "speedup"),
    "ttl": ("commands", "ttl_s"), "resign": ("commands", "resign_s"),
    "slot_hold": ("commands", "slot_hold_s"),
    "follow": ("follow", "signal"), "window": ("follow", "window_s"), "pjm_day": ("follow", "pjm_day"),
    "pjm_time_scale": ("follow", "pjm_time_scale"),
    "regulate": ("regulate", "signal"), "capacity": ("regulate", "capacity"),
    "capacity_kw": ("regulate", "capacity_kw"), "signal_period": ("regulate", "period_s"),
    "metrics_port": ("coordinator", "metrics_port"), "metrics_addr": ("coordinator", "metrics_addr"),
    **{dest: ("openadr", name) for dest, name in (
        ("openadr_vtn", "vtn_url"), ("ven_name", "ven_name"), ("ven_id", "ven_id"), ("ven_cert", "ven_cert"),
        ("ven_key", "ven_key"), ("vtn_ca", "vtn_ca"), ("vtn_fingerprint", "vtn_fingerprint"),
        ("openadr_hold", "hold_s"), ("openadr_report", "report_s"), ("openadr_retry", "retry_s"),
        ("openadr_shed", "shed_levels"))},
}
PATH_FIELDS = ("key", "store", "seq_file", "zenoh_config", "ven_cert", "ven_key", "vtn_ca")   # relative to the file's folder
# fields of a table that turns a feature on: not taken from the table's defaults when the file has no such table
SWITCHES = ("follow", "regulate", "openadr_vtn", "ven_name")


def register(sub: argparse._SubParsersAction) -> None:
    from tclbase.schema.coordinator import CommandsTable, CoordinatorTable, FollowTable, RegulateTable

    co, cm, fo, rg = CoordinatorTable(), CommandsTable(), FollowTable(), RegulateTable(signal="pjm")
    p = sub.add_parser(
        "coordinator", help="run the fleet's coordinator (membership, slots, signed α commands, telemetry store)",
        description="Track the live agents of FLEET through their Zenoh liveliness tokens, give them phase slots, "
                    "sign and publish α commands (re-signed before they expire, answered to joiners by a "
                    "queryable), and record telemetry, P_agg, commands and membership in a SQLite store "
                    "(render it with `tclfleet report`). Settings come from --config FILE (TOML: tables "
                    "[coordinator], [zenoh], [commands], [follow], [regulate], [openadr]; `tclfleet deploy init` writes one); "
                    "a flag overrides the field of the file it names. The defaults below apply to what "
                    "neither gives.")
    # every default is None: "not given", so that a --config value can stand (defaults: the schema's)
    p.add_argument("-c", "--config", metavar="FILE", help="coordinator TOML file (tclbase/schema/coordinator.py)")
    p.add_argument("--fleet", help="fleet name (required here or as [coordinator] fleet)")
    p.add_argument("--command-key", dest="key", metavar="FILE",
                   help="command signing key file from `tclfleet keys new` (required here or as [coordinator] key)")
    deprecated_alias(p, "--key", "--command-key")
    p.add_argument("--operator-key", dest="operator_pub", action="append", metavar="FILE",
                   help="trust signed operator requests (e.g. from `tclfleet mqtt-gateway`) by this Ed25519 public "
                        "key file (the .pub of the gateway's --operator-key); repeatable (coordinator/requests.py)")
    deprecated_alias(p, "--operator-pub", "--operator-key")
    p.add_argument("--zenoh-config", metavar="FILE",
                   help="Zenoh JSON5 config (TLS, user/password) — deploy/ ships examples")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="router endpoint, e.g. tcp/127.0.0.1:7447 (repeatable)")
    p.add_argument("--mode", choices=list(MODES), help=f"default {cm.mode}")
    p.add_argument("--alpha", help="'flat' (2π/N, the flattest aggregate) or a phase separation in rad")
    p.add_argument("--speedup", type=float, help=f"fleet clock speed-up (emulation), default {cm.speedup:g}")
    p.add_argument("--ttl", type=float, help=f"command lifetime, s (agents fall back to their thermostat when it "
                                             f"lapses; default {cm.ttl_s:g})")
    p.add_argument("--resign", type=float, help=f"re-sign period, s (< ttl; default {cm.resign_s:g})")
    p.add_argument("--slot-hold", type=float, help=f"how long an absent agent's phase slot is held for its return "
                                                   f"before the layout compacts, fleet s (default {cm.slot_hold_s:g})")
    p.add_argument("--seq-file", help="file keeping the last sequence number across restarts")
    p.add_argument("--store", help=f"SQLite telemetry store (default {co.store})")
    p.add_argument("--run-name", dest="name", help=f"run name in the store (default {co.name})")
    p.add_argument("--duration", type=float, help="stop after this many seconds (default: run until stopped)")
    connect_timeout_arg(p, "the coordinator")
    p.add_argument("--metrics-port", type=int, metavar="PORT",
                   help="serve OpenMetrics (Prometheus) on http://ADDR:PORT/metrics (0: a free port; "
                        "coordinator/openmetrics.py lists the metrics)")
    p.add_argument("--metrics-addr", metavar="ADDR", help=f"address of the metrics endpoint (default {co.metrics_addr})")
    p.add_argument("--follow", choices=["pjm"], help="live load following: a new α every --window s so that "
                                                    "P_norm follows the PJM regulation signal (mapped onto the "
                                                    "fleet's reachable P_norm range)")
    p.add_argument("--window", type=float, help=f"load-following window, s (default {fo.window_s:g})")
    p.add_argument("--regulate", metavar="SIGNAL",
                   help="regulation: sign and publish the signal frame (r, capacity, baseline) every --signal-period "
                        "fleet seconds; SIGNAL is pjm, pjm:YYYY-MM-DD:HH or a CSV 't_s, r' (implies --mode regulate)")
    p.add_argument("--capacity", type=float,
                   help=f"regulation capacity as a fraction of the fleet's baseline sum(P d) (default {rg.capacity:g})")
    p.add_argument("--capacity-kw", type=float, help="regulation capacity in kW (instead of --capacity)")
    p.add_argument("--signal-period", type=float,
                   help=f"fleet seconds between signal frames (default {rg.period_s:g})")
    p.add_argument("--pjm-day", help=f"PJM column: index or date like 8/1/2017 (default {fo.pjm_day})")
    p.add_argument("--pjm-time-scale", type=float,
                   help=f"PJM signal seconds per wall second (default {fo.pjm_time_scale:g})")
    oa = p.add_argument_group("OpenADR 2.0b VEN (the [openadr] extra; deploy/README.md)")
    oa.add_argument("--openadr-vtn", metavar="URL",
                    help="register with this VTN (e.g. https://vtn.example.com/OpenADR2/Simple/2.0b) and turn its "
                         "events into regulation set points, opted in when the fleet can hold them")
    oa.add_argument("--ven-name", metavar="NAME", help="the VEN name the utility registered (required with --openadr-vtn)")
    oa.add_argument("--ven-id", metavar="ID", help="a venID the utility assigned (default: the one the VTN gives)")
    oa.add_argument("--ven-cert", metavar="PEM", help="VEN certificate: TLS client authentication and XML signatures")
    oa.add_argument("--ven-key", metavar="PEM", help="the certificate's private key")
    oa.add_argument("--vtn-ca", metavar="PEM", help="CA bundle the VTN's TLS certificate is checked against")
    oa.add_argument("--vtn-fingerprint", metavar="FP", help="the VTN certificate's fingerprint (AB:CD:...): only "
                                                            "messages it signed are accepted")
    oa.add_argument("--openadr-hold", type=float, metavar="S",
                    help="fleet seconds the agents hold their offer (their [law] reg_hold; default 600): longer "
                         "events are opted out")
    oa.add_argument("--openadr-report", type=int, metavar="S", help="seconds between telemetry reports (default 10)")
    p.set_defaults(func=_run)


def settings(args: argparse.Namespace) -> argparse.Namespace:
    """The effective settings: each flag given, else the --config file's field, else the default.
    A bad file raises :class:`UsageError` naming the file and the field (exit code 2)."""
    import msgspec

    from tclbase.schema import SchemaError, load_toml
    from tclbase.schema.coordinator import CoordinatorFile, FollowTable, OpenADRTable, RegulateTable

    base = Path(".")
    if args.config:
        try:
            doc = load_toml(args.config, CoordinatorFile)
        except SchemaError as e:
            raise UsageError(str(e)) from None
        base = Path(args.config).parent
    else:
        doc = CoordinatorFile()
    # an absent [follow] / [regulate] turns neither on, but its other fields keep their defaults
    tables = {"follow": FollowTable(), "regulate": RegulateTable(signal=""),
              "openadr": OpenADRTable(vtn_url="http://unset", ven_name="unset")}
    out = argparse.Namespace(**vars(args))
    out.connect_source = "--connect" if args.connect is not None else f"[zenoh] connect of {args.config}"
    for dest, (table, name) in FILE_FIELDS.items():
        if getattr(args, dest, None) is not None:
            continue
        t = getattr(doc, table)
        if t is msgspec.UNSET:
            v = None if dest in SWITCHES else getattr(tables[table], name)
        else:
            v = getattr(t, name)
            if args.config and isinstance(v, str) and (dest in PATH_FIELDS or (dest == "regulate" and not v.startswith("pjm"))):
                v = str(base / v)   # relative to the file's folder (an absolute path stays as it is)
        if dest == "operator_pub" and args.config and v is not msgspec.UNSET:
            v = [str(base / x) for x in v]   # each relative to the file's folder, like the other paths
        setattr(out, dest, None if v is msgspec.UNSET else list(v) if dest in ("connect", "operator_pub", "openadr_shed") else v)
    if isinstance(out.alpha, float):
        out.alpha = repr(out.alpha)
    src = f" or in {args.config}" if args.config else ""
    if out.fleet is None:
        raise UsageError(f"give --fleet NAME (or [coordinator] fleet{src})")
    if out.key is None:
        raise UsageError(f"give --command-key FILE (or [coordinator] key{src})")
    return out


def _check_port(port: int, addr: str) -> None:
    """``addr:port`` can be bound now (a :class:`UsageError` naming the flags if not); the endpoint
    binds it for real later (a port taken in between is still an exit 2 there)."""
    import socket

    try:
        infos = socket.getaddrinfo(addr, port, type=socket.SOCK_STREAM)
        with socket.socket(infos[0][0], socket.SOCK_STREAM) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind(infos[0][4])
    except OSError as e:
        raise UsageError(f"--metrics-port {port} / --metrics-addr {addr}: {e.strerror or e}") from None


def _reload_key(coord, path: str) -> None:
    """SIGHUP: sign with the key now in ``path`` if it is a new one; a key that cannot sign (or
    the same key) changes nothing, with one line saying why."""
    from edge_agent.fleetkeys import KeyFileError, load_key

    try:
        key = load_key(path)
    except (KeyFileError, OSError, ValueError) as e:
        print(f"tclfleet coordinator: reload: --command-key {path}: {one_line(e)}; still signing with "
              f"{coord.signer.kid!r}", file=sys.stderr, flush=True)
        return
    if not key.can_sign:
        print(f"tclfleet coordinator: reload: --command-key {path}: a public-only key (a .pub file) cannot sign; still "
              f"signing with {coord.signer.kid!r}", file=sys.stderr, flush=True)
        return
    if key.kid == coord.signer.kid:
        print(f"tclfleet coordinator: reload: --command-key {path} holds the key in force ({key.kid!r}); nothing to rotate",
              file=sys.stderr, flush=True)
        return
    try:
        kid = coord.rotate_key(key)
    except ValueError as e:
        print(f"tclfleet coordinator: reload: --command-key {path}: {one_line(e)}; still signing with "
              f"{coord.signer.kid!r}", file=sys.stderr, flush=True)
        return
    print(f"tclfleet coordinator: signing key rotated to {kid!r}", file=sys.stderr, flush=True)


def _run(args: argparse.Namespace) -> int:
    from edge_agent.fleetkeys import KeyFileError, load_key
    from tclbase.errors import ConfigError
    from tclbase.zsession import zenoh_config

    from .service import Coordinator
    from .service_config import CoordinatorConfig
    from .store import TelemetryStore

    args = settings(args)
    if args.openadr_vtn:   # named first: without openleadr no part of the VEN can run
        from tclbase.errors import EXTRAS, require

        require("coordinator", EXTRAS["openadr"])
    if not args.zenoh_config and not args.connect:
        raise UsageError("give --connect ENDPOINT or --zenoh-config FILE")
    check_endpoints(args.connect_source, args.connect)
    try:
        key = load_key(args.key)
    except (KeyFileError, OSError) as e:
        raise UsageError(f"--command-key {args.key}: {e}") from None
    if not key.can_sign:
        raise UsageError(f"--command-key {args.key}: a public-only key (a .pub file) cannot sign commands; the coordinator "
                         f"needs the signing key file of `tclfleet keys new` (the one without .pub)")
    alpha: str | float = "flat"
    if args.alpha != "flat":
        try:
            alpha = float(args.alpha)
        except ValueError:
            raise UsageError(f"--alpha must be 'flat' or a number, got {args.alpha!r}") from None
    try:
        cfg = CoordinatorConfig(fleet=args.fleet, key=key, mode=args.mode, alpha=alpha, speedup=args.speedup,
                                ttl_s=args.ttl, resign_every_s=args.resign, slot_hold_s=args.slot_hold,
                                seq_file=args.seq_file)
    except ValueError as e:
        raise UsageError(str(e)) from None
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise UsageError("--duration must be a positive number of seconds")
    timeout = connect_timeout(args)
    if args.metrics_port is not None and not 0 <= args.metrics_port <= 65535:
        raise UsageError(f"--metrics-port must be a TCP port in [0, 65535], got {args.metrics_port}")
    def zcfg():
        return zenoh_config(args.zenoh_config, mode=None if args.zenoh_config else "client", connect=args.connect or None)

    try:
        zcfg()  # validate the file (and the endpoints on top of it) before anything starts
    except ConfigError as e:
        raise UsageError(str(e)) from None
    except Exception as e:   # zenoh.ZError: a value of the JSON5 file zenoh refuses
        raise UsageError(f"--zenoh-config {args.zenoh_config}: {one_line(e)}") from None
    follower = None
    if args.follow:
        from .follow import LiveFollower

        if not (math.isfinite(args.window) and args.window > 0 and args.pjm_time_scale > 0):
            raise UsageError("--window and --pjm-time-scale must be positive")
        day = int(args.pjm_day) if args.pjm_day.isdigit() else args.pjm_day
        try:
            follower = LiveFollower.pjm(window_s=args.window, day=day, time_scale=args.pjm_time_scale)
        except ValueError as e:
            raise UsageError(f"--pjm-day: {e}") from None
    regulator = None
    if args.regulate:
        from .regsignal import SignalError, parse_signal
        from .regulate import LiveRegulator

        try:
            regulator = LiveRegulator(parse_signal(args.regulate), capacity_frac=args.capacity,
                                      capacity_kW=args.capacity_kw, period_s=args.signal_period)
        except (SignalError, ValueError) as e:
            raise UsageError(f"--regulate: {e}") from None
        cfg.mode = "regulate"
    from .requests import load_operator_keys

    try:
        operators = load_operator_keys(args.operator_pub or [], key)
    except ValueError as e:
        raise UsageError(f"--operator-key: {e}") from None
    vcfg = None
    if args.openadr_vtn:
        from .openadr_config import ven_settings

        vcfg = ven_settings(args)          # UsageError naming the flag or field; needs the [openadr] extra
        if regulator is None:              # regulates only while an event is active, at the committed capacity
            from .dispatch import idle_signal
            from .regulate import LiveRegulator

            try:
                regulator = LiveRegulator(idle_signal(), capacity_frac=args.capacity, capacity_kW=args.capacity_kw,
                                          period_s=args.signal_period)
            except ValueError as e:
                raise UsageError(f"--capacity: {e}") from None
    if args.metrics_port:   # a port someone holds is bad input (exit 2), named before the router is waited for
        _check_port(args.metrics_port, args.metrics_addr)
    reach(zcfg, timeout)   # before the store is created: an unreachable router leaves nothing behind (exit 3)
    Path(args.store).parent.mkdir(parents=True, exist_ok=True)
    store = TelemetryStore(args.store)
    run_id = store.begin_run(args.name, kind="coordinator", meta={"fleet": args.fleet, "mode": args.mode})
    sink, tap = store.sink(run_id), None
    if args.metrics_port is not None:
        from .openmetrics import RecordTap

        tap = RecordTap(speedup=cfg.speedup)   # sees the signal frames and telemetry: capacity and live score
        sink = tap.tee(sink)
    done, reload = threading.Event(), threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: done.set())
    # SIGHUP (systemctl reload): the key file is read again and, if it holds a new key, every
    # command and signal frame is signed with it from now on (a key rotation; PROTOCOL.md §3)
    signal.signal(signal.SIGHUP, lambda *_: reload.set())
    coord = Coordinator(cfg, zcfg, sink=sink, follower=follower, regulator=regulator, operators=operators)
    exporter = None
    if tap is not None:   # bound before the coordinator starts: a port in use stops nothing half-started
        from .openmetrics import FleetCollector, serve

        try:
            exporter = serve(FleetCollector(coord.intake, tap=tap), args.metrics_port, args.metrics_addr)
        except OSError as e:
            store.end_run(run_id, {"error": f"metrics endpoint: {e}"})
            store.close()
            raise UsageError(f"--metrics-port {args.metrics_port} / --metrics-addr {args.metrics_addr}: {e}") from None
    ven = None
    if vcfg is not None:
        from .openadr_ven import VEN

        ven = VEN(coord, vcfg)          # sets coord.dispatch: before coord.start()
    try:
        coord.start()
    except RuntimeError as e:   # open_session gave up: the router went away since reach()
        if exporter is not None:
            exporter.close()
        store.end_run(run_id, {"error": f"router unreachable: {one_line(e)}"})
        store.close()
        raise Unreachable(one_line(e)) from None
    if ven is not None:
        ven.start()
    print(f"coordinator of fleet {args.fleet!r} up; store {args.store} run {run_id}", flush=True)
    if exporter is not None:
        print(f"metrics: {exporter.url}", flush=True)
    t0 = time.monotonic()
    rc = 0
    try:
        while not done.wait(1.0):
            if reload.is_set():      # within a second of the SIGHUP
                reload.clear()
                _reload_key(coord, args.key)
            if args.duration is not None and time.monotonic() - t0 >= args.duration:
                break
            dead = [name for name, part in (("coordinator", coord), ("openadr", ven))
                    if part is not None and hasattr(part, "healthy") and not part.healthy()]
            if dead:
                # a worker thread ended although the process is up: exit non-zero, so that its
                # supervisor (systemd Restart=on-failure) restarts it, rather than a half-dead service
                print(f"tclfleet coordinator: the {', '.join(dead)} thread ended unexpectedly (see the log); "
                      "exiting 1 for a restart", file=sys.stderr, flush=True)
                rc = 1
                break
    finally:
        if exporter is not None:
            exporter.close()
        if ven is not None:
            ven.stop()
        coord.stop()
        metrics = {"live": len(coord.view.live), "commands": coord.view.commands,
                   "counters": dict(coord.view.counters)}
        if ven is not None:
            metrics["openadr"] = ven.summary()
            print(f"openadr: {metrics['openadr']}")
        if follower is not None:
            store.add_windows(run_id, [w.__dict__ for w in follower.windows])
            metrics["load_following"] = follower.summary()
            print(f"load following: {metrics['load_following']}")
        store.end_run(run_id, metrics)
        store.close()
    print(f"coordinator stopped: {coord.view.commands} commands, {len(coord.view.live)} live agents")
    return rc
