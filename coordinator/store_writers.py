"""Writers of one run's records into the store: each record committed at once, or queued for a thread.

Every write is a record ``(kind, map)`` (:data:`coordinator.store_records.RECORD_KINDS`), turned
into rows in one place (:meth:`coordinator.store.TelemetryStore.write`). :class:`RunWriter` writes
each record in its own transaction, committed before the call returns: in WAL mode a committed
transaction survives the writer being SIGKILLed (the suite checks it). ``synchronous = NORMAL``
is durable against process crashes, ``"FULL"`` also against power loss (an fsync per commit).
:class:`WriteBehind` queues records for one writer thread instead, bounded in rows and bytes
(beyond, records are shed and counted, and the counts are stored as drops on close), committing a
batch at most ``flush_s`` apart: a crash loses at most the last batch, never half a row.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from typing import Any, Protocol

from tclbase.inbox import Inbox

from .store_records import record_nbytes

log = logging.getLogger("coordinator.store")


class RunStore(Protocol):
    """What a writer needs of :class:`coordinator.store.TelemetryStore`."""

    def write(self, run_id: int, records: Iterable[tuple[str, Mapping[str, Any]]], strict: bool = False) -> int: ...

    def add_drops(self, run_id: int, counts: Mapping[str, int]) -> None: ...


class Recorder:
    """What a run records, as records: the same methods over :meth:`record`, which subclasses
    implement (now, in its own transaction: :class:`RunWriter`; queued: :class:`WriteBehind`)."""

    run_id: int

    def record(self, kind: str, rec: Mapping[str, Any]) -> bool:
        raise NotImplementedError

    def sink(self) -> Callable[[str, Mapping[str, Any]], Any]:
        """A ``sink(kind, record)`` callable, e.g. for :class:`coordinator.service.Coordinator`."""
        return self.record

    def telemetry(self, frame: Any, ts: float | None = None) -> bool:
        """A telemetry frame (bytes or map), received at unix time ``ts`` (default now)."""
        return self.record("telemetry", {"ts": time.time() if ts is None else ts, "frame": frame})

    def sample(self, p_agg: float, n_live: int | None = None, n_reporting: int | None = None, ts: float | None = None,
               **fields: Any) -> bool:
        """An aggregate-power sample, kW (``fields``: ``t`` fleet time, ``alpha``, ``p_ref``)."""
        return self.record("sample", {"ts": time.time() if ts is None else ts, "p_agg": p_agg, "n_live": n_live,
                                      "n_reporting": n_reporting, **fields})

    def command(self, alpha: float, ts: float | None = None, **fields: Any) -> bool:
        """An α command (``fields``: seq, mode, n, p_norm_target, expires, envelope, anything else as detail)."""
        return self.record("command", {"ts": time.time() if ts is None else ts, "alpha": alpha, **fields})

    def membership(self, agent: str, event: str, ts: float | None = None, detail: str = "") -> bool:
        return self.record("membership", {"ts": time.time() if ts is None else ts, "agent": agent, "event": event,
                                          "detail": detail})

    def event(self, kind: str, agent: str | None = None, ts: float | None = None, **detail: Any) -> bool:
        return self.record("event", {"ts": time.time() if ts is None else ts, "kind": kind, "agent": agent,
                                     "detail": detail})

    def meta(self, key: str, value: Any) -> bool:
        return self.record("meta", {"key": key, "value": value})


class RunWriter(Recorder):
    """Writes each record of one run in its own transaction, committed before the call returns.
    A refused record is counted in ``drops``; ``record`` returns whether it was stored."""

    def __init__(self, store: RunStore, run_id: int) -> None:
        self.store, self.run_id = store, run_id

    def record(self, kind: str, rec: Mapping[str, Any]) -> bool:
        return self.store.write(self.run_id, [(kind, rec)]) == 1


class WriteBehind(Recorder):
    """Records of one run queued for one writer thread, committed in batches at most ``flush_s``
    apart. The queue is bounded (``max_rows`` records, ``max_bytes``): beyond, records are shed and
    counted by kind (:attr:`shed`), and stored as drops ``shed:<kind>`` on :meth:`close`. ``meta``
    records are never shed. ``record`` returns whether the record was queued."""

    def __init__(self, store: RunStore, run_id: int, flush_s: float = 0.5, max_rows: int = 500_000,
                 max_bytes: int = 128 << 20, batch_rows: int = 20_000) -> None:
        self.store, self.run_id = store, run_id
        self.flush_s, self.batch_rows = flush_s, batch_rows
        self.errors = 0            # batches that failed to commit (logged)
        self._q = Inbox(max_items=max_rows, max_bytes=max_bytes)
        self._thread = threading.Thread(target=self._run, name="store-writer", daemon=True)
        self._thread.start()

    def record(self, kind: str, rec: Mapping[str, Any]) -> bool:
        if kind == "meta":
            self._q.put((kind, rec))
            return True
        return self._q.offer(kind, (kind, rec), record_nbytes(kind, rec))

    @property
    def shed(self) -> dict[str, int]:
        """Records shed because the queue was full, by kind."""
        return self._q.stats()["shed"]

    def _run(self) -> None:
        stop = False
        while not stop:
            batch = []
            try:
                batch.append(self._q.get(timeout=self.flush_s))
                end = time.monotonic() + self.flush_s
                while time.monotonic() < end and len(batch) < self.batch_rows:
                    try:
                        batch.append(self._q.get_nowait())
                    except queue.Empty:
                        break
            except queue.Empty:
                pass
            if None in batch:
                stop = True
                batch = [b for b in batch if b is not None]
            if batch:
                try:
                    self.store.write(self.run_id, batch)
                except Exception:  # a failed batch must not stop the writer (the records of it are lost)
                    self.errors += 1
                    log.exception("write-behind batch of %d records failed", len(batch))

    def close(self, timeout: float = 30.0) -> None:
        """Write what is queued, then the shed counts; the writer thread ends."""
        self._q.put(None)
        self._thread.join(timeout)
        self.store.add_drops(self.run_id, {f"shed:{k}": n for k, n in self.shed.items() if n})
