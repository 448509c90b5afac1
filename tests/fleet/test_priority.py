"""The router and coordinator of a fleet run ask for a higher priority than the agents
(tclfleet.fleet.priority): granted to root, refused otherwise, never an error."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

pytestmark = pytest.mark.root

PROBE = """
import json, os, sys
from tclfleet.fleet.priority import raise_priority

if len(sys.argv) > 2:
    os.setgid(65534); os.setuid(65534)   # an unprivileged user
got = raise_priority(int(sys.argv[1]))
ag = open("/proc/self/autogroup").read().split()
print(json.dumps({"got": got, "autogroup": ag, "nice": os.getpriority(os.PRIO_PROCESS, 0)}))
"""


def run(*args: str) -> dict:
    # its own session, as the harness starts routers: the autogroup changed is the child's alone
    out = subprocess.run([sys.executable, "-c", PROBE, *args], capture_output=True, text=True, timeout=30,
                         start_new_session=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(os.geteuid() != 0 or not os.path.exists("/proc/self/autogroup"),
                    reason="needs root and a kernel with autogroups")
def test_root_gets_the_priority_it_asks_for():
    r = run("-7")
    assert r["got"] == {"autogroup_nice": -7, "nice": -7}
    assert r["autogroup"][-2:] == ["nice", "-7"] and r["nice"] == -7


@pytest.mark.skipif(os.geteuid() != 0, reason="drops to an unprivileged user, which needs root")
def test_an_unprivileged_process_is_refused_and_carries_on():
    r = run("-7", "drop")
    assert "autogroup_error" in r["got"] and "nice_error" in r["got"]
    assert r["nice"] >= 0        # left as it was
