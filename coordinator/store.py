"""The telemetry and history store: one SQLite file in WAL mode (embedded, no server), one schema.

The networked coordinator (``tclfleet coordinator --store``), the offline tools (``tclfleet
loadfollow --store``) and the fleet harness (each run folder's ``history.sqlite``) all write it;
``tclfleet report`` (:mod:`coordinator.report`) renders any run in it.

Tables (schema version 2)
-------------------------
``schema_version``  one row per schema this file was created at or migrated to: version, unix time, note
``runs``            one row per run: name, kind (``coordinator``, ``loadfollow``, ``fleet``, …), start/end,
                    JSON metrics
``run_meta``        per run, key → JSON value (a coordinator's fleet and mode; a fleet run's t0, scenario
                    and agents)
``telemetry``       agent frames: receive time ``ts``, agent, fleet clock ``t_fleet``, the agent's own
                    ``sent_ts``, switch ``s``, ``temp_C``, ``f``, ``fnat``, ``P``, mode, α, slot, guard,
                    override, consensus round and degree, energy ``E``, duty, lock-outs, ``counters`` (JSON)
                    and the rest of the frame (``extra``, JSON)
``p_agg``           aggregate power: wall ``ts`` and/or fleet (or simulated) time ``t_fleet``, ``p_kW``,
                    live and reporting agents, α in force, ``p_ref_kW``
``commands``        α commands issued or observed: ts / t_fleet, seq, α, mode, n, P_norm target, expiry,
                    signed envelope (BLOB), the rest as JSON ``detail``
``events``          everything else, by kind: membership (``join``, ``leave``, …, with the agent), faults
                    and heals, process starts and kills, rejected commands, regulation signal frames
``windows``         load-following control windows (JSON row per window)
``drops``           per run and reason: records refused (telemetry that
                    :func:`edge_agent.wire.decode_telemetry` rejects, under its reason; ``unknown_kind``)
                    and rows shed by a full write-behind queue (``shed:<record kind>``)

Telemetry has one validator, :func:`edge_agent.wire.decode_telemetry`: a frame is stored only as it
accepts it (a decoded map is re-encoded and checked again). Offline tools record their own rows
through narrowly typed methods (:meth:`TelemetryStore.add_p_agg_many`, :meth:`TelemetryStore.record_loadfollow`).

Writers
-------
Every write is a *record* ``(kind, map)`` — the coordinator's sink format, see :data:`RECORD_KINDS` —
turned into rows in one place. :meth:`TelemetryStore.writer` writes each record in its own
transaction, committed before the call returns: in WAL mode a committed transaction survives the
writer being SIGKILLed (the suite checks it). ``synchronous = NORMAL`` is durable against process
crashes, ``"FULL"`` also against power loss (an fsync per commit). :class:`WriteBehind` queues
records for one writer thread instead, bounded in rows and bytes (beyond, records are shed and
counted, and the counts are stored as drops on close), committing a batch at most ``flush_s`` apart:
a crash loses at most the last batch, never half a row. The connection is shared between threads
under one lock.

Older files
-----------
A file in an older format is migrated on open: schema 1 of this module (the coordinator's store,
version in ``meta``) and the fleet harness's unversioned history (``events``/``telemetry``/``samples``/
``meta``, one run per file). A read-only open migrates an in-memory copy and leaves the file as it was.
"""

from __future__ import annotations

import functools
import json
import logging
import math
import queue
import sqlite3
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any

import msgpack

from edge_agent import wire
from tclbase.inbox import Inbox

log = logging.getLogger("coordinator.store")

SCHEMA_VERSION = 2
RUN_FOLDER_STORE = "history.sqlite"   # the store file of a run folder (the fleet harness writes one per run)
MEMBERSHIP_EVENTS = ("join", "leave", "fault", "slot", "recover")
RECORD_KINDS = ("telemetry", "sample", "command", "signal", "membership", "event", "meta")

