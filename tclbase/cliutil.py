"""What every ``tclfleet`` subcommand module does with argparse, said once.

* :func:`command` — a subcommand whose ``--help`` description is its handler's docstring (the
  description lives beside the code it describes) and whose handler and needed extras are set;
* :func:`actions` — a command made of sub-actions (``fleet run|report``, ``deploy init|…``), one
  of which is required;
* :func:`run_folder_args` / :func:`new_run_folder` — ``-o/--out``, ``--overwrite``, ``--no-progress``
  and the rule that an existing run folder is kept unless ``--overwrite``;
* :func:`fleet_args` — ``-c/--config``, ``--fleet``, ``--connect`` and ``--zenoh-config``, the flags
  of every command that joins a fleet over Zenoh (agent, coordinator, gateway, dashboard);
* :func:`load_config` — the ``--config`` TOML file read into its declared type (a bad one: exit 2);
* :func:`json_arg` / :func:`emit` — ``--json``: the command's result as one JSON document on stdout
  (``tclfleet.cli`` sends everything else the handler prints to stderr), else as text;
* :func:`deprecated_alias` — an old spelling of a renamed flag, hidden from ``--help``, still
  accepted with one warning line on stderr;
* :func:`usage_on` — turn the errors of bad input into :class:`~tclbase.errors.UsageError` (exit 2);
* the exit codes (:data:`EXIT_USAGE` 2, :data:`EXIT_UNREACHABLE` 3) and :class:`Unreachable`, and for the
  networked commands :func:`check_endpoints` (a malformed ``--connect`` is exit 2 naming it),
  :func:`reach` (wait at most ``--connect-timeout`` for a router, else :class:`Unreachable`) and
  :func:`one_line` (an error's text without the Rust source paths zenoh appends).

Imports nothing but the standard library, :mod:`tclbase.errors` and :mod:`tclbase.runfolder` at
module level: building the parser stays free of optional extras (zenoh is imported by the helpers
that need it, when called).
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar

from tclbase.errors import UsageError
from tclbase.runfolder import check_run_folder

Handler = Callable[[argparse.Namespace], int]
T = TypeVar("T")

#: exit codes of every command (docs/cli.md, "Exit codes"): 1 is an unexpected internal error
EXIT_OK, EXIT_ERROR, EXIT_USAGE, EXIT_UNREACHABLE, EXIT_INTERRUPTED = 0, 1, 2, 3, 130
#: how long ``tclfleet agent`` / ``coordinator`` wait for a router by default (``--connect-timeout``)
DEFAULT_CONNECT_TIMEOUT_S = 10.0


class Unreachable(Exception):
    """A router or broker the command needs could not be reached: one line, exit code 3."""


_RUST_AT = re.compile(r"\s+at\s+\S+\.rs:\d+\.?")


def one_line(e: BaseException | str) -> str:
    """An error's message on one line, without the source paths of zenoh's build machine (``at
    /root/.cargo/....rs:447.``) and with zenoh's ``Json5Err(Message { msg: "..." })`` reduced to its msg."""
    text = str(e)
    m = re.search(r'msg: "((?:[^"\\]|\\.)*)"', text)
    if m:
        text = m.group(1)
    text = " ".join(_RUST_AT.sub("", text).split())
    if isinstance(e, BaseException) and not text:
        return type(e).__name__
    return text


def describe(func: Handler) -> str | None:
    """A handler's docstring as one paragraph (argparse re-wraps it to the terminal)."""
    return " ".join((func.__doc__ or "").split()) or None


def command(sub: argparse._SubParsersAction, name: str, func: Handler, help: str,
            needs: tuple[str, ...] | Callable[[argparse.Namespace], tuple[str, ...]] = ()) -> argparse.ArgumentParser:
    """Add subcommand ``name`` run by ``func``; ``needs``: modules of extras it imports (checked by
    ``tclfleet.cli`` before ``func`` runs, exit 2 naming the extra), or a function of the parsed
    arguments giving them (what a flag such as ``--no-plots`` spares)."""
    p = sub.add_parser(name, help=help, description=describe(func))
    p.set_defaults(func=func, **({"needs": needs} if needs else {}))
    return p


def actions(sub: argparse._SubParsersAction, name: str, help: str, description: str,
            dest: str) -> argparse._SubParsersAction:
    """Add command ``name`` made of required sub-actions (stored in ``dest``); returns their subparsers."""
    p = sub.add_parser(name, help=help, description=description)
    acts = p.add_subparsers(dest=dest, metavar="ACTION")
    acts.required = True
    return acts


