"""``tclbase.atomic.atomic_write``: the file appears whole with its mode, is never clobbered
unless asked, and a failed write leaves the old file and no temporary behind."""

from __future__ import annotations

import os
import stat

import pytest

from tclbase.atomic import atomic_write


def mode(p) -> int:
    return stat.S_IMODE(os.stat(p).st_mode)


def test_modes_and_no_clobber(tmp_path):
    p = tmp_path / "f"
    atomic_write(p, b"one", 0o600)
    assert p.read_bytes() == b"one" and mode(p) == 0o600
    with pytest.raises(FileExistsError):
        atomic_write(p, b"two", 0o600)
    assert p.read_bytes() == b"one"
    atomic_write(p, b"three", 0o644, overwrite=True)
    assert p.read_bytes() == b"three" and mode(p) == 0o644
    assert [x.name for x in tmp_path.iterdir()] == ["f"]


def test_failed_write_leaves_the_old_file(tmp_path, monkeypatch):
    p = tmp_path / "f"
    atomic_write(p, b"old", 0o600)

    def full(fd):
        raise OSError(28, "No space left on device")
    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(OSError, match="No space"):
        atomic_write(p, b"new", 0o600, overwrite=True)
    assert p.read_bytes() == b"old" and [x.name for x in tmp_path.iterdir()] == ["f"]