_SCHEMA = """
CREATE TABLE schema_version (version INTEGER NOT NULL, applied REAL NOT NULL, note TEXT NOT NULL);
CREATE TABLE runs (
  id INTEGER PRIMARY KEY, name TEXT NOT NULL, kind TEXT NOT NULL, started REAL NOT NULL, ended REAL, metrics TEXT);
CREATE TABLE run_meta (
  run_id INTEGER NOT NULL REFERENCES runs(id), key TEXT NOT NULL, value TEXT NOT NULL, PRIMARY KEY (run_id, key));
CREATE TABLE telemetry (
  id INTEGER PRIMARY KEY, run_id INTEGER NOT NULL REFERENCES runs(id), ts REAL, agent TEXT NOT NULL,
  t_fleet REAL NOT NULL, sent_ts REAL, s INTEGER NOT NULL CHECK (s IN (0, 1)), temp_C REAL NOT NULL, f REAL NOT NULL,
  fnat REAL, P REAL NOT NULL, mode TEXT, alpha REAL, slot INTEGER, guard INTEGER, ovr INTEGER, round INTEGER,
  degree INTEGER, E REAL, duty REAL, lock INTEGER, counters TEXT, extra TEXT);
CREATE INDEX telemetry_run_ts ON telemetry(run_id, ts);
CREATE INDEX telemetry_run_agent ON telemetry(run_id, agent);
CREATE TABLE p_agg (
  id INTEGER PRIMARY KEY, run_id INTEGER NOT NULL REFERENCES runs(id), ts REAL, t_fleet REAL, p_kW REAL NOT NULL,
  n_live INTEGER, n_reporting INTEGER, alpha REAL, p_ref_kW REAL, CHECK (ts IS NOT NULL OR t_fleet IS NOT NULL));
CREATE INDEX p_agg_run ON p_agg(run_id, ts, t_fleet);
CREATE TABLE commands (
  id INTEGER PRIMARY KEY, run_id INTEGER NOT NULL REFERENCES runs(id), ts REAL, t_fleet REAL, seq INTEGER,
  alpha REAL NOT NULL, mode TEXT, n INTEGER, p_norm_target REAL, expires REAL, envelope BLOB, detail TEXT);
CREATE TABLE events (
  id INTEGER PRIMARY KEY, run_id INTEGER NOT NULL REFERENCES runs(id), ts REAL, kind TEXT NOT NULL, agent TEXT,
  detail TEXT NOT NULL DEFAULT '{}');
CREATE INDEX events_run_ts ON events(run_id, ts);
CREATE TABLE windows (
  run_id INTEGER NOT NULL REFERENCES runs(id), idx INTEGER NOT NULL, t0 REAL NOT NULL, t1 REAL NOT NULL,
  data TEXT NOT NULL, PRIMARY KEY (run_id, idx));
CREATE TABLE drops (
  run_id INTEGER NOT NULL REFERENCES runs(id), reason TEXT NOT NULL, count INTEGER NOT NULL,
  PRIMARY KEY (run_id, reason));
"""

_TM_SQL = ("INSERT INTO telemetry (run_id, ts, agent, t_fleet, sent_ts, s, temp_C, f, fnat, P, mode, alpha, slot, "
           "guard, ovr, round, degree, E, duty, lock, counters, extra) "
           "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)")
_P_AGG_SQL = ("INSERT INTO p_agg (run_id, ts, t_fleet, p_kW, n_live, n_reporting, alpha, p_ref_kW) "
              "VALUES (?, ?, ?, ?, ?, ?, ?, ?)")
_CMD_SQL = ("INSERT INTO commands (run_id, ts, t_fleet, seq, alpha, mode, n, p_norm_target, expires, envelope, detail) "
            "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)")
_EVENT_SQL = "INSERT INTO events (run_id, ts, kind, agent, detail) VALUES (?, ?, ?, ?, ?)"
_META_SQL = "INSERT OR REPLACE INTO run_meta VALUES (?, ?, ?)"
_DROPS_SQL = ("INSERT INTO drops VALUES (?, ?, ?) ON CONFLICT(run_id, reason) DO UPDATE SET "
              "count = count + excluded.count")
