"""``tclfleet coordinator``: run the networked coordinator of a fleet until Ctrl-C / SIGTERM."""

from __future__ import annotations

import argparse
import math
import signal
import threading
import time
from pathlib import Path

from edge_agent.modes import MODES
from tclfleet.errors import UsageError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "coordinator", help="run the fleet's coordinator (membership, slots, signed α commands, telemetry store)",
        description="Track the live agents of FLEET through their Zenoh liveliness tokens, give them phase slots, "
                    "sign and publish α commands (re-signed before they expire, answered to joiners by a "
                    "queryable), and record telemetry, P_agg, commands and membership in a SQLite store "
                    "(render it with `tclfleet report`).")
    p.add_argument("--fleet", required=True, help="fleet name")
    p.add_argument("--key", required=True, help="signing key file from `tclfleet keys new`")
    p.add_argument("--zenoh-config", help="Zenoh JSON5 config (TLS, user/password) — deploy/ ships examples")
    p.add_argument("--connect", action="append", default=[], help="router endpoint, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--mode", default="desync", choices=list(MODES))
    p.add_argument("--alpha", default="flat", help="'flat' (2π/N, the flattest aggregate) or a phase separation in rad")
    p.add_argument("--speedup", type=float, default=1.0, help="fleet clock speed-up (emulation), default 1")
    p.add_argument("--ttl", type=float, default=30.0, help="command lifetime, s (agents fall back to their "
                                                          "thermostat when it lapses)")
    p.add_argument("--resign", type=float, default=10.0, help="re-sign period, s (< ttl)")
    p.add_argument("--seq-file", help="file keeping the last sequence number across restarts")
    p.add_argument("--store", default="runs/tclfleet.db", help="SQLite telemetry store (default runs/tclfleet.db)")
    p.add_argument("--name", default="coordinator", help="run name in the store")
    p.add_argument("--duration", type=float, help="stop after this many seconds (default: run until stopped)")
    p.add_argument("--follow", choices=["pjm"], help="live load following: a new α every --window s so that "
                                                    "P_norm follows the PJM regulation signal (mapped onto the "
                                                    "fleet's reachable P_norm range)")
    p.add_argument("--window", type=float, default=30.0, help="load-following window, s (default 30)")
    p.add_argument("--regulate", metavar="SIGNAL",
                   help="regulation: sign and publish the signal frame (r, capacity, baseline) every --signal-period "
                        "fleet seconds; SIGNAL is pjm, pjm:YYYY-MM-DD:HH or a CSV 't_s, r' (implies --mode regulate)")
    p.add_argument("--capacity", type=float, default=0.1,
                   help="regulation capacity as a fraction of the fleet's baseline sum(P d) (default 0.1)")
    p.add_argument("--capacity-kw", type=float, help="regulation capacity in kW (instead of --capacity)")
    p.add_argument("--signal-period", type=float, default=2.0, help="fleet seconds between signal frames (default 2)")
    p.add_argument("--pjm-day", default="0", help="PJM column: index or date like 8/1/2017 (default 0)")
    p.add_argument("--pjm-time-scale", type=float, default=1.0, help="PJM signal seconds per wall second")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from edge_agent.auth import KeyFileError, load_key
    from edge_agent.config import ConfigError, zenoh_config

    from .service import Coordinator, CoordinatorConfig
    from .store import TelemetryStore

    if not args.zenoh_config and not args.connect:
        raise UsageError("give --connect ENDPOINT or --zenoh-config FILE")
    try:
        key = load_key(args.key)
    except (KeyFileError, OSError) as e:
        raise UsageError(f"--key {args.key}: {e}") from None
    alpha: str | float = "flat"
    if args.alpha != "flat":
        try:
            alpha = float(args.alpha)
        except ValueError:
            raise UsageError(f"--alpha must be 'flat' or a number, got {args.alpha!r}") from None
    try:
        cfg = CoordinatorConfig(fleet=args.fleet, key=key, mode=args.mode, alpha=alpha, speedup=args.speedup,
                                ttl_s=args.ttl, resign_every_s=args.resign, seq_file=args.seq_file)
    except ValueError as e:
        raise UsageError(str(e)) from None
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise UsageError("--duration must be a positive number of seconds")
    try:
        zenoh_config(args.zenoh_config)  # validate the file before anything starts
    except ConfigError as e:
        raise UsageError(str(e)) from None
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
    Path(args.store).parent.mkdir(parents=True, exist_ok=True)
    store = TelemetryStore(args.store)
    run_id = store.begin_run(args.name, kind="coordinator", meta={"fleet": args.fleet, "mode": args.mode})
    done = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: done.set())
    coord = Coordinator(cfg, lambda: zenoh_config(args.zenoh_config, mode=None if args.zenoh_config else "client",
                                                  connect=args.connect or None), sink=store.sink(run_id),
                        follower=follower, regulator=regulator)
    coord.start()
    print(f"coordinator of fleet {args.fleet!r} up; store {args.store} run {run_id}", flush=True)
    t0 = time.monotonic()
    try:
        while not done.wait(1.0):
            if args.duration is not None and time.monotonic() - t0 >= args.duration:
                break
    finally:
        coord.stop()
        metrics = {"live": len(coord.view.live), "commands": coord.view.commands,
                   "counters": dict(coord.view.counters)}
        if follower is not None:
            store.add_windows(run_id, [w.__dict__ for w in follower.windows])
            metrics["load_following"] = follower.summary()
            print(f"load following: {metrics['load_following']}")
        store.end_run(run_id, metrics)
        store.close()
    print(f"coordinator stopped: {coord.view.commands} commands, {len(coord.view.live)} live agents")
    return 0
