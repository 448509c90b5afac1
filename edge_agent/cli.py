"""``tclfleet agent``: run one edge agent (TOML config + flags + Zenoh JSON5 config)."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from pathlib import Path

from tclbase.cliutil import (
    Unreachable,
    check_endpoints,
    command,
    connect_timeout,
    connect_timeout_arg,
    fleet_args,
    one_line,
    reach,
)
from tclbase.errors import UsageError


def register(sub: argparse._SubParsersAction) -> None:
    p = command(sub, "agent", _agent, "run one networked edge agent (a TCL gossiping over Zenoh)")
    fleet_args(p, "fleet name (default: 'default')", "agent TOML file")
    p.add_argument("--id", help="agent id ([A-Za-z0-9_.-]{1,64})")
    p.add_argument("--neighbours", help="comma-separated neighbour ids")
    p.add_argument("--f", type=float, help="natural switching frequency, Hz")
    p.add_argument("--d", type=float, help="duty cycle in (0, 1)")
    p.add_argument("--algorithm", choices=["ratio", "laplace", "wmsr"], help="consensus algorithm")
    p.add_argument("--gossip-period", type=float, help="gossip round period, wall seconds")
    p.add_argument("--speedup", type=float, help="fleet clock speed-up factor")
    p.add_argument("--epoch", type=float, help="fleet clock zero, unix seconds (default: now)")
    p.add_argument("--telemetry-hz", type=float, help="telemetry publish rate, Hz")
    p.add_argument("--initial-mode", choices=["free", "sync"], help="mode before any command")
    p.add_argument("--faults", help="TOML file with a [faults] table (edge_agent/faults.py)")
    p.add_argument("--command-key", metavar="FILE", help="key file of `tclfleet keys new` used to verify commands (give agents "
                                         "the .pub of an Ed25519 key; a secret key file must be 0600)")
    p.add_argument("--state-dir", help="directory keeping the last accepted command/signal sequence numbers, so "
                                       "a restarted agent still rejects replays (agent.state_dir; default with a "
                                       "command key: $XDG_STATE_HOME/tclfleet/agent-ID, ~/.local/state/... or, "
                                       "as root, /var/lib/tclfleet/agent-ID)")
    p.add_argument("--zenoh-mode", choices=["peer", "client"], help="Zenoh mode (overrides the JSON5 file)")
    p.add_argument("--listen", action="append", metavar="ENDPOINT", help="Zenoh endpoint to listen on (repeatable)")
    p.add_argument("--duration", type=float, help="stop after this many seconds (default: run until signalled)")
    connect_timeout_arg(p, "the agent")
    p.add_argument("--status-every", type=float, default=0.0,
                   help="print a JSON status line every this many seconds (0: never)")


def _merge(args: argparse.Namespace) -> tuple[dict, Path | None]:
    from tclbase.errors import ConfigError

    from .config import load_toml
    data: dict = {}
    base = None
    if args.config:
        try:
            data = load_toml(args.config)
        except ConfigError as e:
            raise UsageError(str(e)) from None
        base = Path(args.config).resolve().parent
    sec = lambda name: data.setdefault(name, {})  # noqa: E731
    if args.id is not None:
        sec("agent")["id"] = args.id
    if args.fleet is not None:
        sec("agent")["fleet"] = args.fleet
    if args.neighbours is not None:
        sec("agent")["neighbours"] = [n for n in args.neighbours.split(",") if n]
    if args.initial_mode is not None:
        sec("agent")["initial_mode"] = args.initial_mode
    for flag, s, k in (("f", "tcl", "f"), ("d", "tcl", "d"), ("algorithm", "consensus", "algorithm"),
                       ("gossip_period", "consensus", "gossip_period_s"), ("speedup", "clock", "speedup"),
                       ("epoch", "clock", "epoch"), ("telemetry_hz", "telemetry", "rate_hz")):
        v = getattr(args, flag)
        if v is not None:
            sec(s)[k] = v
    if args.command_key is not None:
        sec("command")["key_file"] = str(Path(args.command_key).resolve())
    if args.state_dir is not None:
        sec("agent")["state_dir"] = str(Path(args.state_dir).resolve())
    if args.faults:
        from tclbase.errors import ConfigError
        from tclbase.schema.configs import FaultsFile

        from .config import load_toml
        try:
            fdata = load_toml(args.faults, FaultsFile)
        except ConfigError as e:
            raise UsageError(str(e)) from None
        data["faults"] = fdata.get("faults", {})
    z = sec("zenoh")
    if args.zenoh_config:
        z["config"] = str(Path(args.zenoh_config).resolve())
    elif "config" in z and base is not None and not Path(z["config"]).is_absolute():
        z["config"] = str(base / z["config"])
    if args.zenoh_mode:
        z["mode"] = args.zenoh_mode
    if args.connect:
        z["connect"] = args.connect
    if args.listen:
        z["listen"] = args.listen
    return data, base


def default_state_dir(leaf: str, environ: dict | None = None, euid: int | None = None) -> Path:
    """Where an agent (``leaf`` ``agent-<id>``) or a bridge (``bridge-<prefix>``) with a command key
    keeps its sequence state when none is set (docs/security.md, "Across restarts"):
    ``$TCLFLEET_STATE_DIR/<leaf>`` when set (the units set it), else ``/var/lib/tclfleet/<leaf>``
    for root, else ``$XDG_STATE_HOME/tclfleet/<leaf>`` (``~/.local/state`` when unset)."""
    import os

    env = os.environ if environ is None else environ
    if env.get("TCLFLEET_STATE_DIR"):
        return Path(env["TCLFLEET_STATE_DIR"]) / leaf
    if (os.geteuid() if euid is None else euid) == 0:
        return Path("/var/lib/tclfleet") / leaf
    base = env.get("XDG_STATE_HOME") or str(Path(env.get("HOME") or Path.home()) / ".local" / "state")
    return Path(base) / "tclfleet" / leaf


def _check_keys(cfg) -> None:
    """Load the command key and the sequence state now, so a bad or exposed key file, or an
    unreadable state file, is an exit 2 naming the file rather than commands silently ignored."""
    from .fleetkeys import load_key
    from .verifier import SeqStore

    if cfg.command_key_file:
        key = load_key(cfg.command_key_file)
        if cfg.command_next_key_file:
            nxt = load_key(cfg.command_next_key_file)
            if nxt.kid == key.kid:
                raise ValueError(f"command.next_key_file {cfg.command_next_key_file}: its key id {nxt.kid!r} is "
                                 "the current key's: a rotation needs a new key id")
    if cfg.state_dir:
        sd = Path(cfg.state_dir)
        try:
            sd.mkdir(parents=True, exist_ok=True, mode=0o700)
        except OSError as e:
            raise ValueError(f"agent.state_dir {sd}: cannot create: {e.strerror}") from None
        SeqStore(sd / f"{cfg.fleet}.lastseq.json")


def _agent(args: argparse.Namespace) -> int:
    """Run one edge agent: its thermal model, its consensus on the switching frequency (ratio
    consensus with running sums, or plain Laplacian averaging) with its neighbours over Zenoh, and
    the distributed-averaging switching law against the fleet clock. Settings come from a TOML file
    (see edge_agent/examples/agent.toml) and are overridden by flags. Key expressions and wire
    schemas: edge_agent/PROTOCOL.md."""
    from tclbase.errors import ConfigError
    from tclbase.zsession import zenoh_config

    from .config import agent_config
    from .worker import Worker

    data, base = _merge(args)
    timeout = connect_timeout(args)
    z = data.get("zenoh", {})
    try:
        cfg = agent_config(data, base)   # checks the file's types first (zenoh.connect is an array)
    except (ConfigError, ValueError) as e:
        raise UsageError(str(e)) from None
    for key in ("connect", "listen"):    # a malformed endpoint: exit 2 naming the flag (or the file's field)
        check_endpoints(f"--{key}" if getattr(args, key) else f"zenoh.{key}", z.get(key))
    if (cfg.command_key_file or cfg.command_key is not None) and not cfg.state_dir:
        # replay protection by default: a captured command replayed after a restart is refused
        import dataclasses

        cfg = dataclasses.replace(cfg, state_dir=str(default_state_dir(f"agent-{cfg.id}")))
        print(f"tclfleet agent: sequence state in {cfg.state_dir} (agent.state_dir / --state-dir to choose)",
              file=sys.stderr)
    try:
        factory = lambda: zenoh_config(z.get("config"), z.get("mode"), z.get("connect"), z.get("listen"))  # noqa: E731
        factory()  # fail early (exit 2) on a bad JSON5 file
        _check_keys(cfg)
    except (ConfigError, ValueError) as e:   # KeyFileError and unreadable state are ValueErrors
        raise UsageError(str(e)) from None
    except Exception as e:                   # zenoh.ZError: a value the file's JSON5 holds that zenoh refuses
        raise UsageError(f"zenoh config: {one_line(e)}") from None
    reach(factory, timeout)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    w = Worker(factory, session_mode="shared").start()
    try:
        a = w.add_agent(cfg)
    except RuntimeError as e:   # open_session gave up: the router went away since reach()
        w.stop()
        raise Unreachable(one_line(e)) from None
    print(json.dumps({"agent": cfg.id, "fleet": cfg.fleet, "neighbours": cfg.neighbours, "f_nat": cfg.f,
                      "algorithm": cfg.algorithm}), flush=True)
    t_end = time.monotonic() + args.duration if args.duration else None
    try:
        while not stop.is_set():
            wait = args.status_every or 1.0
            if t_end is not None:
                wait = min(wait, max(t_end - time.monotonic(), 0.0))
            stop.wait(wait)
            if args.status_every and not stop.is_set():
                tm = a.telemetry()
                print(json.dumps({"t": tm["t"], "f": tm["f"], "round": tm["cons"]["r"], "D": tm["cons"]["D"],
                                  "s": tm["s"], "T": round(tm["T"], 4), "mode": tm["mode"]}), flush=True)
            if t_end is not None and time.monotonic() >= t_end:
                break
    finally:
        w.stop()
    return 0