# telemetry fields kept in their own columns (the rest of a frame goes to ``extra``)
_TM_COLUMNS = frozenset(("k", "v", "src", "ts", "t", "s", "T", "f", "fnat", "P", "mode", "alpha", "slot", "guard", "ovr",
                         "E", "duty", "lock", "cnt"))
_TM_READ = ("agent", "ts", "t", "sent_ts", "s", "T", "f", "fnat", "P", "mode", "alpha", "slot", "guard", "ovr", "round",
            "degree", "E", "duty", "lock")


class StoreError(Exception):
    """The file is not a tclfleet store (or is newer than this code), or a run does not exist."""


class BadFrame(ValueError):
    """A record was refused; ``reason`` is the drop counter it is tallied under (for telemetry, the
    reason :func:`edge_agent.wire.decode_telemetry` gave)."""

    def __init__(self, reason: str, detail: str = "") -> None:
        self.reason, self.detail = reason, detail
        super().__init__(f"{reason}: {detail}" if detail else reason)


def validate_telemetry(frame: Any) -> dict[str, Any]:
    """``frame`` (msgpack bytes, or a map) as :func:`edge_agent.wire.decode_telemetry` accepts it;
    raises :class:`BadFrame` with the wire's drop reason."""
    if not isinstance(frame, (bytes, bytearray, memoryview)):
        try:
            frame = msgpack.packb(frame, use_bin_type=True)
        except (TypeError, ValueError, OverflowError) as e:
            raise BadFrame("malformed", type(e).__name__) from None
    try:
        return wire.decode_telemetry(bytes(frame))
    except wire.Drop as e:
        raise BadFrame(e.reason, str(e)) from None


# ------------------------------------------------------------------------------ records → rows

def _num(rec: Mapping[str, Any], key: str, required: bool = False) -> float | None:
    """``rec[key]`` as a finite float (None when absent, or not finite and not required)."""
    v = rec.get(key)
    if v is None:
        if required:
            raise BadFrame("schema", f"missing {key}")
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        try:
            v = float(v)          # numpy scalars
        except (TypeError, ValueError):
            raise BadFrame("type", f"{key} is {type(v).__name__}") from None
    v = float(v)
    if not math.isfinite(v):
        if required:
            raise BadFrame("range", f"{key} is not finite")
        return None
    return v


def _int(rec: Mapping[str, Any], key: str) -> int | None:
    v = rec.get(key)
    if v is None:
        return None
    try:
        if isinstance(v, bool) or int(v) != v:
            raise ValueError
    except (TypeError, ValueError, OverflowError):
        raise BadFrame("type", f"{key} is not an integer") from None
    return int(v)


def _dumps(obj: Any) -> str:
    return json.dumps(obj, default=json_default)