def run_folder_args(p: argparse.ArgumentParser, default: str = "runs/<name>") -> None:
    """``-o/--out`` (a run folder, default ``runs/<name>``), ``--overwrite``, ``--no-progress`` and ``--json``."""
    p.add_argument("-o", "--out", help=f"run folder to write (default: {default})")
    p.add_argument("--overwrite", action="store_true", help="replace an existing run folder")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    json_arg(p)


ZENOH_CONFIG_HELP = "Zenoh JSON5 config (TLS, user/password) — deploy/ ships examples"
CONNECT_HELP = "Zenoh router endpoint, e.g. tcp/127.0.0.1:7447 (repeatable)"


def fleet_args(p: argparse.ArgumentParser, fleet: str, config: str | None = None, prefix: str = "") -> None:
    """The flags of a command that joins a fleet over Zenoh, one spelling and meaning everywhere:
    ``-c/--config FILE`` (help ``config``; none if ``None``), ``--fleet`` (help ``fleet``),
    ``--connect ENDPOINT`` (repeatable) and ``--zenoh-config FILE``; ``prefix`` starts the help
    of the last two (``"live: "``: what they are for)."""
    if config is not None:
        p.add_argument("-c", "--config", metavar="FILE", help=config)
    p.add_argument("--fleet", help=fleet)
    p.add_argument("--connect", action="append", metavar="ENDPOINT", help=prefix + CONNECT_HELP)
    p.add_argument("--zenoh-config", metavar="FILE", help=prefix + ZENOH_CONFIG_HELP)


def load_config(path: str | None, type_: type[T]) -> tuple[T, Path]:
    """The ``--config`` file ``path`` read into ``type_`` (``type_()``, its defaults, when no file
    is given) and the folder its relative paths start from; a bad file is a :class:`UsageError`
    naming the file and the field (exit 2)."""
    from tclbase.schema import SchemaError, load_toml

    if not path:
        return type_(), Path(".")
    try:
        return load_toml(path, type_), Path(path).parent
    except SchemaError as e:
        raise UsageError(str(e)) from None


def json_arg(p: argparse.ArgumentParser) -> None:
    """``--json``: print the result as one JSON document on stdout (see :func:`emit`)."""
    p.add_argument("--json", action="store_true",
                   help="print the result as one JSON document on stdout (logs, progress and notes go to stderr)")


def emit(args: argparse.Namespace, doc: Any, text: str | None = None) -> None:
    """A command's result: with ``--json`` kept as ``args.json_doc`` for ``tclfleet.cli`` to print
    as the one document on stdout once the handler is done; else ``text`` (if any) printed."""
    if getattr(args, "json", False):
        args.json_doc = doc
    elif text is not None:
        print(text, flush=True)


class _Aliased:
    """Mixed into the class of an action that has deprecated spellings (``deprecated``: old -> new)."""

    deprecated: dict[str, str]

    def __call__(self, parser, namespace, values, option_string=None):
        new = self.deprecated.get(option_string or "")
        if new is not None:
            print(f"{parser.prog}: warning: {option_string} is deprecated; use {new}", file=sys.stderr)
        super().__call__(parser, namespace, values, option_string)   # type: ignore[misc]


def deprecated_alias(p: argparse.ArgumentParser, old: str, new: str) -> None:
    """Accept ``old`` as a spelling of the option ``new`` of ``p`` (already added): the same action
    (so a required ``new`` is satisfied by ``old``), absent from ``--help`` and from shell
    completion, and one warning line on stderr each time it is used."""
    target = p._option_string_actions[new]
    if old in p._option_string_actions:
        raise ValueError(f"{p.prog}: {old} is already an option")
    if not isinstance(target, _Aliased):
        target.__class__ = type(f"Aliased{type(target).__name__}", (_Aliased, type(target)), {})
        target.deprecated = {}  # type: ignore[attr-defined]
    target.deprecated[old] = new  # type: ignore[attr-defined]
    p._option_string_actions[old] = target


def deprecated_spellings(p: argparse.ArgumentParser) -> dict[str, str]:
    """The deprecated spellings ``p`` accepts: old -> new."""
    return {old: new for a in p._actions if isinstance(a, _Aliased) for old, new in a.deprecated.items()}


