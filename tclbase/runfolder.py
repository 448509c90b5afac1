"""Run folders written atomically: build in a hidden temporary sibling, rename when complete.

A run that fails half-way leaves nothing behind under the final name, nor a temporary or old copy
beside it. Every folder built here holds a marker file, :data:`MARKER`: ``--overwrite`` replaces
only a folder that has one (a run folder this tool wrote). Anything else — a folder of the user's
without the marker, a plain file, a symlink, the current folder or one of its parents, a path
that cannot be created (under a file, in ``/proc``) — is a :class:`RunFolderError`, a
:class:`~tclbase.errors.UsageError` naming the path (exit 2).
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from tclbase.errors import UsageError
from tclbase.jsondoc import numpy_default

#: the file every run folder holds: ``--overwrite`` replaces only a folder that has it
MARKER = ".tclfleet-run"


class RunFolderError(UsageError, FileExistsError):
    """An output folder that must not be written or replaced (exit 2, naming the path)."""


def check_run_folder(final: str | Path, overwrite: bool = False) -> Path:
    """``final`` as an absolute path, if a run folder may be written there.

    Raises :class:`RunFolderError` when it exists (without ``overwrite``), is not a folder this
    tool wrote (no :data:`MARKER`: replaced only with ``overwrite`` and the marker), is the
    current folder or contains it, or has a parent that is not a folder."""
    shown = str(final)
    final = Path(os.path.abspath(final))
    if final.parent == final:
        raise RunFolderError(f"{shown}: the root folder cannot be a run folder")
    cwd = Path(os.path.abspath(os.getcwd()))
    if final == cwd or final in cwd.parents:
        raise RunFolderError(f"{shown}: the current folder{' or one of its parents' if final != cwd else ''} "
                             f"cannot be a run folder (give a new folder, e.g. -o runs/NAME)")
    for p in reversed(final.parents):
        if p.exists() and not p.is_dir():
            raise RunFolderError(f"{shown}: {p} is a file, not a folder")
    if final.is_symlink():
        raise RunFolderError(f"{shown} is a symbolic link; refusing to replace it (remove it or choose another -o)")
    if final.exists():
        if not final.is_dir():
            raise RunFolderError(f"{shown} is a file, not a run folder; refusing to replace it "
                                 f"(remove it or choose another -o)")
        if not overwrite:
            raise RunFolderError(f"run folder {shown} exists (use --overwrite or -o)")
        if not (final / MARKER).is_file():
            raise RunFolderError(f"{shown} is not a run folder written by tclfleet (no {MARKER} in it); "
                                 f"refusing to replace it (remove it yourself or choose another -o)")
    _probe(shown, final.parent)
    return final


def _probe(shown: str, parent: Path) -> None:
    """A folder can be made in ``parent`` (or in its nearest existing ancestor): checked by making
    and removing one, so that a run is refused before it starts, not after."""
    p = parent
    while not p.exists() and p.parent != p:
        p = p.parent
    try:
        os.rmdir(tempfile.mkdtemp(prefix=".tclfleet-probe-", dir=p))
    except OSError as e:
        raise _cannot(shown, e) from None


def is_run_folder(path: str | Path) -> bool:
    """Whether ``path`` is a folder holding the :data:`MARKER` (one this tool wrote)."""
    p = Path(path)
    return p.is_dir() and not p.is_symlink() and (p / MARKER).is_file()


def _cannot(shown: str, e: OSError) -> RunFolderError:
    return RunFolderError(f"{shown}: cannot create the run folder: {e.strerror or e}")


@contextmanager
def atomic_dir(final: str | Path, overwrite: bool = False) -> Iterator[Path]:
    """Yield a temporary folder that becomes ``final`` only if the block succeeds.

    ``final`` is checked by :func:`check_run_folder` first (and again before it is replaced); the
    folder gets :data:`MARKER`. On any failure the temporary folder is removed, and an existing
    ``final`` is left as it was."""
    shown = str(final)
    final = check_run_folder(final, overwrite)
    try:
        final.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.tmp-", dir=final.parent))
    except OSError as e:
        raise _cannot(shown, e) from None
    try:
        try:
            (tmp / MARKER).write_text(json.dumps({"tool": "tclfleet", "created": round(time.time(), 3)}) + "\n")
        except OSError as e:
            raise _cannot(shown, e) from None
        yield tmp
        if final.exists() or final.is_symlink():
            check_run_folder(final, overwrite)   # not swapped for something else meanwhile
            old = final.with_name(f".{final.name}.old-{os.getpid()}")
            final.rename(old)
            try:
                tmp.rename(final)
            except BaseException:
                old.rename(final)   # put the old run back
                raise
            shutil.rmtree(old, ignore_errors=True)
        else:
            tmp.rename(final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def write_json(path: Path, obj: Any) -> None:
    path.write_text(json.dumps(obj, indent=2, sort_keys=True, default=numpy_default) + "\n")
