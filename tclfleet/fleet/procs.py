"""Child processes of a fleet run: started in their own process group, tracked by pid, always ended.

Every process the harness starts goes through :class:`Supervisor`; on normal exit, on an
exception, on SIGINT/SIGTERM and at interpreter exit it sends SIGCONT (a SIGSTOPped child cannot
die of SIGTERM), SIGTERM, waits, then SIGKILLs what is left — nothing outlives a run.
"""

from __future__ import annotations

import atexit
import json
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


class ForkServer:
    """Client of :mod:`tclfleet.fleet.forkserver`: one preloaded server per supervisor, started on
    first use; children are forked by it, their exits reported back on its stdout."""

    def __init__(self, preload: str, env: dict[str, str], label: str = "", prefix: list[str] | None = None) -> None:
        # prefix: e.g. ``ip netns exec NS``, so the server and every child it forks live in a netns
        argv = list(prefix or []) + [sys.executable, "-m", "tclfleet.fleet.forkserver", preload] + \
            ([label] if label else [])
        self.popen = subprocess.Popen(argv,
                                      stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env,
                                      start_new_session=True)
        self._cv = threading.Condition()
        self._replies: dict[int, dict] = {}
        self.exited: dict[int, int] = {}
        self._ids = 0
        self._dead = False
        first = self.popen.stdout.readline()
        if not first.startswith(b'{"ready"'):
            self.popen.kill()
            raise RuntimeError(f"the fork server did not start (preload {preload!r}): {first[:200]!r}")
        threading.Thread(target=self._read, name="forkserver-reader", daemon=True).start()

    def _read(self) -> None:
        for line in self.popen.stdout:
            try:
                msg = json.loads(line)
            except ValueError:
                continue
            with self._cv:
                if "exited" in msg:
                    self.exited[msg["exited"]] = msg["rc"]
                else:
                    self._replies[msg.get("id")] = msg
                self._cv.notify_all()
        with self._cv:
            self._dead = True
            self._cv.notify_all()

    def fork(self, batch: list[dict]) -> list[int]:
        """Fork one child per entry (``target``, ``args``, ``log``, ``delay_s``); their pids, in order."""
        with self._cv:
            self._ids += 1
            rid = self._ids
            req = json.dumps({"id": rid, "batch": batch}) + "\n"
            try:
                self.popen.stdin.write(req.encode())
                self.popen.stdin.flush()
            except (BrokenPipeError, ValueError):
                raise RuntimeError("the fork server is gone") from None
            if not self._cv.wait_for(lambda: rid in self._replies or self._dead, timeout=30.0 + 0.05 * len(batch)):
                raise RuntimeError("the fork server did not answer in time")
            msg = self._replies.pop(rid, None)
        if msg is None:
            raise RuntimeError("the fork server is gone")
        if "error" in msg:
            for pid in msg.get("pids", []):   # a partial batch is not left running
                try:
                    os.killpg(pid, signal.SIGKILL)
                except (ProcessLookupError, PermissionError):
                    pass
            raise RuntimeError(msg["error"])
        return [int(p) for p in msg["pids"]]

    def alive(self, pid: int) -> bool:
        with self._cv:
            return pid not in self.exited and not self._dead

    def join(self, pid: int, timeout: float) -> bool:
        with self._cv:
            return self._cv.wait_for(lambda: pid in self.exited or self._dead, timeout=timeout)

    def close(self) -> None:
        """Close the server's stdin: it SIGKILLs whatever it still has, then exits."""
        try:
            self.popen.stdin.close()
        except OSError:
            pass
        try:
            self.popen.wait(5.0)
        except subprocess.TimeoutExpired:
            self.popen.kill()
            self.popen.wait(2.0)


class ForkedProc:
    """A process forked by a :class:`ForkServer` (``pid``, ``is_alive``, ``join``)."""

    def __init__(self, server: ForkServer, pid: int) -> None:
        self.server, self.pid = server, pid

    def is_alive(self) -> bool:
        return self.server.alive(self.pid)

    def join(self, timeout: float) -> None:
        self.server.join(self.pid, timeout)


