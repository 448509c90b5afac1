"""What every ``tclfleet`` subcommand module does with argparse, said once.

* :func:`command` — a subcommand whose ``--help`` description is its handler's docstring (the
  description lives beside the code it describes) and whose handler and needed extras are set;
* :func:`actions` — a command made of sub-actions (``fleet run|report``, ``deploy init|…``), one
  of which is required;
* :func:`run_folder_args` / :func:`new_run_folder` — ``-o/--out``, ``--overwrite``, ``--no-progress``
  and the rule that an existing run folder is kept unless ``--overwrite``;
* :func:`usage_on` — turn the errors of bad input into :class:`~tclfleet.errors.UsageError` (exit 2).

Imports nothing but the standard library and :mod:`tclfleet.errors`: building the parser stays free
of optional extras.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from tclfleet.errors import UsageError

Handler = Callable[[argparse.Namespace], int]


def describe(func: Handler) -> str | None:
    """A handler's docstring as one paragraph (argparse re-wraps it to the terminal)."""
    return " ".join((func.__doc__ or "").split()) or None


def command(sub: argparse._SubParsersAction, name: str, func: Handler, help: str,
            needs: tuple[str, ...] = ()) -> argparse.ArgumentParser:
    """Add subcommand ``name`` run by ``func``; ``needs``: modules of extras it imports (checked by
    ``tclfleet.cli`` before ``func`` runs, exit 2 naming the extra)."""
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
    """``-o/--out`` (a run folder, default ``runs/<name>``), ``--overwrite`` and ``--no-progress``."""
    p.add_argument("-o", "--out", help=f"run folder to write (default: {default})")
    p.add_argument("--overwrite", action="store_true", help="replace an existing run folder")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def new_run_folder(out: str | None, name: str, overwrite: bool) -> Path:
    """The run folder to write: ``out`` or ``runs/<name>``; an existing one only with ``overwrite``."""
    path = Path(out or Path("runs") / name)
    if path.exists() and not overwrite:
        raise UsageError(f"run folder {path} exists (use --overwrite or -o)")
    return path


@contextmanager
def usage_on(*errors: type[BaseException], prefix: str = "") -> Iterator[None]:
    """Inside the block, any of ``errors`` becomes a :class:`UsageError` (exit 2) with its message."""
    try:
        yield
    except errors as e:
        raise UsageError(f"{prefix}{e}") from None


def load_key_flag(flag: str, path: str):
    """The key file ``path`` given to ``flag`` (:func:`edge_agent.fleetkeys.load_key`); an unreadable,
    malformed or over-permissive file is a :class:`UsageError` naming the flag (exit 2)."""
    from edge_agent.fleetkeys import KeyFileError, load_key  # here: building the parser imports no agent code

    try:
        return load_key(path)
    except (KeyFileError, OSError) as e:
        raise UsageError(f"{flag} {path}: {e}") from None

