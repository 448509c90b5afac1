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


def warm() -> None:
    """Pay here, once, the first-use costs every agent process would pay again after the fork.

    msgspec builds a declaration's type information the first time it is converted or decoded
    (the agent's config, each frame kind), and numpy imports ``numpy.random`` on first use: done in
    each child, that was ~18 ms of CPU per agent process (``AgentConfig`` alone), ~36 CPU-s for
    2,000 processes. Built here, the children inherit it.

    Likewise the first signed command: ``cryptography``'s Ed25519 is imported where it is first
    used (:meth:`edge_agent.fleetkeys.FleetKey.check`), ~15 ms of CPU in each agent process the
    moment the coordinator's first command reached 2,000 of them at once (a 40 CPU-s burst that
    starved their liveliness; ``benchmarks/results/fleet.json``, 2,000-process row).
    """
    import msgspec
    import numpy.random  # noqa: F401

    from edge_agent.config import AgentConfig
    from edge_agent.fleetkeys import generate_key
    from tclbase.schema import configs, core, faults, frames

    for mod in (frames, configs, faults):
        for obj in vars(mod).values():
            if isinstance(obj, type) and issubclass(obj, msgspec.Struct) and obj.__module__ == mod.__name__:
                try:
                    core.msgpack_decoder(obj)
                except Exception:   # a helper base without fields of its own: nothing to build
                    pass
    AgentConfig(id="warm", fleet="warm", neighbours=["warm1"])
    key = generate_key(kid="warm")
    if not key.check(b"warm", key.sign(b"warm")):
        raise RuntimeError("preload: Ed25519 self-check failed")


warm()
