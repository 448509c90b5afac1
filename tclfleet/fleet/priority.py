"""The fleet's own infrastructure (router, coordinator) ahead of the agents, on one machine.

On a real fleet the router and the coordinator do not share a CPU with 2,000 thermostats; in the
emulator they do. Linux's autogroup scheduler first shares the CPU between sessions, and every
agent process has a session of its own (its own process group, for signals), so whenever all agents
were runnable at once — a re-signed command reaching every one of them, every 20 s — the router
got one 2,001st of the CPU for seconds: telemetry reached the harness 1.4 s late and 3–5 % of it
was lost (2,000 agent processes; the liveness checker failed). With the router's autogroup at
nice −20 (a weight of 88,761 against 1,024 per agent session) 16 of 16,970 frames were lost, and
the fleet came up as fast (68 s). Putting all agents in one session instead lost none but slowed
the bring-up to 95 s: the agents then weighed as one against the router, the harness and the
coordinator.

Raising a priority needs ``CAP_SYS_NICE`` (root, or a container that grants it); without it the
process runs at its inherited priority and says so in its log.
"""

from __future__ import annotations

import logging
import os

log = logging.getLogger("tclfleet.fleet.priority")

INFRA_NICE = -20   # the router's and coordinator's autogroup nice in a fleet run


def raise_priority(nice: int = INFRA_NICE) -> dict[str, object]:
    """Give the calling process ``nice``: its autogroup's (``/proc/self/autogroup``, the weight
    the scheduler gives its session against the others) and its own (``setpriority``, what counts
    where autogroups are off). Call it before starting threads: threads inherit the nice of the one
    that creates them. Returns what it obtained, e.g. ``{"autogroup_nice": -20, "nice": -20}``;
    a refusal is logged (warning) and reported as ``"<what>_error"``, never raised."""
    got: dict[str, object] = {}
    try:
        with open("/proc/self/autogroup", "w") as f:
            f.write(f"{int(nice)}\n")
        got["autogroup_nice"] = int(nice)
    except OSError as e:   # EPERM without CAP_SYS_NICE; ENOENT on a kernel without autogroups
        got["autogroup_error"] = e.strerror or str(e)
    try:
        os.setpriority(os.PRIO_PROCESS, 0, int(nice))
        got["nice"] = os.getpriority(os.PRIO_PROCESS, 0)
    except OSError as e:
        got["nice_error"] = e.strerror or str(e)
    if any(k.endswith("_error") for k in got):
        log.warning("could not raise this process's priority to nice %d (%s): it shares the CPU with "
                    "each agent process as an equal and may be starved when they all run at once",
                    nice, ", ".join(f"{k}: {v}" for k, v in got.items()), extra={"priority": got})
    else:
        log.info("priority raised to nice %d (autogroup and process)", nice, extra={"priority": got})
    return got
