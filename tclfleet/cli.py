"""The ``tclfleet`` command: one entry point, a subcommand per part of the system.

Each subcommand lives beside the code it drives and exposes ``register(subparsers)``; this
module only collects them. Misuse exits with code 2 and a message naming what was wrong.

Importing this module and building the parser pulls no optional extra (torch, scipy, matplotlib):
a subcommand imports what it drives inside its handler, and declares the modules of extras it needs
with ``set_defaults(needs=(...))``, so that on a base (edge) install it exits 2 naming the extra.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from tclfleet.errors import MODULE_EXTRA, MissingExtra, UsageError, missing_modules, require

__all__ = ["UsageError", "build_parser", "main"]  # UsageError re-exported (it lives in tclfleet.errors)

# (module, ...) each providing register(subparsers) -> None; order is the --help order
SUBCOMMAND_MODULES = [
    "tclfleet.sim.cli",        # simulate, reproduce
    "tclfleet.sim.regulate_cli",  # regulate
    "tclfleet.sim.loadfollow_cli",  # loadfollow
    "edge_agent.cli",          # agent
    "coordinator.cli",         # keys, delay, dnn, report
    "coordinator.service_cli",  # coordinator (the networked service)
    "tclfleet.deploy.cli",     # deploy certs|init|install|router|check
    "tclfleet.firmware.cli",   # flash, firmware, bridge
    "tclfleet.fleet.cli",      # fleet run, fleet report
    "tclfleet.dashboard.cli",  # dashboard (live or replay, in a browser)
    "tclfleet.gateway.cli",    # mqtt-gateway
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="tclfleet",
        description="Demand response with thermostatically controlled loads (TCLs): simulate fleets under the "
                    "distributed-averaging law, run networked edge agents over Zenoh, coordinate them, and "
                    "flash the same law onto an Arduino Uno.",
    )
    from tclfleet import __version__
    parser.add_argument("--version", action="version", version=f"tclfleet {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for mod in SUBCOMMAND_MODULES:
        importlib.import_module(mod).register(sub)
    add_log_flags(parser)
    return parser


def _leaves(parser: argparse.ArgumentParser):
    """The parsers that run a handler: those without subcommands of their own, at any depth."""
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not subs:
        yield parser
    for a in subs:
        for p in dict.fromkeys(a.choices.values()):   # aliases map to the same parser: once each
            yield from _leaves(p)


def add_log_flags(parser: argparse.ArgumentParser) -> None:
    """``-v/--verbose`` and ``--log-level`` on every leaf subcommand that does not define them.
    Only on leaves: argparse lets a subparser's defaults overwrite what a parent parsed, so
    ``tclfleet -v fleet run`` would silently lose the ``-v``."""
    for p in _leaves(parser):
        if p is parser:
            continue
        have = {s for a in p._actions for s in a.option_strings}
        g = p.add_argument_group("logging")
        if not have & {"-v", "--verbose"}:
            g.add_argument("-v", "--verbose", action="count", default=0,
                           help="more log output on stderr: -v INFO, -vv DEBUG (default WARNING)")
        if "--log-level" not in have:
            g.add_argument("--log-level", metavar="LEVEL",
                           help="log level on stderr: debug, info, warning, error, critical (overrides -v)")


def main(argv: list[str] | None = None) -> int:
    from tclfleet import logs

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        level = logs.level_from_args(getattr(args, "verbose", 0) or 0, getattr(args, "log_level", None))
    except ValueError as e:
        print(f"tclfleet {args.command}: error: --log-level: {e}", file=sys.stderr)
        return 2
    logs.setup(level)
    try:
        require(args.command, getattr(args, "needs", ()))
        rc = args.func(args)
    except MissingExtra as e:
        print(e, file=sys.stderr)
        return 2
    except ModuleNotFoundError as e:  # a module of an extra that no `needs` declared
        top = (e.name or "").partition(".")[0]
        if top not in MODULE_EXTRA or not missing_modules([top]):
            raise
        print(MissingExtra(args.command, [top]), file=sys.stderr)
        return 2
    except UsageError as e:
        print(f"tclfleet {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
