"""Atomic file writes: the one helper behind every file the project must never leave half-written
or briefly readable by others — key files (:mod:`edge_agent.fleetkeys`), the persisted sequence
numbers of signers and verifiers, deployment configuration and certificates (``tclfleet.deploy``)
and trained models (``coordinator.dnn``)."""

from __future__ import annotations

import os
import secrets
from pathlib import Path


def atomic_write(path: str | Path, data: bytes, mode: int = 0o600, overwrite: bool = False) -> None:
    """Write ``data`` to ``path`` atomically with permissions ``mode``.

    The bytes go to a temporary sibling created with ``mode`` (never world-readable in between),
    are fsync'ed, then renamed over ``path`` (``overwrite``) or hard-linked to it (which fails if
    ``path`` exists, so nothing is clobbered even in a race).
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}-{secrets.token_hex(4)}")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, mode)
        if overwrite:
            os.replace(tmp, path)
        else:
            os.link(tmp, path)
            os.unlink(tmp)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    try:
        dfd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except OSError:
        pass

