"""What an :class:`edge_agent.agent.Agent` needs from whatever runs it — the boundary between the
agent and its worker (``edge_agent.worker.Worker``: one scheduler thread for many agents, the
fleet emulator and ``tclfleet agent``) or a bridge that runs agents whose law runs on a board.

Of its runtime the agent imports only this module; runtimes import the agent. Everything the agent does with
its runtime goes through the methods below, all called on the runtime's scheduler thread unless
noted. What an agent runs is given to it when it is made, never patched in afterwards: its law
and its consensus are parameters of ``Agent`` (``make_law``, ``consensus``; ``Worker.add_agent``
passes them on — the bridge's agents tick a law on the board that way).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

# A runtime may run a timer up to this early (it coalesces timers due together into one pass, so
# agents whose control ticks fall due at once share one vectorised law call); agents allow for it.
COALESCE_S = 0.002


class Runtime(Protocol):
    """The scheduler and transport an agent runs on."""

    session_mode: str          # "shared" (one Zenoh session for all the agents it runs) or "per_agent"
    overload: int              # frames shed before reaching the scheduler (reported in telemetry)

    def post(self, fn: Callable, *args: Any) -> None:
        """Run ``fn(*args)`` on the scheduler thread soon (any thread)."""

    def call_at(self, due: float, fn: Callable, *args: Any) -> None:
        """Run ``fn(*args)`` at monotonic time ``due`` (at most :data:`COALESCE_S` early)."""

    def subscribe(self, session: Any, key: str, handler: Callable, decode: Callable | None = None,
                  shed: bool = False, max_items: int | None = None, max_bytes: int | None = None) -> Any:
        """``handler(msg, t_arrival)`` for every sample on ``key``; returns a listener with ``undeclare()``."""

    def fetch(self, session: Any, key: str, handler: Callable, timeout: float = 5.0) -> None:
        """Query ``key`` once; each reply's payload goes to ``handler(raw, t_arrival)``."""

    def watch_alive(self, agent: Any, fleet: str, neighbour: str) -> None:
        """Call ``agent._on_alive(neighbour, present)`` on the neighbour's liveliness changes."""

    def unwatch_alive(self, agent: Any, fleet: str, neighbour: str) -> None:
        """Stop :meth:`watch_alive`."""

    def enqueue_ticks(self, agent: Any, ts: list[float]) -> None:
        """Run ``agent``'s control ticks at fleet times ``ts`` (the runtime may batch agents)."""

    def auth_cache(self, profile: Any) -> Any:
        """The verification cache shared by the agents it runs with the same key."""

    def seq_store(self, state_dir: str, fleet: str) -> Any:
        """The persisted last-sequence store of ``fleet`` in ``state_dir``."""
