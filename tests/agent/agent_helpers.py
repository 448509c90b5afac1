"""Helpers of the agent tests: fleet builders, polling."""

from __future__ import annotations

import numpy as np

from edge_agent.config import AgentConfig
from edge_agent.faults import FaultSpec
from edge_agent.law import LawConfig
from tclbase import topology
from tclfleet.fleet.procs import wait_until as wait_for  # noqa: F401


def fleet_configs(n: int, kind: str = "ring_chords", seed: int = 3, algorithm: str = "ratio",
                  faults: dict | None = None, gossip_period_s: float = 0.05, prefix: str = "a",
                  fleet: str = "t", **kw) -> tuple[list[AgentConfig], np.ndarray, list[tuple[int, int]]]:
    """Configs of ``n`` agents on a named topology; natural frequencies drawn like Case 1."""
    rng = np.random.default_rng(seed)
    f = np.round(rng.uniform(0.0029, 0.0033, n), 7)
    d = rng.uniform(0.422, 0.482, n)
    edges = topology.make(kind, n, seed=seed)
    nb = topology.neighbours(n, edges)
    spec = FaultSpec.from_dict(faults) if faults else FaultSpec()
    law = LawConfig(dt=1.0, samples_per_tick=10, lock_gain=0.01, max_rate_dev=0.2)
    kw.setdefault("speedup", 100.0)
    kw.setdefault("telemetry_hz", 2.0)
    cfgs = [AgentConfig(id=f"{prefix}{i}", fleet=fleet, neighbours=[f"{prefix}{j}" for j in nb[i]], seed=seed,
                        f=float(f[i]), d=float(d[i]), algorithm=algorithm, gossip_period_s=gossip_period_s,
                        faults=spec, law=law, **kw) for i in range(n)]
    return cfgs, f, edges


def max_rel_err(agents, truth: float) -> float:
    return max(abs(a.estimate - truth) / truth for a in agents)
