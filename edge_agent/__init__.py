"""Edge agent: one smart thermostat — the law (``edge_agent.law``) and its Zenoh networking.

``Agent`` (one node), ``Worker`` (hosts many agents in one process), ``AgentConfig``.
Key expressions: :mod:`tclbase.keyexpr`; wire schemas: :mod:`edge_agent.wire` and PROTOCOL.md.
"""

from __future__ import annotations

__all__ = ["Agent", "AgentConfig", "Worker"]


def __getattr__(name: str):
    # lazy: the law core and the simulator import edge_agent without needing zenoh
    if name == "Agent":
        from .agent import Agent
        return Agent
    if name == "Worker":
        from .worker import Worker
        return Worker
    if name == "AgentConfig":
        from .config import AgentConfig
        return AgentConfig
    raise AttributeError(name)
