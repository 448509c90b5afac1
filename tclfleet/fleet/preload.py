"""Imported once by the fork server (:mod:`tclfleet.fleet.forkserver`) that starts agent processes.

Everything an agent process needs is imported here, before the fork, so the children share the
imported code and data instead of importing it again each (~21 MB per process started cold).
The server freezes the heap after this import (``gc.freeze``). Tried and dropped, as they did not
change a child's private memory measurably (7.45 → 7.31 and 7.55 MiB, 30-agent fleet): running
the agent's hot paths here before the fork, and filling the free blocks of inherited pools.
"""

import msgpack  # noqa: F401
import numpy  # noqa: F401
import zenoh  # noqa: F401

import edge_agent.agent  # noqa: F401
import edge_agent.config  # noqa: F401
import edge_agent.verifier  # noqa: F401
import edge_agent.worker  # noqa: F401
import tclfleet.fleet.spec  # noqa: F401
import tclfleet.fleet.worker_main  # noqa: F401
