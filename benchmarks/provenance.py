"""What every benchmark row carries: the build it measured, when, and how loaded the machine was.

A row whose 1-minute load average at its start exceeds the core count was measured on an
oversubscribed machine (other sessions share these cores): it is marked ``"overloaded": true``
and docs/gen_tables.py marks it ⚠ in the docs' tables. Ratios against a baseline run in the same process
(the project's rule) suffer less from load than absolute rates, but both are kept honest.
"""

from __future__ import annotations

import os
import subprocess
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def commit() -> str:
    """Short hash of HEAD, with ``-dirty`` when the work tree has uncommitted changes to tracked files
    other than ``benchmarks/results/`` (a multi-row benchmark rewrites its own results file after
    each row, which is not a change of the build it measures)."""
    def git(*a):
        return subprocess.run(["git", "-C", str(ROOT), *a], capture_output=True, text=True).stdout.strip()
    h = git("rev-parse", "--short", "HEAD")
    dirty = git("status", "--porcelain", "--untracked-files=no", "--", ".", ":(exclude)benchmarks/results")
    return h + ("-dirty" if dirty else "")


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), or ``platform.processor()`` where there is none.

    Absolute figures move with it: the same build brought 10,000 shared agents up in 128.8 s on
    one 2-core machine and 517 s on another (docs/benchmarks.md, "Fleet bring-up")."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    import platform

    return platform.processor() or "unknown"


def wait_quiet(max_wait_s: float = 180.0, poll_s: float = 5.0) -> float:
    """Wait until the 1-minute load average is at most the core count (what the row before left
    behind has drained: 2,000 agent processes leave a load of hundreds), at most ``max_wait_s``;
    returns the seconds waited. The row still records the load it started at."""
    cpus = os.cpu_count() or 1
    t = time.monotonic()
    while os.getloadavg()[0] > cpus and time.monotonic() - t < max_wait_s:
        time.sleep(poll_s)
    return round(time.monotonic() - t, 1)


def row_start(quiet_s: float = 0.0) -> dict:
    """The provenance fields of a row, taken at its start; with ``quiet_s`` it first waits up to
    that long for the machine to be quiet (:func:`wait_quiet`) and records the wait."""
    waited = wait_quiet(quiet_s) if quiet_s > 0 else None
    load = os.getloadavg()
    cpus = os.cpu_count() or 1
    return {"commit": commit(), "date": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
            "loadavg": [round(x, 2) for x in load], "cpus": cpus, "cpu_model": cpu_model(),
            "overloaded": load[0] > cpus, **({"quiet_wait_s": waited} if waited is not None else {})}
