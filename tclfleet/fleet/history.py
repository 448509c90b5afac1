"""The recorded history of a fleet run: the run folder's store (:mod:`coordinator.store`, the same
schema as the coordinator's), holding one run of kind ``fleet``, written behind by one thread.

What is recorded: every telemetry frame the observer received, membership (join / leave), the
commands it verified (valid ones in ``commands``; rejected ones, signal frames, nemesis faults and
heals, phases, process starts and kills in ``events``), P_agg samples, and the run's meta (t0,
scenario, agents). Rows are committed in small batches (at most ``flush_s`` apart); a crash of the
harness loses at most the last batch, never half a row. The writer's queue is bounded
(``max_rows`` records, ``max_bytes``): records beyond are shed, counted in :attr:`History.shed`
and stored as drops ``shed:<kind>`` on close, so a flood of telemetry cannot exhaust the
harness's memory.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from coordinator.store import RUN_FOLDER_STORE, TelemetryStore, WriteBehind

__all__ = ["HISTORY_FILE", "History"]

HISTORY_FILE = RUN_FOLDER_STORE


class History(WriteBehind):
    """Append-only recorder of one fleet run into the store at ``path``; call :meth:`close` to flush.
    ``t0``: the harness's start (unix s), the run's start time."""

    def __init__(self, path: str | Path, t0: float, flush_s: float = 0.5, max_rows: int = 500_000,
                 max_bytes: int = 128 << 20, name: str | None = None) -> None:
        self.t0 = t0
        store = TelemetryStore(path)
        run_id = store.begin_run(name or Path(path).stem, "fleet", started=t0)
        super().__init__(store, run_id, flush_s=flush_s, max_rows=max_rows, max_bytes=max_bytes)
        # readers of the history as it is written (the live dashboard): each sees every record
        # before it is queued; a tap that fails is counted, never lets the record go unwritten
        self.taps: list[Callable[[str, Mapping[str, Any]], Any]] = []
        self.tap_errors = 0

    def record(self, kind: str, rec: Mapping[str, Any]) -> bool:
        for tap in self.taps:
            try:
                tap(kind, rec)
            except Exception:
                self.tap_errors += 1
        return super().record(kind, rec)

    def close(self, timeout: float = 30.0) -> None:
        super().close(timeout)
        self.store.end_run(self.run_id, {"history_shed": self.shed, "write_errors": self.errors,
                                         "tap_errors": self.tap_errors})
        self.store.close()