class Supervisor:
    """Starts and tracks child processes; :meth:`shutdown` ends them all (idempotent)."""

    def __init__(self, log_dir: Path | None = None, env: dict[str, str] | None = None) -> None:
        self.children: dict[str, Child] = {}
        self.log_dir = log_dir
        self.env = {**os.environ, **(env or {})}
        self._lock = threading.Lock()
        self._closed = False
        self._servers: dict[tuple[str, ...], ForkServer] = {}   # by argv prefix (one per network namespace)
        atexit.register(self.shutdown)

    def start(self, name: str, role: str, argv: list[str], agents: list[str] | None = None,
              prefix: list[str] | None = None) -> Child:
        """Start ``argv`` (behind ``prefix``, e.g. ``ip netns exec NS``: it execs, so the pid is the
        command's own) as child ``name``."""
        argv = list(prefix or []) + list(argv)
        log = None
        out = subprocess.DEVNULL
        if self.log_dir is not None:
            self.log_dir.mkdir(parents=True, exist_ok=True)
            log = self.log_dir / f"{name}.log"
            out = open(log, "ab")  # noqa: SIM115  (kept open by the child)
        # its name, for its own log files (tclfleet.logs.setup_from_env: RUN/logs/<name>.jsonl)
        env = {**self.env, "TCLFLEET_LOG_NAME": name}
        p = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT,
                             env=env, start_new_session=True)
        if out is not subprocess.DEVNULL:
            out.close()
        c = Child(name, role, argv, p, log, list(agents or []))
        with self._lock:
            if self._closed:
                _end([c], 1.0)
                raise RuntimeError("supervisor is shut down")
            self.children[name] = c
        return c

    def python(self, name: str, role: str, module: str, *args: str, agents: list[str] | None = None,
               prefix: list[str] | None = None) -> Child:
        return self.start(name, role, [sys.executable, "-m", module, *args], agents, prefix=prefix)

    def fork(self, name: str, role: str, target: str, args: list[str], agents: list[str] | None = None,
             delay_s: float = 0.0) -> Child:
        """Start ``target`` (``"module:function"``, called with ``args``) in a process forked from the
        fork server (:mod:`tclfleet.fleet.forkserver`, which has imported
        :mod:`tclfleet.fleet.preload` once): a fast start, and the imported code and data stay
        shared between all such processes."""
        return self.fork_many([(name, role, target, args, agents, delay_s)])[0]

    def fork_many(self, entries: list[tuple[str, str, str, list[str], list[str] | None, float]],
                  prefix: list[str] | None = None) -> list[Child]:
        """Several :meth:`fork` at once, ``(name, role, target, args, agents, delay_s)`` each: forked
        back to back so they share the most memory; each child sleeps its ``delay_s`` first.
        ``prefix`` (``ip netns exec NS``) picks the fork server of that network namespace."""
        with self._lock:
            if self._closed:
                raise RuntimeError("supervisor is shut down")
            key = tuple(prefix or ())
            server = self._servers.get(key)
            if server is None:
                server = self._servers[key] = ForkServer(
                    "tclfleet.fleet.preload", self.env, label=str(self.log_dir) if self.log_dir is not None else "",
                    prefix=list(key))
        logs = []
        for name, *_ in entries:
            log = None
            if self.log_dir is not None:
                self.log_dir.mkdir(parents=True, exist_ok=True)
                log = str(self.log_dir / f"{name}.log")
            logs.append(log)
        pids = server.fork([{"target": t, "args": list(a), "log": log, "delay_s": float(d)}
                            for (_, _, t, a, _, d), log in zip(entries, logs)])
        kids = [Child(name, role, [t, *a], None, Path(log) if log else None, list(ag or []),
                      proc=ForkedProc(server, pid))
                for (name, role, t, a, ag, _), log, pid in zip(entries, logs, pids)]
        with self._lock:
            if self._closed:
                _end(kids, 1.0)
                raise RuntimeError("supervisor is shut down")
            for c in kids:
                self.children[c.name] = c
        return kids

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

    def resources(self) -> dict[str, dict[str, float]]:
        """Per role: live processes, agents, total PSS and private memory (MiB, from smaps_rollup) and
        CPU seconds used so far."""
        tick = os.sysconf("SC_CLK_TCK")
        out: dict[str, dict[str, float]] = {}
        for c in self.children.values():
            if not c.alive():
                continue
            r = out.setdefault(c.role, {"processes": 0, "pss_MiB": 0.0, "private_MiB": 0.0, "cpu_s": 0.0,
                                        "agents": 0})
            r["processes"] += 1
            r["agents"] += len(c.agents)
            try:
                for line in Path(f"/proc/{c.pid}/smaps_rollup").read_text().splitlines():
                    if line.startswith("Pss:"):
                        r["pss_MiB"] += int(line.split()[1]) / 1024
                    elif line.startswith(("Private_Clean:", "Private_Dirty:")):
                        r["private_MiB"] += int(line.split()[1]) / 1024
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
        for server in self._servers.values():
            server.close()


def _signal(c: Child, sig: int) -> None:
    """``sig`` to ``c``'s process group (or to ``c`` alone where it has none of its own)."""
    try:
        os.killpg(c.pid, sig)
    except (ProcessLookupError, PermissionError):
        try:
            os.kill(c.pid, sig)
        except ProcessLookupError:
            pass


def _end(kids: list[Child], timeout: float, kill_wait_s: float = 5.0) -> None:
    """SIGCONT and SIGTERM every live child, wait up to ``timeout`` s for all of them together,
    then SIGKILL every one left in one pass and wait up to ``kill_wait_s`` s for all of them.

    One deadline for the whole set, never one per child: 2,000 agent processes closing their
    sessions at once keep a 2-core machine busy for tens of seconds, and killing and waiting for
    them one by one (2 s each) took ~8 minutes."""
    live = [c for c in kids if c.alive()]
    for c in live:
        for sig in (signal.SIGCONT, signal.SIGTERM):
            _signal(c, sig)
    left = _wait_all(live, timeout)
    for c in left:
        _signal(c, signal.SIGKILL)
    _wait_all(left, kill_wait_s)


def _wait_all(kids: list[Child], timeout: float) -> list[Child]:
    """Wait until every one of ``kids`` has ended or ``timeout`` s have passed; those still alive.
    Once the time is up the rest are only polled (a 50 ms wait each was 100 s for 2,000)."""
    end = time.monotonic() + timeout
    for c in kids:
        left = end - time.monotonic()
        if left > 0:
            c.wait(left)
    return [c for c in kids if c.alive()]


def wait_until(pred, timeout: float, poll: float = 0.05) -> bool:
    """Poll ``pred()`` every ``poll`` s until it is true or ``timeout`` s have passed; its last value."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(poll)
    return bool(pred())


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
