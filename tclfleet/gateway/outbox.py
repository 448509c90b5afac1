"""The gateway's publishing under rate limits (10,000 agents must not flood a broker).

A message is queued only when its payload differs from the last one sent on its topic; a newer
payload replaces a queued one (*coalesced*); an agent's state goes out at most once per its
interval; and the whole gateway sends at most ``budget_per_s`` messages per second (a token bucket
of one second's worth), by publishing class: control (availability) and discovery first, then the
fleet's state, then the agents'. Counters: ``mqtt_published``, ``mqtt_unchanged``,
``mqtt_coalesced``, ``mqtt_held_interval``, ``mqtt_held_budget`` (each change held counted once),
``mqtt_publish_errors``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

CONTROL, DISCOVERY, FLEET, AGENT = 0, 1, 2, 3   # publishing classes, in priority order


class Outbox:
    """Latest-payload-per-topic publishing under a per-topic interval and a global budget.

    ``offer`` records what a topic should show; ``due`` picks what may go out now. Nothing is
    sent twice unless the broker may have forgotten it (:meth:`resync` after a reconnect)."""

    def __init__(self, budget_per_s: float, count: Callable[[str, int], None]) -> None:
        self.rate = float(budget_per_s)
        self.burst = max(1.0, self.rate)          # one second's worth
        self.tokens = self.burst
        self._t = time.monotonic()
        self.count = count
        self.want: dict[str, tuple[bytes, bool, int, float]] = {}   # topic -> (payload, retain, cls, interval)
        self.sent: dict[str, bytes] = {}
        self.sent_at: dict[str, float] = {}
        self.dirty: list[dict[str, None]] = [{} for _ in range(4)]  # per class, oldest first
        self.held: set[str] = set()               # topics whose current change was counted as held

    def offer(self, topic: str, payload: bytes, retain: bool = True, cls: int = AGENT, interval: float = 0.0) -> None:
        pending = topic in self.dirty[cls]
        if self.sent.get(topic) == payload:
            if pending:                            # changed and changed back before it went out
                del self.dirty[cls][topic]
                self.held.discard(topic)
                self.count("mqtt_coalesced", 1)
            else:
                self.count("mqtt_unchanged", 1)
            self.want[topic] = (payload, retain, cls, interval)
            return
        if pending:
            if self.want[topic][0] != payload:
                self.count("mqtt_coalesced", 1)    # a newer payload replaces the queued one
        else:
            self.dirty[cls][topic] = None
        self.want[topic] = (payload, retain, cls, interval)

    def forget(self, topic: str) -> None:
        """Stop showing ``topic`` (nothing is sent; a retained message stays on the broker)."""
        w = self.want.pop(topic, None)
        if w is not None:
            self.dirty[w[2]].pop(topic, None)
        self.sent.pop(topic, None)
        self.sent_at.pop(topic, None)

    def resync(self) -> None:
        """The broker may have lost everything: every retained topic is due again."""
        self.sent.clear()
        self.sent_at.clear()
        self.held.clear()
        for topic, (_p, retain, cls, _i) in self.want.items():
            if retain:
                self.dirty[cls][topic] = None

    def pending(self) -> int:
        return sum(len(d) for d in self.dirty)

    def flush(self, publish: Callable[[str, bytes, bool, int], bool], now: float | None = None) -> int:
        """Send what is due through ``publish(topic, payload, retain, cls) -> sent?``; returns how many."""
        now = time.monotonic() if now is None else now
        self.tokens = min(self.burst, self.tokens + (now - self._t) * self.rate)
        self._t = now
        n = 0
        for cls, dirty in enumerate(self.dirty):
            for topic in list(dirty):
                payload, retain, _c, interval = self.want[topic]
                if interval > 0 and now - self.sent_at.get(topic, -math.inf) < interval:
                    if topic not in self.held:
                        self.held.add(topic)
                        self.count("mqtt_held_interval", 1)
                    continue
                if self.tokens < 1.0:
                    # budget spent: count what waits (once per change), keep the order for next time
                    for rest in [t for d in self.dirty[cls:] for t in d]:
                        if rest not in self.held:
                            self.held.add(rest)
                            self.count("mqtt_held_budget", 1)
                    return n
                if not publish(topic, payload, retain, cls):
                    return n                        # not connected (any more): try again later
                self.tokens -= 1.0
                del dirty[topic]
                self.held.discard(topic)
                self.sent[topic] = payload
                self.sent_at[topic] = now
                n += 1
        return n
