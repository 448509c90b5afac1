"""``tclfleet dashboard``: watch a fleet in a browser, live or from a recorded run."""

from __future__ import annotations

import argparse
import contextlib
import ipaddress
import math
import signal
import sys
import threading
import time

from tclbase.cliutil import command, deprecated_alias, fleet_args
from tclbase.errors import UsageError
from tclfleet.keyflag import load_key_flag


def dashboard_args(p: argparse.ArgumentParser, flag: str = "") -> None:
    """``--host``, ``--port`` (and ``--open``-less: the URL is printed) for a dashboard server."""
    p.add_argument(f"--{flag}host", dest="dashboard_host", default="127.0.0.1",
                   help="address to serve the page on (default 127.0.0.1: this machine only)")
    p.add_argument(f"--{flag}port", dest="dashboard_port", type=int, default=0,
                   help="port (default 0: a free one; the URL with its access token is printed)")


def register(sub: argparse._SubParsersAction) -> None:
    p = command(sub, "dashboard", _run, "watch a fleet in a browser: live over Zenoh, or replay a recorded run")
    p.add_argument("run", nargs="?", help="run folder (or store file) to replay, with a time slider")
    fleet_args(p, "live: fleet name", prefix="live: ")
    p.add_argument("--command-key", dest="key", metavar="FILE",
                   help="live: the fleet's public command key (.pub): commands are verified and shown as valid or "
                        "rejected; without it only what the agents report")
    deprecated_alias(p, "--key", "--command-key")
    p.add_argument("--duration", type=float, help="stop after this many seconds (default: until Ctrl-C)")
    p.add_argument("--step", type=float, default=0.5, help="replay: seconds between frames (default 0.5)")
    dashboard_args(p)


def check_host(host: str) -> None:
    """Refuse a malformed address; warn when the page would be reachable from other machines."""
    try:
        ip = ipaddress.ip_address(host)
    except ValueError:
        if host != "localhost":
            raise UsageError(f"--host must be an IP address or localhost, got {host!r}") from None
        return
    if not ip.is_loopback:
        print(f"warning: serving on {host}: other machines can reach the page (the token still guards it)",
              file=sys.stderr)


def serve_until(server, duration: float | None) -> bool:
    """Block until Ctrl-C / SIGTERM or ``duration`` seconds; False (at once) if a thread of the
    server ended (the CLI then exits 1, for its supervisor to restart it)."""
    done = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: done.set())
    t0 = time.monotonic()
    while not done.wait(0.5):
        if not server.healthy():
            print("dashboard: a server thread ended unexpectedly (see the log); exiting 1", file=sys.stderr,
                  flush=True)
            return False
        if duration is not None and time.monotonic() - t0 >= duration:
            break
    return True


@contextlib.contextmanager
def _bar(desc: str):
    """A progress callback ``progress(t)`` (run time reached, s) drawing a tqdm bar when tqdm is there."""
    try:
        from tqdm import tqdm
    except ImportError:     # a base install: no bar
        yield lambda t: None
        return
    last: list[float | None] = [None]
    with tqdm(desc=desc, unit="s", disable=None, file=sys.stderr) as bar:
        def progress(t: float) -> None:
            if last[0] is not None:
                bar.update(t - last[0])
            last[0] = t
        yield progress


def _run(args: argparse.Namespace) -> int:
    """Serve a local web page showing a fleet: P_agg against baseline and regulation target, the spread
    of the frequency estimates converging (log scale), live membership, every agent's ON/OFF state as a
    grid of LEDs, the temperature band, nemesis windows, commands (valid / rejected) and checker
    verdicts. Give a RUN folder to replay a recorded run with a time slider, or --connect EP --fleet F
    to watch a running fleet live (`tclfleet fleet run --dashboard` opens one for the run it starts).
    The page is served on 127.0.0.1 with an access token in the printed URL and loads nothing from
    outside this server."""
    from .board import Board
    from .server import DashboardServer

    check_host(args.dashboard_host)
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise UsageError("--duration must be a positive number of seconds")
    if not 0 <= args.dashboard_port <= 65535:
        raise UsageError("--port must lie in 0…65535")
    if args.run and (args.connect or args.fleet or args.zenoh_config):
        raise UsageError("give a RUN folder to replay, or --connect/--fleet to watch live, not both")
    feed = None
    if args.run:
        from .replay import replay

        if not (math.isfinite(args.step) and args.step > 0):
            raise UsageError("--step must be a positive number of seconds")
        with _bar("reading the run") as progress:
            board, frames = replay(args.run, step_s=args.step, progress=progress)
        if not frames:
            raise UsageError(f"{args.run}: the run recorded nothing to show")
        server = DashboardServer(board, args.dashboard_host, args.dashboard_port, frames=frames, period_s=args.step,
                                 info={"run": str(args.run)})
    else:
        if not args.fleet or not (args.connect or args.zenoh_config):
            raise UsageError("give a RUN folder, or --fleet F with --connect EP (or --zenoh-config FILE)")
        from tclbase import keyexpr
        from tclbase.errors import ConfigError
        from tclbase.zsession import zenoh_config
        try:
            keyexpr.check_name(args.fleet, "fleet name")
        except ValueError as e:
            raise UsageError(f"--fleet: {e}") from None
        try:
            zenoh_config(args.zenoh_config)
        except ConfigError as e:
            raise UsageError(str(e)) from None
        key = load_key_flag("--command-key", args.key) if args.key else None
        from .live import LiveFeed

        board = Board(args.fleet)
        board.t0 = time.time()
        feed = LiveFeed(board, args.fleet, lambda: zenoh_config(args.zenoh_config,
                                                                mode=None if args.zenoh_config else "client",
                                                                connect=args.connect or None), key=key).start()
        server = DashboardServer(board, args.dashboard_host, args.dashboard_port, info={"fleet": args.fleet})
    server.start()
    print(f"dashboard: {server.url}", flush=True)
    try:
        ok = serve_until(server, args.duration)
    finally:
        server.stop()
        if feed is not None:
            feed.stop()
    return 0 if ok else 1
