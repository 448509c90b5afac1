"""A minimal fork server for agent processes: import once, then ``os.fork()`` per agent.

    python -m tclfleet.fleet.forkserver PRELOAD_MODULE [LABEL]

``LABEL`` does nothing but show in ``ps`` (the harness passes its run folder): the children share
the server's command line, so ``pgrep -f RUN_FOLDER`` finds every process of a run.

Why not :mod:`multiprocessing`'s ``forkserver``: its children unpickle a process object and re-run
the parent's ``__main__`` before they start, which writes to (and so un-shares) ~4.5 MB of the
inherited heap per child; a bare ``os.fork()`` of the same preloaded server un-shares ~0.8 MB. At
2,000 agent processes on one machine that is the difference between 9 GB and 18 GB.

Protocol, one JSON object per line. The harness writes requests on stdin::

    {"id": 7, "batch": [{"target": "pkg.module:function", "args": ["spec.json"],
                         "log": "/run/logs/w7.log", "delay_s": 0.02}, ...]}

and the server answers on stdout::

    {"id": 7, "pids": [12345, ...]}         # forked, in the order of the batch
    {"id": 7, "error": "..."}               # could not fork (the pids forked so far are given)
    {"exited": 12345, "rc": 0}              # a child ended (rc < 0: killed by signal -rc)

A batch is forked back to back, before the server does any other work: every page the server
writes between two forks becomes private to the child forked before (copy-on-write leaves that
child the only owner of the old page), so children forked one request at a time, with the
server's JSON work in between, kept ~7 MB private each; forked in one batch they keep sharing.
``delay_s`` is slept by the child before its target runs (children pace their own start, e.g.
their Zenoh session opens, instead of the server pacing the forks).

Lifetime: the server is single-threaded, so a child's ``PR_SET_PDEATHSIG`` (set to SIGKILL) fires
exactly when the server dies. The server ends when its stdin closes — the harness exited or was
killed — after SIGKILLing every child it forked. Nothing outlives the harness.
"""

from __future__ import annotations

import gc
import importlib
import json
import os
import select
import signal
import sys


def _die_with_parent() -> None:
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _child(req: dict, fds: list[int]) -> None:
    """In the forked child: own session (process group), output to the log, then the target."""
    rc = 1
    try:
        signal.set_wakeup_fd(-1)
        for fd in fds:
            os.close(fd)
        os.setsid()
        _die_with_parent()
        signal.signal(signal.SIGCHLD, signal.SIG_DFL)
        signal.signal(signal.SIGINT, signal.default_int_handler)
        devnull = os.open(os.devnull, os.O_RDONLY)
        os.dup2(devnull, 0)
        os.close(devnull)
        if req.get("log"):
            fd = os.open(req["log"], os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        else:
            fd = os.open(os.devnull, os.O_WRONLY)
        os.dup2(fd, 1)
        os.dup2(fd, 2)
        os.close(fd)
        sys.stdin = open(0, closefd=False)  # noqa: SIM115
        sys.stdout = os.fdopen(1, "w", buffering=1, closefd=False)
        sys.stderr = os.fdopen(2, "w", buffering=1, closefd=False)
        if req.get("delay_s"):
            import time

            time.sleep(float(req["delay_s"]))
        module, _, func = req["target"].partition(":")
        rc = getattr(importlib.import_module(module), func)(list(req.get("args", [])))
        sys.stdout.flush()
        sys.stderr.flush()
    except SystemExit as e:
        rc = e.code if isinstance(e.code, int) else 1
    except BaseException:  # the child must never fall back into the server's loop
        import traceback

        traceback.print_exc()
        rc = 1
    finally:
        os._exit(int(rc or 0))


def serve(preload: str) -> int:
    if preload:
        importlib.import_module(preload)
    gc.collect()
    gc.freeze()   # children's collections never touch (so never copy) the inherited heap
    out = sys.stdout
    inp = sys.stdin.buffer
    children: set[int] = set()
    buf = b""

    def say(obj: dict) -> None:
        out.write(json.dumps(obj) + "\n")
        out.flush()

    def reap() -> None:
        while children:
            try:
                pid, status = os.waitpid(-1, os.WNOHANG)
            except ChildProcessError:
                return
            if pid == 0:
                return
            children.discard(pid)
            say({"exited": pid, "rc": os.waitstatus_to_exitcode(status)})

    # SIGCHLD only has to interrupt select(); reaping happens in the loop
    rfd, wfd = os.pipe()
    os.set_blocking(wfd, False)
    signal.set_wakeup_fd(wfd)
    signal.signal(signal.SIGCHLD, lambda *_: None)
    signal.signal(signal.SIGINT, signal.SIG_IGN)   # Ctrl-C reaches the harness; it ends us
    say({"ready": os.getpid()})
    fd_in = inp.fileno()
    while True:
        try:
            ready, _, _ = select.select([fd_in, rfd], [], [], 1.0)
        except InterruptedError:
            ready = []
        if rfd in ready:
            try:
                os.read(rfd, 4096)
            except BlockingIOError:
                pass
        reap()
        if fd_in not in ready:
            continue
        chunk = os.read(fd_in, 65536)
        if not chunk:   # the harness is gone: nothing may outlive it
            for pid in list(children):
                for kill in (os.killpg, os.kill):
                    try:
                        kill(pid, signal.SIGKILL)
                        break
                    except (ProcessLookupError, PermissionError):
                        continue
            return 0
        buf += chunk
        while b"\n" in buf:
            line, buf = buf.split(b"\n", 1)
            try:
                req = json.loads(line)
                rid, batch = req["id"], list(req["batch"])
                if not all(isinstance(b, dict) and isinstance(b.get("target"), str) for b in batch):
                    raise TypeError("every batch entry needs a 'target'")
            except (ValueError, KeyError, TypeError) as e:
                say({"id": req.get("id") if isinstance(req, dict) else None,
                     "error": f"bad request {line[:80]!r}: {e}"})
                continue
            pids: list[int] = []
            err = None
            for item in batch:   # back to back: no allocation-heavy work between two forks
                try:
                    pid = os.fork()
                except OSError as e:
                    err = f"fork failed: {e}"
                    break
                if pid == 0:
                    _child(item, [rfd, wfd])   # stdin/stdout are replaced by dup2 in the child
                pids.append(pid)
            children.update(pids)
            say({"id": rid, "pids": pids} if err is None else {"id": rid, "pids": pids, "error": err})


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) > 2:
        print("usage: python -m tclfleet.fleet.forkserver [PRELOAD_MODULE [LABEL]]", file=sys.stderr)
        return 2
    return serve(argv[0] if argv else "")


if __name__ == "__main__":
    sys.exit(main())