def _rows(run_id: int, kind: str, rec: Mapping[str, Any]) -> list[tuple[str, tuple]]:
    """The rows one record becomes (see :data:`RECORD_KINDS`); raises :class:`BadFrame`."""
    if kind == "telemetry":
        tm = validate_telemetry(rec.get("frame"))
        cons = tm["cons"]
        extra = {k: v for k, v in tm.items() if k not in _TM_COLUMNS}
        extra["cons"] = {k: v for k, v in cons.items() if k not in ("r", "D")}
        return [(_TM_SQL, (run_id, _num(rec, "ts"), tm["src"], tm["t"], tm["ts"], tm["s"], tm["T"], tm["f"], tm["fnat"],
                           tm["P"], tm["mode"], tm["alpha"], tm["slot"], tm["guard"], tm["ovr"], cons["r"], cons["D"],
                           tm["E"], tm["duty"], tm["lock"], json.dumps(tm["cnt"]), _dumps(extra)))]
    if kind == "sample":
        ts, t = _num(rec, "ts"), _num(rec, "t")
        if ts is None and t is None:
            raise BadFrame("schema", "a sample needs ts or t")
        return [(_P_AGG_SQL, (run_id, ts, t, _num(rec, "p_agg", required=True), _int(rec, "n_live"),
                              _int(rec, "n_reporting"), _num(rec, "alpha"), _num(rec, "p_ref")))]
    if kind == "command":
        detail = {k: v for k, v in rec.items() if k not in ("ts", "t", "seq", "alpha", "mode", "n", "p_norm_target",
                                                             "expires", "envelope")}
        env = rec.get("envelope")
        return [(_CMD_SQL, (run_id, _num(rec, "ts"), _num(rec, "t"), _int(rec, "seq"), _num(rec, "alpha", required=True),
                            rec.get("mode"), _int(rec, "n"), _num(rec, "p_norm_target"), _num(rec, "expires"),
                            None if env is None else bytes(env), _dumps(detail)))]
    if kind == "signal":     # the regulation signal frame the coordinator signed (or the observer verified)
        return [(_EVENT_SQL, (run_id, _num(rec, "ts"), "signal", None,
                              _dumps({k: v for k, v in rec.items() if k != "ts"})))]
    if kind == "membership":
        ev = rec.get("event")
        if ev not in MEMBERSHIP_EVENTS or not isinstance(rec.get("agent"), str):
            raise BadFrame("schema", "membership needs an agent and an event in " + "/".join(MEMBERSHIP_EVENTS))
        detail = {k: v for k, v in rec.items() if k not in ("ts", "agent", "event") and v not in (None, "")}
        return [(_EVENT_SQL, (run_id, _num(rec, "ts"), ev, rec["agent"], _dumps(detail)))]
    if kind == "event":
        if not isinstance(rec.get("kind"), str):
            raise BadFrame("schema", "an event needs a kind")
        return [(_EVENT_SQL, (run_id, _num(rec, "ts"), rec["kind"], rec.get("agent"), _dumps(rec.get("detail", {}))))]
    if kind == "meta":
        if not isinstance(rec.get("key"), str):
            raise BadFrame("schema", "meta needs a key")
        return [(_META_SQL, (run_id, rec["key"], _dumps(rec.get("value"))))]
    raise BadFrame("unknown_kind", repr(kind)[:40])


def _nbytes(kind: str, rec: Mapping[str, Any]) -> int:
    """What a queued record costs against a write-behind queue's byte bound (an estimate)."""
    if kind == "telemetry":
        fr = rec["frame"]
        return len(fr) if isinstance(fr, (bytes, bytearray, memoryview)) else 400 + 32 * len(fr.get("cnt", ()))
    return 100 + 32 * len(rec) + 32 * len(rec.get("detail", ()))


# ------------------------------------------------------------------------------ writers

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

    def __init__(self, store: TelemetryStore, run_id: int) -> None:
        self.store, self.run_id = store, run_id

    def record(self, kind: str, rec: Mapping[str, Any]) -> bool:
        return self.store.write(self.run_id, [(kind, rec)]) == 1


