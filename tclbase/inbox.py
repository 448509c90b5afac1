"""A FIFO fed from Zenoh callbacks, bounded in items and in bytes: what does not fit is shed, and
every frame is counted either way.

The coordinator, the harness's observer and the history writer each read one such inbox on their
own thread. Zenoh callbacks :meth:`Inbox.offer` a frame with its size: it is queued while the
inbox holds fewer than ``max_items`` frames and ``max_bytes`` (sizes plus a per-item overhead),
and shed otherwise — never blocking the Zenoh thread, never growing without bound under a flood.
Control items (:meth:`Inbox.put`: stop, mode changes) are never shed and never counted against
the bounds. For every kind, ``offered[kind] == queued[kind] + shed[kind]``.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable
from typing import Any

ITEM_OVERHEAD = 200   # bytes charged per queued item besides its payload (tuple, float, bytes header)


class Inbox:
    def __init__(self, max_items: int = 50_000, max_bytes: int = 16 << 20,
                 on_shed: Callable[[str], None] | None = None) -> None:
        if max_items < 1 or max_bytes < 1:
            raise ValueError("an inbox needs max_items >= 1 and max_bytes >= 1")
        self.max_items, self.max_bytes = int(max_items), int(max_bytes)
        self.on_shed = on_shed
        self._q: queue.Queue = queue.Queue()
        self._lock = threading.Lock()
        self.items = self.bytes = 0
        self.offered: dict[str, int] = {}
        self.queued: dict[str, int] = {}
        self.shed: dict[str, int] = {}
        self.peak_items = self.peak_bytes = 0

    def offer(self, kind: str, item: Any, nbytes: int) -> bool:
        """Queue ``item`` (``nbytes`` of payload) unless the inbox is full; True if queued."""
        cost = int(nbytes) + ITEM_OVERHEAD
        with self._lock:
            self.offered[kind] = self.offered.get(kind, 0) + 1
            if self.items + 1 > self.max_items or self.bytes + cost > self.max_bytes:
                self.shed[kind] = self.shed.get(kind, 0) + 1
                full = True
            else:
                full = False
                self.items += 1
                self.bytes += cost
                self.queued[kind] = self.queued.get(kind, 0) + 1
                if self.items > self.peak_items:
                    self.peak_items = self.items
                if self.bytes > self.peak_bytes:
                    self.peak_bytes = self.bytes
        if full:
            if self.on_shed is not None:
                try:
                    self.on_shed(kind)
                except Exception:
                    pass
            return False
        self._q.put((cost, item))
        return True

    def put(self, item: Any) -> None:
        """A control item: always queued (never shed, not counted against the bounds)."""
        self._q.put((0, item))

    def _took(self, cost: int) -> None:
        if cost:
            with self._lock:
                self.items -= 1
                self.bytes -= cost

    def get(self, timeout: float | None = None) -> Any:
        """The oldest item; raises ``queue.Empty`` after ``timeout`` seconds."""
        cost, item = self._q.get(timeout=timeout)
        self._took(cost)
        return item

    def get_nowait(self) -> Any:
        cost, item = self._q.get_nowait()
        self._took(cost)
        return item

    def qsize(self) -> int:
        return self._q.qsize()

    def stats(self) -> dict[str, Any]:
        with self._lock:
            return {"offered": dict(self.offered), "queued": dict(self.queued), "shed": dict(self.shed),
                    "items": self.items, "bytes": self.bytes, "peak_items": self.peak_items,
                    "peak_bytes": self.peak_bytes, "max_items": self.max_items, "max_bytes": self.max_bytes}
