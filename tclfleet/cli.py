"""The ``tclfleet`` command: one entry point, a subcommand per part of the system.

Each subcommand lives beside the code it drives and exposes ``register(subparsers)``; this
module only collects them, and applies one error policy to all of them (README "Exit codes"):
bad input (a :class:`UsageError`, an unknown value of a documented environment variable) is one
line naming the thing, exit 2; a router or broker that cannot be reached
(:class:`~tclbase.cliutil.Unreachable`) is one line, exit 3; any other exception is one line
naming its type, exit 1. No traceback and no foreign source paths (zenoh's Rust paths) unless
``-vv`` (DEBUG), which shows the traceback.

Importing this module and building the parser pulls no optional extra (torch, scipy, matplotlib):
a subcommand imports what it drives inside its handler, and declares the modules of extras it needs
with ``set_defaults(needs=(...))``, so that on a base (edge) install it exits 2 naming the extra.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys

from tclbase.cliutil import EXIT_ERROR, EXIT_INTERRUPTED, EXIT_UNREACHABLE, EXIT_USAGE, Unreachable, one_line
from tclbase.errors import MODULE_EXTRA, MissingExtra, UsageError, missing_modules, require

__all__ = ["UsageError", "build_parser", "main"]  # UsageError re-exported (it lives in tclbase.errors)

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
    from tclbase import __version__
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


# the documented environment variables with a closed set of values: variable -> (values, meaning)
ENV_CHOICES: dict[str, tuple[tuple[str, ...], str]] = {
    "TCLFLEET_LOG_LEVEL": (("debug", "info", "warning", "error", "critical"), "the stderr log level"),
    "TCLFLEET_NUMBA": (("0", "1"), "0 forbids the compiled simulator kernels, 1 forces them"),
}


def check_env(environ: dict[str, str] | None = None) -> None:
    """An unknown value of a variable of :data:`ENV_CHOICES` is a :class:`UsageError` naming the
    variable and the values it takes (an empty value counts as unset)."""
    env = os.environ if environ is None else environ
    for name, (values, meaning) in ENV_CHOICES.items():
        v = env.get(name, "")
        if v.strip() and v.strip().lower() not in values:
            raise UsageError(f"environment variable {name}={v!r}: unknown value; use one of "
                             f"{', '.join(values)} ({meaning}), or leave it unset")


def _bad_endpoint(e: BaseException) -> bool:
    """zenoh's parser refused an endpoint (from a command that did not check its flags itself)."""
    return "Endpoints must be of the form" in str(e)


def _unreachable(e: BaseException) -> bool:
    """An exception that says a router or broker could not be reached (an open that gave up)."""
    if isinstance(e, (ConnectionError, TimeoutError)):
        return True
    text = str(e)
    return "Unable to connect to any of" in text or "zenoh.open failed" in text


def main(argv: list[str] | None = None) -> int:
    from tclfleet import logs

    parser = build_parser()
    args = parser.parse_args(argv)
    cmd = args.command

    def fail(msg: str, code: int) -> int:
        print(f"tclfleet {cmd}: error: {msg}", file=sys.stderr)
        return code

    try:
        check_env()
    except UsageError as e:
        return fail(str(e), EXIT_USAGE)
    try:
        env_level = os.environ.get(logs.ENV_LEVEL, "").strip() or None
        level = logs.level_from_args(getattr(args, "verbose", 0) or 0, getattr(args, "log_level", None))
        if env_level and not getattr(args, "verbose", 0) and getattr(args, "log_level", None) is None:
            level = logs.parse_level(env_level)   # TCLFLEET_LOG_LEVEL: the default a flag overrides
    except ValueError as e:
        return fail(f"--log-level: {e}", EXIT_USAGE)
    logs.setup(level)
    debug = level <= logging.DEBUG
    clean = (lambda e: str(e)) if debug else one_line  # noqa: E731
    try:
        needs = getattr(args, "needs", ())
        require(cmd, needs(args) if callable(needs) else needs)
        rc = args.func(args)
    except MissingExtra as e:
        print(e, file=sys.stderr)
        return EXIT_USAGE
    except ModuleNotFoundError as e:  # a module of an extra that no `needs` declared
        top = (e.name or "").partition(".")[0]
        if top not in MODULE_EXTRA or not missing_modules([top]):
            if debug:
                raise
            return fail(f"{type(e).__name__}: {clean(e)} (an internal error; -vv shows the traceback)", EXIT_ERROR)
        print(MissingExtra(cmd, [top]), file=sys.stderr)
        return EXIT_USAGE
    except UsageError as e:
        return fail(clean(e), EXIT_USAGE)
    except Unreachable as e:
        return fail(clean(e), EXIT_UNREACHABLE)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception as e:
        if debug:
            raise
        if _bad_endpoint(e):
            return fail(f"a Zenoh endpoint (--connect / --listen or the Zenoh config) is malformed: {clean(e)}",
                        EXIT_USAGE)
        if _unreachable(e):
            return fail(f"cannot reach the router or broker: {clean(e)}", EXIT_UNREACHABLE)
        return fail(f"{type(e).__name__}: {clean(e)} (an internal error; -vv shows the traceback)", EXIT_ERROR)
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
