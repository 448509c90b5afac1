"""The telemetry and history store: one SQLite file in WAL mode (embedded, no server), one schema.

The networked coordinator (``tclfleet coordinator --store``), the offline tools (``tclfleet
loadfollow --store``) and the fleet harness (each run folder's ``history.sqlite``) all write it;
``tclfleet report`` (:mod:`coordinator.report`) renders any run in it.

:class:`TelemetryStore` opens a file (creating it, or migrating an older format:
:mod:`coordinator.store_migrations`), writes records (:mod:`coordinator.store_records`, the one
format every writer takes; :mod:`coordinator.store_writers` for a run's writer) and reads runs
back. The tables are in :mod:`coordinator.store_schema`. Offline tools record their own rows
through narrowly typed methods (:meth:`TelemetryStore.add_p_agg_many`,
:meth:`TelemetryStore.record_loadfollow`). The connection is shared between threads under one lock.
"""

from __future__ import annotations

import functools
import json
import sqlite3
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any

from .store_migrations import create_current, detect_version, migrate
from .store_records import MEMBERSHIP_EVENTS, BadFrame, record_rows, to_json
from .store_schema import ADD_DROPS, SCHEMA_VERSION, UPSERT_META, StoreError
from .store_writers import RunWriter, WriteBehind

RUN_FOLDER_STORE = "history.sqlite"   # the store file of a run folder (the fleet harness writes one per run)
# a telemetry row is read as its _TM_SQL_COLS and returned under the wire names _TM_READ (after the id)
_TM_READ = ("agent", "ts", "t", "sent_ts", "s", "T", "f", "fnat", "P", "mode", "alpha", "slot", "guard", "ovr", "round",
            "degree", "E", "duty", "lock")
_TM_SQL_COLS = ("id", "agent", "ts", "t_fleet", "sent_ts", "s", "temp_C", "f", "fnat", "P", "mode", "alpha", "slot",
                "guard", "ovr", "round", "degree", "E", "duty", "lock")


def _locked(fn):
    """Run a reader under the store's lock (the connection is shared between threads)."""
    @functools.wraps(fn)
    def wrapper(self, *a, **kw):
        with self._lock:
            return fn(self, *a, **kw)
    return wrapper


