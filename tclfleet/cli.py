"""The ``tclfleet`` command: one entry point, a subcommand per part of the system.

Each subcommand lives beside the code it drives and exposes ``register(subparsers)``; this
module only collects them, and applies one error policy to all of them (docs/cli.md, "Exit codes"):
bad input (a :class:`UsageError`, an unknown value of a documented environment variable) is one
line naming the thing, exit 2; a router or broker that cannot be reached
(:class:`~tclbase.cliutil.Unreachable`) is one line, exit 3; any other exception is one line
naming its type, exit 1. No traceback and no foreign source paths (zenoh's Rust paths) unless
``-vv`` (DEBUG), which shows the traceback.

Importing this module and building the parser pulls no optional extra (torch, scipy, matplotlib):
a subcommand imports what it drives inside its handler, and declares the modules of extras it needs
with ``set_defaults(needs=(...))``, so that on a base (edge) install it exits 2 naming the extra.

The logging flags (``-v/-vv``, ``-q``, ``--log-level``) are accepted before the subcommand and
after it, with the same effect (counts add up). With ``--json`` a command's handler runs with its
stdout (Python's and the file descriptor its child processes inherit) sent to stderr, and the
result it gave :func:`tclbase.cliutil.emit` is then printed as the one JSON document on stdout —
on an error, ``{"error": ..., "exit_code": ...}``.
"""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import os
import sys
from contextlib import contextmanager, redirect_stdout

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
    "tclfleet.completion",     # completion (last: it sees the whole tree)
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
    _log_flags(parser, prefix="top_")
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


def _log_flags(p: argparse.ArgumentParser, prefix: str = "") -> None:
    """``-v/--verbose``, ``-q/--quiet`` and ``--log-level`` on ``p`` (those it does not define),
    stored under ``prefix`` + their names."""
    have = {s for a in p._actions for s in a.option_strings}
    g = p.add_argument_group("logging")
    if not have & {"-v", "--verbose"}:
        g.add_argument("-v", "--verbose", dest=f"{prefix}verbose", action="count", default=0,
                       help="more log output on stderr: -v INFO, -vv DEBUG (default WARNING)")
    if not have & {"-q", "--quiet"}:
        g.add_argument("-q", "--quiet", dest=f"{prefix}quiet", action="count", default=0,
                       help="less log output on stderr: -q ERROR, -qq CRITICAL")
    if "--log-level" not in have:
        g.add_argument("--log-level", dest=f"{prefix}log_level", metavar="LEVEL",
                       help="log level on stderr: debug, info, warning, error, critical (overrides -v/-q)")


def add_log_flags(parser: argparse.ArgumentParser) -> None:
    """The logging flags on every leaf subcommand too. The top level's are stored apart
    (``top_verbose``...): argparse lets a subparser's defaults overwrite what a parent parsed, so
    one ``dest`` for both would lose the ``-v`` of ``tclfleet -v fleet run``; :func:`log_level`
    adds them up."""
    for p in _leaves(parser):
        if p is not parser:
            _log_flags(p)


def log_level(args: argparse.Namespace) -> int:
    """The stderr log level of the parsed flags, before and after the subcommand: ``--log-level``
    (the subcommand's over the top level's), else WARNING lowered by each ``-v`` and raised by
    each ``-q``. A bad ``--log-level`` is a ValueError."""
    from tclfleet import logs

    name = getattr(args, "log_level", None) or getattr(args, "top_log_level", None)
    if name is not None:
        return logs.parse_level(name)
    steps = (getattr(args, "verbose", 0) or 0) + (getattr(args, "top_verbose", 0) or 0) \
        - (getattr(args, "quiet", 0) or 0) - (getattr(args, "top_quiet", 0) or 0)
    return {-1: logging.ERROR, 0: logging.WARNING, 1: logging.INFO}.get(
        steps, logging.DEBUG if steps > 1 else logging.CRITICAL)


def _log_flags_given(args: argparse.Namespace) -> bool:
    return any(getattr(args, n, None) for n in ("verbose", "quiet", "log_level", "top_verbose", "top_quiet",
                                                 "top_log_level"))


@contextmanager
def _stdout_to_stderr():
    """Everything printed inside goes to stderr: Python's ``sys.stdout`` and, when stdout is a
    real file descriptor, that descriptor too (what child processes inherit)."""
    sys.stdout.flush()
    saved = fd = None
    try:
        fd, err = sys.stdout.fileno(), sys.stderr.fileno()
    except (AttributeError, OSError, ValueError):   # a test's capture object: no descriptor
        fd = None
    if fd is not None:
        saved = os.dup(fd)
        os.dup2(err, fd)
    try:
        with redirect_stdout(sys.stderr):
            yield
    finally:
        sys.stderr.flush()
        if saved is not None:
            os.dup2(saved, fd)
            os.close(saved)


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
    parser = build_parser()
    args = parser.parse_args(argv)
    rc = _run(args)
    if getattr(args, "json", False):
        doc = getattr(args, "json_doc", None)
        if doc is None:
            doc = {"exit_code": rc} if rc == 0 else {"error": getattr(args, "error", None), "exit_code": rc}
        print(json.dumps(doc, indent=1, default=str), flush=True)
    return rc


def _run(args: argparse.Namespace) -> int:
    """Run the handler of parsed ``args`` under the error policy; its exit code."""
    from tclfleet import logs

    cmd = args.command

    def fail(msg: str, code: int) -> int:
        print(f"tclfleet {cmd}: error: {msg}", file=sys.stderr)
        args.error, args.json_doc = msg, None   # --json: the error is the document
        return code

    try:
        check_env()
    except UsageError as e:
        return fail(str(e), EXIT_USAGE)
    try:
        env_level = os.environ.get(logs.ENV_LEVEL, "").strip() or None
        level = log_level(args)
        if env_level and not _log_flags_given(args):
            level = logs.parse_level(env_level)   # TCLFLEET_LOG_LEVEL: the default a flag overrides
    except ValueError as e:
        return fail(f"--log-level: {e}", EXIT_USAGE)
    logs.setup(level)
    debug = level <= logging.DEBUG
    clean = (lambda e: str(e)) if debug else one_line  # noqa: E731
    try:
        needs = getattr(args, "needs", ())
        require(cmd, needs(args) if callable(needs) else needs)
        if getattr(args, "json", False):
            with _stdout_to_stderr():
                rc = args.func(args)
        else:
            rc = args.func(args)
    except MissingExtra as e:
        print(e, file=sys.stderr)
        args.error = str(e)
        return EXIT_USAGE
    except ModuleNotFoundError as e:  # a module of an extra that no `needs` declared
        top = (e.name or "").partition(".")[0]
        if top not in MODULE_EXTRA or not missing_modules([top]):
            if debug:
                raise
            return fail(f"{type(e).__name__}: {clean(e)} (an internal error; -vv shows the traceback)", EXIT_ERROR)
        print(MissingExtra(cmd, [top]), file=sys.stderr)
        args.error = str(MissingExtra(cmd, [top]))
        return EXIT_USAGE
    except UsageError as e:
        return fail(clean(e), EXIT_USAGE)
    except Unreachable as e:
        return fail(clean(e), EXIT_UNREACHABLE)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        args.error = "interrupted"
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
