"""The ``tclfleet`` command: one entry point, a subcommand per part of the system.

Each subcommand lives beside the code it drives and exposes ``register(subparsers)``; this
module only collects them. Misuse exits with code 2 and a message naming what was wrong.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from tclfleet.errors import UsageError  # noqa: F401  (re-exported: subcommands raise it)

# (module, ...) each providing register(subparsers) -> None; order is the --help order
SUBCOMMAND_MODULES = [
    "tclfleet.sim.cli",        # simulate, reproduce
    "tclfleet.sim.regulate_cli",  # regulate
    "edge_agent.cli",          # agent
    "coordinator.cli",         # keys, delay, dnn, loadfollow, report
    "coordinator.service_cli",  # coordinator (the networked service)
    "tclfleet.deploy.cli",     # deploy certs|init|install|router|check
    "tclfleet.firmware.cli",   # flash, firmware, bridge
    "tclfleet.fleet.cli",      # fleet run, fleet report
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
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        rc = args.func(args)
    except UsageError as e:
        print(f"tclfleet {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
