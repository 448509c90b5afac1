"""Child processes of a fleet run: started in their own process group, tracked by pid, always ended.

Every process the harness starts goes through :class:`Supervisor`; on normal exit, on an
exception, on SIGINT/SIGTERM and at interpreter exit it sends SIGCONT (a SIGSTOPped child cannot
die of SIGTERM), SIGTERM, waits, then SIGKILLs what is left — nothing outlives a run.
"""

from __future__ import annotations

import atexit
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port free on ``host`` right now."""
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


@dataclass
class Child:
    """A started process: ``popen`` (a command line) or ``proc`` (forked from the fork server)."""

    name: str
    role: str                       # router | coordinator | worker
    argv: list[str]
    popen: subprocess.Popen | None
    log: Path | None
    agents: list[str] = field(default_factory=list)
    stopped: bool = False
    proc: Any = None

    @property
    def pid(self) -> int:
        return self.popen.pid if self.popen is not None else self.proc.pid

    def alive(self) -> bool:
        if self.popen is not None:
            return self.popen.poll() is None
        return self.proc.is_alive()

    def wait(self, timeout: float) -> bool:
        """Wait up to ``timeout`` s for the process to end; True if it has."""
        if self.popen is not None:
            try:
                self.popen.wait(timeout)
            except subprocess.TimeoutExpired:
                return False
            return True
        self.proc.join(timeout)
        return not self.proc.is_alive()


def _die_with_parent() -> None:
    """Linux: SIGKILL this process when its parent (the fork server, which itself ends with the
    harness) dies — so even a SIGKILLed harness leaves no agent running."""
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _forked_main(target: str, args: list[str], log: str | None) -> None:
    """Entry of a forked child: own session (process group), output to its log, then ``target``."""
    os.setsid()
    _die_with_parent()
    if log is not None:
        fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        os.dup2(fd, 1)
        os.dup2(fd, 2)
        os.close(fd)
        sys.stdout = os.fdopen(1, "w", buffering=1, closefd=False)
        sys.stderr = os.fdopen(2, "w", buffering=1, closefd=False)
    module, _, func = target.partition(":")
    import importlib

    rc = getattr(importlib.import_module(module), func)(args)
    sys.stdout.flush()
    os._exit(int(rc or 0))


class Supervisor:
    """Starts and tracks child processes; :meth:`shutdown` ends them all (idempotent)."""

    def __init__(self, log_dir: Path | None = None, env: dict[str, str] | None = None) -> None:
        self.children: dict[str, Child] = {}
        self.log_dir = log_dir
        self.env = {**os.environ, **(env or {})}
        self._lock = threading.Lock()
        self._closed = False
        self._ctx = None
        atexit.register(self.shutdown)

    def start(self, name: str, role: str, argv: list[str], agents: list[str] | None = None) -> Child:
        log = None
        out = subprocess.DEVNULL
        if self.log_dir is not None:
            self.log_dir.mkdir(parents=True, exist_ok=True)
            log = self.log_dir / f"{name}.log"
            out = open(log, "ab")  # noqa: SIM115  (kept open by the child)
        p = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT,
                             env=self.env, start_new_session=True)
        if out is not subprocess.DEVNULL:
            out.close()
        c = Child(name, role, argv, p, log, list(agents or []))
        with self._lock:
            if self._closed:
                _end([c], 1.0)
                raise RuntimeError("supervisor is shut down")
            self.children[name] = c
        return c

    def python(self, name: str, role: str, module: str, *args: str, agents: list[str] | None = None) -> Child:
        return self.start(name, role, [sys.executable, "-m", module, *args], agents)

    def fork(self, name: str, role: str, target: str, args: list[str], agents: list[str] | None = None,
             preload: str = "tclfleet.fleet.preload") -> Child:
        """Start ``target`` (``"module:function"``, called with ``args``) in a process forked from a
        fork server that has imported ``preload`` once: a fast start, and the imported code and data
        stay shared between all such processes (~8 MB PSS per agent process instead of ~21 MB)."""
        import multiprocessing as mp

        if self._ctx is None:
            self._ctx = mp.get_context("forkserver")
            self._ctx.set_forkserver_preload([preload])
        log = None
        if self.log_dir is not None:
            self.log_dir.mkdir(parents=True, exist_ok=True)
            log = str(self.log_dir / f"{name}.log")
        p = self._ctx.Process(target=_forked_main, args=(target, list(args), log), name=name, daemon=False)
        p.start()
        c = Child(name, role, [target, *args], None, Path(log) if log else None, list(agents or []), proc=p)
        with self._lock:
            if self._closed:
                _end([c], 1.0)
                raise RuntimeError("supervisor is shut down")
            self.children[name] = c
        return c

    def signal(self, name: str, sig: int) -> bool:
        c = self.children.get(name)
        if c is None or not c.alive():
            return False
        try:
            os.kill(c.pid, sig)
        except ProcessLookupError:
            return False
        if sig == signal.SIGSTOP:
            c.stopped = True
        elif sig == signal.SIGCONT:
            c.stopped = False
        return True

    def kill(self, name: str) -> bool:
        """SIGKILL (no clean-up in the child: its liveliness tokens vanish with its links)."""
        ok = self.signal(name, signal.SIGKILL)
        c = self.children.get(name)
        if ok and c is not None:
            c.wait(5.0)
        return ok

    def terminate(self, name: str, timeout: float = 5.0) -> None:
        c = self.children.get(name)
        if c is not None:
            _end([c], timeout)

    def by_role(self, role: str) -> list[Child]:
        return [c for c in self.children.values() if c.role == role]

    def alive_pids(self) -> list[int]:
        return [c.pid for c in self.children.values() if c.alive()]

    def resources(self) -> dict[str, dict[str, float]]:
        """Per role: live processes, total PSS (MiB, from smaps_rollup) and CPU seconds used so far."""
        tick = os.sysconf("SC_CLK_TCK")
        out: dict[str, dict[str, float]] = {}
        for c in self.children.values():
            if not c.alive():
                continue
            r = out.setdefault(c.role, {"processes": 0, "pss_MiB": 0.0, "cpu_s": 0.0, "agents": 0})
            r["processes"] += 1
            r["agents"] += len(c.agents)
            try:
                for line in Path(f"/proc/{c.pid}/smaps_rollup").read_text().splitlines():
                    if line.startswith("Pss:"):
                        r["pss_MiB"] += int(line.split()[1]) / 1024
                stat = Path(f"/proc/{c.pid}/stat").read_text().rsplit(")", 1)[1].split()
                r["cpu_s"] += (int(stat[11]) + int(stat[12])) / tick
            except (OSError, ValueError, IndexError):
                pass
        return out

    def shutdown(self, timeout: float = 5.0) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            kids = list(self.children.values())
        _end(kids, timeout)


def _end(kids: list[Child], timeout: float) -> None:
    live = [c for c in kids if c.alive()]
    for c in live:
        for sig in (signal.SIGCONT, signal.SIGTERM):
            try:
                os.killpg(c.pid, sig)
            except (ProcessLookupError, PermissionError):
                try:
                    os.kill(c.pid, sig)
                except ProcessLookupError:
                    pass
    end = time.monotonic() + timeout
    for c in live:
        c.wait(max(0.05, end - time.monotonic()))
    for c in live:
        if c.alive():
            try:
                os.killpg(c.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                try:
                    os.kill(c.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
            c.wait(2.0)


def wait_port(port: int, host: str = "127.0.0.1", timeout: float = 10.0) -> bool:
    """True once something accepts TCP connections on ``host:port``."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            with socket.create_connection((host, port), timeout=0.2):
                return True
        except OSError:
            time.sleep(0.05)
    return False