def new_run_folder(out: str | None, name: str, overwrite: bool) -> Path:
    """The run folder to write: ``out`` or ``runs/<name>``; an existing one only with ``overwrite``
    and only if this tool wrote it (:func:`tclbase.runfolder.check_run_folder`; else a
    :class:`UsageError` naming the path, exit 2) — checked before the run starts."""
    path = Path(out or Path("runs") / name)
    check_run_folder(path, overwrite)
    return path


@contextmanager
def usage_on(*errors: type[BaseException], prefix: str = "") -> Iterator[None]:
    """Inside the block, any of ``errors`` becomes a :class:`UsageError` (exit 2) with its message."""
    try:
        yield
    except errors as e:
        raise UsageError(f"{prefix}{e}") from None


def connect_timeout_arg(p: argparse.ArgumentParser, what: str) -> None:
    """``--connect-timeout S``: how long to wait for the first router (exit 3 after)."""
    p.add_argument("--connect-timeout", type=float, metavar="S",
                   help=f"wait at most S seconds for {what} to reach a --connect endpoint (default "
                        f"{DEFAULT_CONNECT_TIMEOUT_S:g}, at most --duration); unreachable: exit code 3")


def connect_timeout(args: argparse.Namespace) -> float:
    """The connection wait of ``args``: ``--connect-timeout`` (positive, finite: else exit 2) or
    the default, and never longer than ``--duration`` when that is given."""
    t = getattr(args, "connect_timeout", None)
    if t is None:
        t = DEFAULT_CONNECT_TIMEOUT_S
    elif not (math.isfinite(t) and t > 0):
        raise UsageError(f"--connect-timeout must be a positive number of seconds, got {t:g}")
    d = getattr(args, "duration", None)
    if d is not None and math.isfinite(d) and d > 0:
        t = min(t, d)
    return float(t)


def check_endpoints(flag: str, endpoints: list[str] | None) -> None:
    """Each of ``endpoints`` parses as a Zenoh endpoint (``PROTOCOL/ADDRESS``), else a
    :class:`UsageError` naming ``flag`` and the endpoint (exit 2)."""
    import zenoh

    for ep in endpoints or []:
        cfg = zenoh.Config()
        try:
            cfg.insert_json5("connect/endpoints", json.dumps([ep]))
        except Exception as e:   # zenoh.ZError with the parser's message
            raise UsageError(f"{flag} {ep!r}: not a Zenoh endpoint ({one_line(e)}); "
                             f"expected PROTOCOL/ADDRESS, e.g. tcp/127.0.0.1:7447") from None


def _endpoints(cfg: Any) -> list[str]:
    """The connect endpoints of a ``zenoh.Config`` for its own mode (a list, or per-mode table)."""
    try:
        eps = json.loads(cfg.get_json("connect/endpoints"))
    except Exception:
        return []
    if isinstance(eps, dict):
        try:
            mode = json.loads(cfg.get_json("mode")) or "peer"
        except Exception:
            mode = "peer"
        eps = eps.get(mode) or []
    return [str(e) for e in eps or []]


def reach(config_factory: Callable[[], Any], timeout_s: float, what: str = "a router") -> None:
    """Wait at most ``timeout_s`` until one of the connect endpoints of ``config_factory()`` (a
    ``zenoh.Config``) accepts a session, then close it; :class:`Unreachable` (exit 3) naming them
    if none did. Nothing to do for a config without connect endpoints (a peer that only listens
    or scouts).

    The probe is a client session with Zenoh's own connect timeout and no listener: it is what
    bounds the wait (the sessions a command opens afterwards retry with back-off, and a peer
    session opens whether or not it reaches anything)."""
    import zenoh

    cfg = config_factory()
    eps = _endpoints(cfg)
    if not eps:
        return
    ms = max(int(timeout_s * 1000), 1)
    cfg.insert_json5("mode", '"client"')
    cfg.insert_json5("connect/endpoints", json.dumps(eps))
    cfg.insert_json5("listen/endpoints", "[]")
    cfg.insert_json5("connect/timeout_ms", json.dumps({"router": ms, "peer": ms, "client": ms}))
    cfg.insert_json5("connect/exit_on_failure", json.dumps({"router": True, "peer": True, "client": True}))
    try:
        s = zenoh.open(cfg)
    except Exception as e:
        raise Unreachable(f"cannot reach {what} at {', '.join(eps)} within {timeout_s:g} s "
                          f"({one_line(e)}); is it running? (--connect-timeout)") from None
    try:
        s.close()
    except Exception:
        pass
