"""Imported once by the fork server that starts agent processes (hosting ``processes``).

Everything an agent process needs is imported here, before the fork, and the heap is then frozen
(``gc.freeze``) so that the children's garbage collector never writes to — and so never
un-shares — the pages they inherited. Measured here: 21 MB PSS per agent process started cold,
~5 MB forked from this server.
"""

import gc

import msgpack  # noqa: F401
import numpy  # noqa: F401
import zenoh  # noqa: F401

import edge_agent.agent  # noqa: F401
import edge_agent.auth  # noqa: F401
import edge_agent.config  # noqa: F401
import edge_agent.worker  # noqa: F401
import tclfleet.fleet.spec  # noqa: F401
import tclfleet.fleet.worker_main  # noqa: F401

gc.collect()
gc.freeze()
