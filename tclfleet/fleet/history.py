"""The recorded history of a fleet run: one SQLite file (WAL), written by one writer thread.

Tables::

    events(ts, t_run, kind, agent, detail)      nemesis faults and heals, membership, phases,
                                                commands (valid and rejected), process starts/kills
    telemetry(ts, t_run, agent, t_fleet, s, T, f, fnat, P, mode, alpha, slot, guard, ovr,
              round, degree, counters)           every telemetry frame the observer received
    samples(ts, t_run, p_agg, n_live, n_reporting)

Rows are committed in small batches (at most ``flush_s`` apart); a crash of the harness loses at
most the last batch, never half a row. The writer's queue is bounded (``max_rows`` rows,
``max_bytes``): rows beyond are shed, counted in :attr:`History.shed` and recorded in
``meta.history_shed`` on close, so a flood of telemetry cannot exhaust the harness's memory.
"""

from __future__ import annotations

import json
import queue
import sqlite3
import threading
import time
from pathlib import Path
from typing import Any

SCHEMA = """
CREATE TABLE IF NOT EXISTS events(ts REAL, t_run REAL, kind TEXT, agent TEXT, detail TEXT);
CREATE TABLE IF NOT EXISTS telemetry(ts REAL, t_run REAL, agent TEXT, t_fleet REAL, s INTEGER, T REAL, f REAL,
    fnat REAL, P REAL, mode TEXT, alpha REAL, slot INTEGER, guard INTEGER, ovr INTEGER, round INTEGER,
    degree INTEGER, counters TEXT, E REAL, duty REAL, lock INTEGER);
CREATE TABLE IF NOT EXISTS samples(ts REAL, t_run REAL, p_agg REAL, n_live INTEGER, n_reporting INTEGER);
CREATE TABLE IF NOT EXISTS meta(key TEXT PRIMARY KEY, value TEXT);
CREATE INDEX IF NOT EXISTS telemetry_agent ON telemetry(agent, t_run);
"""


class History:
    """Append-only recorder; call :meth:`close` to flush."""

    def __init__(self, path: str | Path, t0: float, flush_s: float = 0.5, max_rows: int = 500_000,
                 max_bytes: int = 128 << 20) -> None:
        from edge_agent.inbox import Inbox

        self.path = Path(path)
        self.t0 = t0
        self.flush_s = flush_s
        con = sqlite3.connect(self.path)
        con.execute("PRAGMA journal_mode=WAL")
        con.executescript(SCHEMA)
        con.commit()
        con.close()
        self._q = Inbox(max_items=max_rows, max_bytes=max_bytes)
        self._thread = threading.Thread(target=self._run, name="history", daemon=True)
        self._thread.start()

    def meta(self, key: str, value: Any) -> None:
        v = json.dumps(value)
        self._q.put(("INSERT OR REPLACE INTO meta VALUES (?, ?)", (key, v)))   # never shed

    def event(self, kind: str, agent: str | None = None, ts: float | None = None, **detail: Any) -> None:
        ts = time.time() if ts is None else ts
        d = json.dumps(detail, default=str)
        self._q.offer("events", ("INSERT INTO events VALUES (?, ?, ?, ?, ?)", (ts, ts - self.t0, kind, agent, d)),
                      len(d))

    def telemetry(self, tm: dict, ts: float) -> None:
        c = tm["cons"]
        cnt = json.dumps(tm["cnt"])
        self._q.offer("telemetry", ("INSERT INTO telemetry VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?)",
                                    (ts, ts - self.t0, tm["src"], tm["t"], tm["s"], tm["T"], tm["f"], tm["fnat"],
                                     tm["P"], tm["mode"], tm["alpha"], tm["slot"], tm["guard"], tm["ovr"], c["r"],
                                     c["D"], cnt, tm["E"], tm["duty"], tm["lock"])), 400 + len(cnt))

    def sample(self, p_agg: float, n_live: int, n_reporting: int, ts: float | None = None) -> None:
        ts = time.time() if ts is None else ts
        self._q.offer("samples", ("INSERT INTO samples VALUES (?, ?, ?, ?, ?)",
                                  (ts, ts - self.t0, p_agg, n_live, n_reporting)), 100)

    @property
    def shed(self) -> dict[str, int]:
        """Rows shed because the writer's queue was full, by table."""
        return self._q.stats()["shed"]

    def _run(self) -> None:
        con = sqlite3.connect(self.path)
        con.execute("PRAGMA synchronous=NORMAL")
        stop = False
        while not stop:
            batch = []
            try:
                item = self._q.get(timeout=self.flush_s)
                batch.append(item)
                end = time.monotonic() + self.flush_s
                while time.monotonic() < end and len(batch) < 20000:
                    try:
                        batch.append(self._q.get_nowait())
                    except queue.Empty:
                        break
            except queue.Empty:
                pass
            rows = []
            for item in batch:
                if item is None:
                    stop = True
                else:
                    rows.append(item)
            if rows:
                with con:
                    for sql, args in rows:
                        con.execute(sql, args)
        con.close()

    def close(self) -> None:
        self._q.put(None)
        self._thread.join(30.0)
        con = sqlite3.connect(self.path)
        with con:
            con.execute("INSERT OR REPLACE INTO meta VALUES (?, ?)", ("history_shed", json.dumps(self.shed)))
        con.close()


def connect(path: str | Path) -> sqlite3.Connection:
    """Read-only view of a finished run's history."""
    con = sqlite3.connect(f"file:{Path(path)}?mode=ro", uri=True)
    con.row_factory = sqlite3.Row
    return con