class WriteBehind(Recorder):
    """Records of one run queued for one writer thread, committed in batches at most ``flush_s``
    apart. The queue is bounded (``max_rows`` records, ``max_bytes``): beyond, records are shed and
    counted by kind (:attr:`shed`), and stored as drops ``shed:<kind>`` on :meth:`close`. ``meta``
    records are never shed. ``record`` returns whether the record was queued."""

    def __init__(self, store: TelemetryStore, run_id: int, flush_s: float = 0.5, max_rows: int = 500_000,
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
        return self._q.offer(kind, (kind, rec), _nbytes(kind, rec))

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


def _locked(fn):
    """Run a reader under the store's lock (the connection is shared between threads)."""
    @functools.wraps(fn)
    def wrapper(self, *a, **kw):
        with self._lock:
            return fn(self, *a, **kw)
    return wrapper


# ------------------------------------------------------------------------------ the store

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
        version = _detect_version(self.db, self.path)
        if version == SCHEMA_VERSION:
            return
        if version is None:
            if self.readonly:
                raise StoreError(f"{self.path}: not a tclfleet store (empty)")
            _create(self.db, "created")
            return
        if self.readonly:   # migrate a copy in memory: a read-only open never changes the file
            mem = sqlite3.connect(":memory:", isolation_level=None, check_same_thread=False)
            self.db.backup(mem)
            self.db.close()
            self.db = mem
        try:
            _migrate(self.db, version)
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
            self.db.executemany(_META_SQL, [(run_id, str(k), _dumps(v)) for k, v in dict(meta or {}).items()])
        return run_id

    def end_run(self, run_id: int, metrics: Mapping[str, Any] | None = None) -> None:
        with self._tx():
            self.db.execute("UPDATE runs SET ended = ?, metrics = ? WHERE id = ?",
                            (time.time(), _dumps(dict(metrics or {})), run_id))

    def write(self, run_id: int, records: Iterable[tuple[str, Mapping[str, Any]]], strict: bool = False) -> int:
        """Write records ``(kind, map)`` in one transaction; returns how many were stored. Refused
        records are counted in ``drops`` under their reason, or, with ``strict``, raise :class:`BadFrame`."""
        rows, bad = [], {}
        stored = 0
        for kind, rec in records:
            try:
                rows += _rows(run_id, kind, rec)
                stored += 1
            except BadFrame as e:
                if strict:
                    raise
                bad[e.reason] = bad.get(e.reason, 0) + 1
        with self._tx():
            for sql, args in rows:
                self.db.execute(sql, args)
            self.db.executemany(_DROPS_SQL, [(run_id, r, c) for r, c in bad.items()])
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
            self.db.executemany(_DROPS_SQL, [(run_id, r, int(c)) for r, c in counts.items()])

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
                                [(run_id, i, float(w["t0"]), float(w["t1"]), _dumps(dict(w)))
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


_TM_SQL_COLS = ("id", "agent", "ts", "t_fleet", "sent_ts", "s", "temp_C", "f", "fnat", "P", "mode", "alpha", "slot",
                "guard", "ovr", "round", "degree", "E", "duty", "lock")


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


def json_default(o: Any) -> Any:
    """``json.dumps(default=...)`` for what the records carry: numpy scalars and arrays, bytes (hex), else str."""
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (bytes, bytearray)):
        return o.hex()
    return str(o)


# ------------------------------------------------------------------------------ schema versions and migrations

def _tables(db: sqlite3.Connection) -> set[str]:
    return {r[0] for r in db.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}


def _columns(db: sqlite3.Connection, table: str) -> list[str]:
    return [r[1] for r in db.execute(f"PRAGMA table_info({table})")]


def _detect_version(db: sqlite3.Connection, path: Path) -> int | None:
    """The file's schema version: ``None`` for an empty file, 1 for the coordinator's store of schema 1,
    0 for the fleet harness's unversioned history; :class:`StoreError` for anything else."""
    tables = _tables(db)
    if not tables:
        return None
    if "schema_version" in tables:
        v = db.execute("SELECT MAX(version) FROM schema_version").fetchone()[0]
        if v is None or int(v) > SCHEMA_VERSION:
            raise StoreError(f"{path}: schema version {v!r}, this tclfleet reads up to {SCHEMA_VERSION}")
        return int(v)
    if {"meta", "runs"} <= tables:
        v = db.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()
        if v is not None and v[0] == "1":
            return 1
        raise StoreError(f"{path}: schema version {v and v[0]!r}, this tclfleet reads up to {SCHEMA_VERSION}")
    if {"events", "telemetry", "samples", "meta"} <= tables and "t_run" in _columns(db, "telemetry"):
        return 0
    raise StoreError(f"{path}: not a tclfleet store (tables {sorted(tables)})")


def _create_tables(db: sqlite3.Connection) -> None:
    for stmt in _SCHEMA.split(";"):
        if stmt.strip():
            db.execute(stmt)


def _create(db: sqlite3.Connection, note: str) -> None:
    db.execute("BEGIN IMMEDIATE")
    try:
        _create_tables(db)
        db.execute("INSERT INTO schema_version VALUES (?, ?, ?)", (SCHEMA_VERSION, time.time(), note))
        db.execute("COMMIT")
    except BaseException:
        db.execute("ROLLBACK")
        raise


def _rename_old(db: sqlite3.Connection, tables: Iterable[str], prefix: str) -> None:
    for name, in db.execute("SELECT name FROM sqlite_master WHERE type = 'index' AND sql IS NOT NULL").fetchall():
        db.execute(f"DROP INDEX {name}")
    for t in tables:
        db.execute(f"ALTER TABLE {t} RENAME TO {prefix}{t}")


def _from_store_v1(db: sqlite3.Connection) -> None:
    """from coordinator store schema 1 (meta table; membership table; commands.t wall or simulated time)"""
    old = ("meta", "runs", "telemetry", "p_agg", "commands", "membership", "windows", "drops")
    _rename_old(db, old, "_v1_")
    _create_tables(db)
    kinds = {}
    for rid, name, kind, started, ended, meta, metrics in db.execute("SELECT * FROM _v1_runs").fetchall():
        kinds[rid] = kind
        db.execute("INSERT INTO runs VALUES (?, ?, ?, ?, ?, ?)", (rid, name, kind, started, ended, metrics))
        db.executemany(_META_SQL, [(rid, k, _dumps(v)) for k, v in json.loads(meta or "{}").items()])

    def telemetry():
        for (i, rid, agent, t, ts, s, temp, f, P, mode, alpha, slot, extra) in db.execute(
                "SELECT * FROM _v1_telemetry ORDER BY id"):
            x = json.loads(extra) if extra else {}
            cons = x.pop("cons", {}) if isinstance(x.get("cons"), dict) else {}
            cnt = x.pop("cnt", None)
            cols = [x.pop(k, None) for k in ("fnat", "guard", "ovr")] + [cons.pop("r", None), cons.pop("D", None)] + [
                x.pop(k, None) for k in ("E", "duty", "lock")]
            if cons:
                x["cons"] = cons
            # schema 1 stored the frame's own ts (when the agent sent it); when it was received is unknown
            yield (i, rid, None, agent, t, ts, s, temp, f, cols[0], P, mode, alpha, slot, *cols[1:],
                   None if cnt is None else json.dumps(cnt), _dumps(x) if x else None)
    db.executemany("INSERT INTO telemetry VALUES (" + ",".join("?" * 23) + ")", telemetry())
    db.execute("INSERT INTO p_agg (run_id, t_fleet, p_kW, alpha, p_ref_kW) "
               "SELECT run_id, t, p_kW, alpha, p_ref_kW FROM _v1_p_agg ORDER BY run_id, t")
    for _id, rid, t, seq, alpha, mode, n, target, env, meta in db.execute(
            "SELECT * FROM _v1_commands ORDER BY id").fetchall():
        if mode == "regulate-signal":    # schema 1 kept the coordinator's signal frames with the commands
            db.execute(_EVENT_SQL, (rid, t, "signal", None, meta or "{}"))
            continue
        # schema 1's t: simulated seconds for offline load following, the coordinator's wall clock otherwise
        ts, tf = (None, t) if kinds.get(rid) == "loadfollow" else (t, None)
        db.execute(_CMD_SQL, (rid, ts, tf, seq, alpha, mode, n, target, None, env, meta))
    for rid, t, agent, event, detail in db.execute(
            "SELECT run_id, t, agent, event, detail FROM _v1_membership ORDER BY id").fetchall():
        db.execute(_EVENT_SQL, (rid, t, event, agent, _dumps({"detail": detail} if detail else {})))
    db.execute("INSERT INTO windows SELECT * FROM _v1_windows")
    db.execute("INSERT INTO drops SELECT * FROM _v1_drops")
    for t in old:
        db.execute(f"DROP TABLE _v1_{t}")


def _from_fleet_history(db: sqlite3.Connection) -> None:
    """from the fleet harness's history (events, telemetry, samples, meta; one run, no version)"""
    old = ("events", "telemetry", "samples", "meta")
    _rename_old(db, old, "_v0_")
    _create_tables(db)
    meta = {k: json.loads(v) for k, v in db.execute("SELECT key, value FROM _v0_meta")}
    span = [db.execute(f"SELECT MIN(ts), MAX(ts) FROM _v0_{t}").fetchone() for t in ("events", "telemetry", "samples")]
    lo = [s[0] for s in span if s[0] is not None]
    hi = [s[1] for s in span if s[1] is not None]
    sc = meta.get("scenario")
    name = sc.get("name", "fleet") if isinstance(sc, dict) else "fleet"
    started = meta.get("t0", min(lo) if lo else 0.0)
    rid = db.execute("INSERT INTO runs (name, kind, started, ended) VALUES (?, 'fleet', ?, ?)",
                     (str(name), started, max(hi) if hi else None)).lastrowid
    shed = meta.pop("history_shed", None) or {}
    db.executemany(_META_SQL, [(rid, k, _dumps(v)) for k, v in meta.items()])
    # the old writer's queue kinds were table names; shed records are counted by record kind now
    db.executemany(_DROPS_SQL, [(rid, "shed:" + {"events": "event", "samples": "sample"}.get(k, k), n)
                                for k, n in shed.items() if n])
    have = set(_columns(db, "_v0_telemetry"))
    cols = ", ".join(c if c in have else "NULL" for c in (
        "ts", "agent", "t_fleet", "s", "T", "f", "fnat", "P", "mode", "alpha", "slot", "guard", "ovr", "round",
        "degree", "E", "duty", "lock", "counters"))
    db.execute("INSERT INTO telemetry (run_id, ts, agent, t_fleet, s, temp_C, f, fnat, P, mode, alpha, slot, guard, "
               f"ovr, round, degree, E, duty, lock, counters) SELECT ?, {cols} FROM _v0_telemetry ORDER BY rowid", (rid,))
    db.execute("INSERT INTO p_agg (run_id, ts, p_kW, n_live, n_reporting) "
               "SELECT ?, ts, p_agg, n_live, n_reporting FROM _v0_samples ORDER BY rowid", (rid,))
    for ts, kind, agent, detail in db.execute("SELECT ts, kind, agent, detail FROM _v0_events ORDER BY rowid").fetchall():
        d = json.loads(detail) if detail else {}
        if kind == "command":    # the commands the harness observed (verified) have their own table now
            rest = {k: v for k, v in d.items() if k not in ("seq", "alpha", "mode", "n", "expires")}
            db.execute(_CMD_SQL, (rid, ts, None, d.get("seq"), d.get("alpha"), d.get("mode"), d.get("n"), None,
                                  d.get("expires"), None, _dumps(rest)))
        else:
            db.execute(_EVENT_SQL, (rid, ts, kind, agent, _dumps(d)))
    for t in old:
        db.execute(f"DROP TABLE _v0_{t}")


# every older version has one step towards the current one: version -> (next version, migration)
_MIGRATIONS: dict[int, tuple[int, Callable[[sqlite3.Connection], None]]] = {
    0: (2, _from_fleet_history),
    1: (2, _from_store_v1),
}


def _migrate(db: sqlite3.Connection, version: int) -> None:
    """Bring a file from ``version`` to :data:`SCHEMA_VERSION`, all in one transaction."""
    db.execute("PRAGMA foreign_keys = OFF")
    db.execute("BEGIN IMMEDIATE")
    try:
        while version != SCHEMA_VERSION:
            to, step = _MIGRATIONS[version]
            step(db)
            db.execute("INSERT INTO schema_version VALUES (?, ?, ?)",
                       (to, time.time(), f"migrated {(step.__doc__ or '').strip()}"))
            version = to
        bad = db.execute("PRAGMA foreign_key_check").fetchall()
        if bad:
            raise StoreError(f"migration left rows without their run: {bad[:5]}")
        db.execute("COMMIT")
    except BaseException:
        db.execute("ROLLBACK")
        raise
