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


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port free on ``host`` right now."""
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


@dataclass
class Child:
    name: str
    role: str                       # router | coordinator | worker
    argv: list[str]
    popen: subprocess.Popen
    log: Path | None
    agents: list[str] = field(default_factory=list)
    stopped: bool = False

    @property
    def pid(self) -> int:
        return self.popen.pid

    def alive(self) -> bool:
        return self.popen.poll() is None


class Supervisor:
    """Starts and tracks child processes; :meth:`shutdown` ends them all (idempotent)."""

    def __init__(self, log_dir: Path | None = None, env: dict[str, str] | None = None) -> None:
        self.children: dict[str, Child] = {}
        self.log_dir = log_dir
        self.env = {**os.environ, **(env or {})}
        self._lock = threading.Lock()
        self._closed = False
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
            try:
                c.popen.wait(5.0)
            except subprocess.TimeoutExpired:
                pass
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
        try:
            c.popen.wait(max(0.05, end - time.monotonic()))
        except subprocess.TimeoutExpired:
            pass
    for c in live:
        if c.alive():
            try:
                os.killpg(c.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
            try:
                c.popen.wait(2.0)
            except subprocess.TimeoutExpired:
                pass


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