class TelemetryStore:
    """A SQLite store (see module docstring). Use as a context manager or call :meth:`close`."""

    def __init__(self, path: str | Path, synchronous: str = "NORMAL", readonly: bool = False) -> None:
        if synchronous not in ("NORMAL", "FULL"):
            raise ValueError("synchronous must be NORMAL or FULL")
        self.path = Path(path)
        self.readonly = readonly
        self.migrated_from: int | None = None     # the old version this open migrated, if any
        if readonly:
            if not self.path.is_file():
                raise StoreError(f"{self.path}: no such store")
            self.db = sqlite3.connect(f"file:{self.path}?mode=ro", uri=True, isolation_level=None,
                                      check_same_thread=False)
        else:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.db = sqlite3.connect(self.path, isolation_level=None, timeout=30.0, check_same_thread=False)
        self._lock = threading.RLock()   # one connection shared by the writer's and readers' threads
        try:
            if not readonly:
                mode = self.db.execute("PRAGMA journal_mode = WAL").fetchone()[0]
                if mode.lower() != "wal":
                    raise StoreError(f"{self.path}: cannot switch to WAL mode (got {mode})")
                self.db.execute(f"PRAGMA synchronous = {synchronous}")
            self._open_schema()
            self.db.execute("PRAGMA foreign_keys = ON")
        except sqlite3.DatabaseError as e:
            self.db.close()
            raise StoreError(f"{self.path}: not a tclfleet store ({e})") from None
        except BaseException:
            self.db.close()
            raise

    def _open_schema(self) -> None:
        version = detect_version(self.db, self.path)
        if version == SCHEMA_VERSION:
            return
        if version is None:
            if self.readonly:
                raise StoreError(f"{self.path}: not a tclfleet store (empty)")
            create_current(self.db, "created")
            return
        if self.readonly:   # migrate a copy in memory: a read-only open never changes the file
            mem = sqlite3.connect(":memory:", isolation_level=None, check_same_thread=False)
            self.db.backup(mem)
            self.db.close()
            self.db = mem
        try:
            migrate(self.db, version)
        except (ValueError, TypeError, KeyError, sqlite3.Error) as e:
            raise StoreError(f"{self.path}: cannot migrate from schema {version} ({type(e).__name__}: {e}); "
                             "the file is left as it was") from None
        self.migrated_from = version

    def __enter__(self) -> TelemetryStore:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def close(self) -> None:
        self.db.close()

    @property
    def version(self) -> int:
        return int(self.db.execute("SELECT MAX(version) FROM schema_version").fetchone()[0])

    # --------------------------------------------------------------------------- writing
    def _tx(self):
        return _Tx(self.db, self._lock)

    def begin_run(self, name: str, kind: str = "run", meta: Mapping[str, Any] | None = None,
                  started: float | None = None) -> int:
        with self._tx():
            cur = self.db.execute("INSERT INTO runs (name, kind, started) VALUES (?, ?, ?)",
                                  (name, kind, time.time() if started is None else started))
            run_id = int(cur.lastrowid)
            self.db.executemany(UPSERT_META, [(run_id, str(k), to_json(v)) for k, v in dict(meta or {}).items()])
        return run_id

    def end_run(self, run_id: int, metrics: Mapping[str, Any] | None = None) -> None:
        with self._tx():
            self.db.execute("UPDATE runs SET ended = ?, metrics = ? WHERE id = ?",
                            (time.time(), to_json(dict(metrics or {})), run_id))

    def write(self, run_id: int, records: Iterable[tuple[str, Mapping[str, Any]]], strict: bool = False) -> int:
        """Write records ``(kind, map)`` in one transaction; returns how many were stored. Refused
        records are counted in ``drops`` under their reason, or, with ``strict``, raise :class:`BadFrame`."""
        rows, bad = [], {}
        stored = 0
        for kind, rec in records:
            try:
                rows += record_rows(run_id, kind, rec)
                stored += 1
            except BadFrame as e:
                if strict:
                    raise
                bad[e.reason] = bad.get(e.reason, 0) + 1
        with self._tx():
            for sql, args in rows:
                self.db.execute(sql, args)
            self.db.executemany(ADD_DROPS, [(run_id, r, c) for r, c in bad.items()])
        return stored

    def writer(self, run_id: int) -> RunWriter:
        """A :class:`Recorder` committing each record of the run as it comes."""
        return RunWriter(self, run_id)

    def write_behind(self, run_id: int, **kw: Any) -> WriteBehind:
        """A :class:`Recorder` queueing the run's records for a writer thread (see :class:`WriteBehind`)."""
        return WriteBehind(self, run_id, **kw)

    def sink(self, run_id: int) -> Callable[[str, Mapping[str, Any]], Any]:
        """A ``sink(kind, record)`` for :class:`coordinator.service.Coordinator`, committing each record
        (see :data:`RECORD_KINDS`; unknown kinds are counted as drops ``unknown_kind``)."""
        return self.writer(run_id).sink()

    def add_telemetry(self, run_id: int, frame: Any, ts: float | None = None) -> bool:
        """Validate and commit one frame; a bad one is dropped and counted. Returns True if stored."""
        return self.writer(run_id).telemetry(frame, ts)

    def add_telemetry_many(self, run_id: int, frames: Iterable[Any], ts: float | None = None) -> int:
        """Validate frames, commit all good ones in one transaction; bad ones are counted. Returns stored count."""
        ts = time.time() if ts is None else ts
        return self.write(run_id, [("telemetry", {"ts": ts, "frame": f}) for f in frames])

    def add_drops(self, run_id: int, counts: Mapping[str, int]) -> None:
        with self._tx():
            self.db.executemany(ADD_DROPS, [(run_id, r, int(c)) for r, c in counts.items()])

    def add_p_agg(self, run_id: int, t: float, p_kW: float, alpha: float | None = None,
                  p_ref_kW: float | None = None) -> None:
        """Commit one aggregate-power sample (kW at fleet or simulated time t, s); raises ValueError
        unless t and p_kW are finite."""
        self.add_p_agg_many(run_id, [t], [p_kW], None if alpha is None else [alpha],
                            None if p_ref_kW is None else [p_ref_kW])

    def add_p_agg_many(self, run_id: int, t, p, alpha=None, p_ref=None) -> None:
        """Commit many samples (simulated or fleet time t, s) atomically; arrays of equal length, t and p finite."""
        import numpy as np

        t, p = np.asarray(t, dtype=float), np.asarray(p, dtype=float)
        a = np.full(t.size, np.nan) if alpha is None else np.asarray(alpha, dtype=float)
        r = np.full(t.size, np.nan) if p_ref is None else np.asarray(p_ref, dtype=float)
        if not (t.size == p.size == a.size == r.size):
            raise ValueError("t, p, alpha, p_ref must have equal length")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(p))):
            raise ValueError("t and p must be finite")
        self.write(run_id, [("sample", {"t": ti, "p_agg": pi, "alpha": ai, "p_ref": ri})
                            for ti, pi, ai, ri in zip(t.tolist(), p.tolist(), a.tolist(), r.tolist())], strict=True)

    def add_windows(self, run_id: int, windows: list[Mapping[str, Any]]) -> None:
        with self._tx():
            self.db.executemany("INSERT INTO windows VALUES (?, ?, ?, ?, ?)",
                                [(run_id, i, float(w["t0"]), float(w["t1"]), to_json(dict(w)))
                                 for i, w in enumerate(windows)])

    def record_loadfollow(self, res: Any, name: str = "loadfollow", meta: Mapping[str, Any] | None = None) -> int:
        """Store a :class:`tclfleet.sim.loadfollow.LoadFollowResult`: P_agg, P_ref, commands, windows, metrics
        (times are simulated seconds, ``t_fleet``)."""
        run = self.begin_run(name, "loadfollow", {**dict(meta or {}), "method": res.config.method,
                                                  "window_s": res.config.window_s, "target": res.config.target})
        sim = res.sim
        p_ref = res.reference(sim.t) if res.config.target == "rms_kW" else None
        self.add_p_agg_many(run, sim.t, sim.p_agg, sim.alpha, p_ref)
        self.write(run, [("command", {"t": c["t"], "alpha": c["alpha"], "mode": "desync", "n": res.calc.n,
                                      "p_norm_target": c["p_norm_target"], "p_norm_cmd": c["p_norm_cmd"],
                                      "method": c["method"], "choose_s": c["choose_s"]}) for c in res.commands],
                   strict=True)
        self.add_windows(run, res.windows)
        self.end_run(run, res.metrics)
        return run

    # --------------------------------------------------------------------------- reading
    @_locked
    def runs(self) -> list[dict[str, Any]]:
        meta: dict[int, dict[str, Any]] = {}
        for rid, k, v in self.db.execute("SELECT run_id, key, value FROM run_meta ORDER BY run_id, key"):
            meta.setdefault(rid, {})[k] = json.loads(v)
        cur = self.db.execute("SELECT id, name, kind, started, ended, metrics FROM runs ORDER BY id")
        return [{"id": r[0], "name": r[1], "kind": r[2], "started": r[3], "ended": r[4], "meta": meta.get(r[0], {}),
                 "metrics": json.loads(r[5]) if r[5] else None} for r in cur]

    def run(self, run: int | str | None = None) -> dict[str, Any]:
        """A run by id or by name (the latest of that name); ``None``: the latest run."""
        rs = self.runs()
        for r in reversed(rs):
            if run is None or (isinstance(run, int) and r["id"] == run) or (
                    isinstance(run, str) and (r["name"] == run or str(r["id"]) == run)):
                return r
        raise StoreError(f"{self.path}: no run {run!r} (have: {[(r['id'], r['name']) for r in rs][:20]})")

    @_locked
    def counts(self, run_id: int) -> dict[str, int]:
        """Rows of the run in each table (``membership``: the membership events)."""
        out = {t: self.db.execute(f"SELECT COUNT(*) FROM {t} WHERE run_id = ?", (run_id,)).fetchone()[0]
               for t in ("telemetry", "p_agg", "commands", "events", "windows")}
        q = ",".join("?" * len(MEMBERSHIP_EVENTS))
        out["membership"] = self.db.execute(f"SELECT COUNT(*) FROM events WHERE run_id = ? AND agent IS NOT NULL "
                                            f"AND kind IN ({q})", (run_id, *MEMBERSHIP_EVENTS)).fetchone()[0]
        return out

    @_locked
    def p_agg(self, run_id: int) -> dict[str, Any]:
        """Arrays ``ts``, ``t`` (fleet or simulated time), ``p_kW``, ``n_live``, ``n_reporting``, ``alpha``,
        ``p_ref_kW`` (NaN where not recorded), in time order."""
        import numpy as np

        rows = self.db.execute("SELECT ts, t_fleet, p_kW, n_live, n_reporting, alpha, p_ref_kW FROM p_agg "
                               "WHERE run_id = ? ORDER BY ts, t_fleet, id", (run_id,)).fetchall()
        a = np.array(rows, dtype=float).reshape(-1, 7)
        return dict(zip(("ts", "t", "p_kW", "n_live", "n_reporting", "alpha", "p_ref_kW"), a.T))

    def iter_telemetry(self, run_id: int, agents: Iterable[str] | None = None,
                       chunk: int = 5000) -> Iterator[dict[str, Any]]:
        """The run's telemetry rows in receive order (wire names: ``t`` fleet time, ``T`` °C; ``cnt`` the
        counters, ``extra`` the rest of the frame), read in chunks under the lock."""
        sql = f"SELECT {', '.join(_TM_SQL_COLS)}, counters, extra FROM telemetry WHERE run_id = ?"
        args: list[Any] = [run_id]
        if agents is not None:
            agents = list(agents)
            sql += f" AND agent IN ({','.join('?' * len(agents))})"
            args += agents
        last = None
        while True:
            with self._lock:
                if last is None:
                    cur = self.db.execute(sql + " ORDER BY ts, id LIMIT ?", (*args, chunk))
                else:   # keyset paging: rows after (ts, id) of the last one
                    cur = self.db.execute(sql + " AND (ts > ? OR (ts IS ? AND id > ?) OR (? IS NULL AND ts IS NOT NULL)"
                                          ") ORDER BY ts, id LIMIT ?", (*args, last[0], last[0], last[1], last[0], chunk))
                rows = cur.fetchall()
            for r in rows:
                d = dict(zip(_TM_READ, r[1:-2]))
                d["cnt"] = json.loads(r[-2]) if r[-2] else {}
                d["extra"] = json.loads(r[-1]) if r[-1] else {}
                yield d
            if len(rows) < chunk:
                return
            last = (rows[-1][2], rows[-1][0])

    def telemetry(self, run_id: int, agents: Iterable[str] | None = None) -> list[dict[str, Any]]:
        return list(self.iter_telemetry(run_id, agents))

    @_locked
    def agents(self, run_id: int) -> list[str]:
        """The agents that reported telemetry in the run, sorted."""
        return [r[0] for r in self.db.execute("SELECT DISTINCT agent FROM telemetry WHERE run_id = ? ORDER BY agent",
                                              (run_id,))]

    @_locked
    def commands(self, run_id: int) -> list[dict[str, Any]]:
        cur = self.db.execute("SELECT ts, t_fleet, seq, alpha, mode, n, p_norm_target, expires, detail FROM commands "
                              "WHERE run_id = ? ORDER BY ts, t_fleet, id", (run_id,))
        return [{"ts": r[0], "t": r[1], "seq": r[2], "alpha": r[3], "mode": r[4], "n": r[5], "p_norm_target": r[6],
                 "expires": r[7], "detail": json.loads(r[8]) if r[8] else {}} for r in cur]

    @_locked
    def events(self, run_id: int, kinds: Iterable[str] | None = None) -> list[dict[str, Any]]:
        sql, args = "SELECT ts, kind, agent, detail FROM events WHERE run_id = ?", [run_id]
        if kinds is not None:
            kinds = list(kinds)
            sql += f" AND kind IN ({','.join('?' * len(kinds))})"
            args += kinds
        return [{"ts": r[0], "kind": r[1], "agent": r[2], "detail": json.loads(r[3])}
                for r in self.db.execute(sql + " ORDER BY ts, id", args)]

    def membership(self, run_id: int) -> list[dict[str, Any]]:
        """Membership events of agents: ``ts``, ``agent``, ``event``, ``detail`` (text)."""
        return [{"ts": e["ts"], "agent": e["agent"], "event": e["kind"], "detail": str(e["detail"].get("detail", ""))}
                for e in self.events(run_id, MEMBERSHIP_EVENTS) if e["agent"] is not None]

    @_locked
    def windows(self, run_id: int) -> list[dict[str, Any]]:
        cur = self.db.execute("SELECT data FROM windows WHERE run_id = ? ORDER BY idx", (run_id,))
        return [json.loads(r[0]) for r in cur]

    @_locked
    def drop_counts(self, run_id: int) -> dict[str, int]:
        return dict(self.db.execute("SELECT reason, count FROM drops WHERE run_id = ?", (run_id,)).fetchall())


class _Tx:
    """``BEGIN IMMEDIATE … COMMIT`` (rollback on error) on an autocommit connection, under the store's lock."""

    def __init__(self, db: sqlite3.Connection, lock: threading.RLock) -> None:
        self.db, self.lock = db, lock

    def __enter__(self) -> None:
        self.lock.acquire()
        try:
            self.db.execute("BEGIN IMMEDIATE")
        except BaseException:
            self.lock.release()
            raise

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            if exc_type is None:
                self.db.execute("COMMIT")
            else:
                self.db.execute("ROLLBACK")
        finally:
            self.lock.release()
