"""Imported once by the fork server that starts agent processes (hosting ``processes``).

Everything an agent process needs is imported here, before the fork; then the agent's hot paths
run a few dozen times (law ticks in every mode, wire encode/decode, a consensus round) and the
heap is frozen (``gc.freeze``). Python 3.11 rewrites a function's bytecode in place while it warms
up (the specialising interpreter), so code first run after the fork is copied into every child;
run here, it stays shared. Measured per agent process (private dirty memory, 30-agent fleet):
see ``benchmarks/results/fleet.json``.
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


def _warm_up(rounds: int = 40) -> None:
    """Run the agent's per-message and per-tick code until the interpreter has specialised it."""
    from edge_agent import wire
    from edge_agent.gossip import RatioConsensus
    from edge_agent.law import LawConfig
    from edge_agent.lawpath import LawRunner

    r = LawRunner(P=1.66, R=2.0, C=10.0, Ta=32.0, Ts=27.0, delta=3.0, d=0.45, f_nat=0.003, T0=27.0,
                  theta0=0.1, cfg=LawConfig(lock_gain=0.05, max_rate_dev=0.5))
    c = RatioConsensus(0.003)
    h = r.cfg.dt * r.cfg.samples_per_tick
    for i in range(rounds):
        for mode in ("desync", "sync", "free", "thermostat"):
            r.tick(mode, i * h, 0.003, 0.5, 1)
        raw = wire.encode_gossip("a0", 0, i + 1, 0, 0.003 * (i + 1), float(i + 1), 1.7e9)
        src, rnd, seq, _, y, z, _ = wire.decode_gossip(raw)
        c.receive("a1", rnd, seq, y, z)
        c.step(1)
        tm = {"src": "a0", "ts": 1.7e9, "t": float(i), "s": r.s, "T": r.T, "f": c.estimate, "fnat": 0.003,
              "P": 1.66, "mode": "desync", "alpha": 0.5, "slot": 1, "guard": r.guard, "ovr": r.overrides,
              "cons": {"y": float(c.y), "z": float(c.z), "r": c.round, "D": 1, "est": c.estimate},
              "cnt": {"rx_gossip": i}}
        try:
            wire.decode_telemetry(wire.encode_telemetry(tm))
        except wire.Drop:
            pass


def _fill_free_blocks() -> list:
    """Fill the free blocks of the small-object pools the children inherit.

    A child's new small objects would otherwise land in those scattered free blocks and copy
    every page they sit on; with them taken, children allocate in fresh pools of their own.
    Returns the fillers (kept alive, never touched again)."""
    import os
    import re
    import sys
    import tempfile

    with tempfile.TemporaryFile() as f:
        saved = os.dup(2)
        try:
            sys.stderr.flush()
            os.dup2(f.fileno(), 2)
            sys._debugmallocstats()
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        f.seek(0)
        text = f.read().decode(errors="replace")
    fillers = []
    for m in re.finditer(r"^\s*\d+\s+(\d+)\s+\d+\s+\d+\s+(\d+)\s*$", text, re.M):
        size, avail = int(m.group(1)), int(m.group(2))
        n = size - 33   # a bytes object of length n takes 33 + n bytes: one block of this class
        if n >= 0:
            fillers.extend(bytes(n) if n == 0 else b"\0" * (n - 1) + bytes([len(fillers) & 0xFF])
                           for _ in range(avail))
    return fillers


_warm_up()
gc.collect()
_FILLERS = _fill_free_blocks()
gc.freeze()
