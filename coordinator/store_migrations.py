"""Schema versions of the store's file: which one a file is at, creating a new one, migrating old ones.

A file in an older format is migrated on open: schema 1 of the store (the coordinator's store,
version in ``meta``) and the fleet harness's unversioned history (``events``/``telemetry``/``samples``/
``meta``, one run per file). A read-only open migrates an in-memory copy and leaves the file as it was
(:class:`coordinator.store.TelemetryStore`).
"""

from __future__ import annotations

import json
import sqlite3
import time
from collections.abc import Callable, Iterable
from pathlib import Path

from .store_records import to_json
from .store_schema import (
    ADD_DROPS,
    INSERT_COMMAND,
    INSERT_EVENT,
    SCHEMA_VERSION,
    UPSERT_META,
    StoreError,
    create_tables,
)


def _tables(db: sqlite3.Connection) -> set[str]:
    return {r[0] for r in db.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}


def _columns(db: sqlite3.Connection, table: str) -> list[str]:
    return [r[1] for r in db.execute(f"PRAGMA table_info({table})")]


def detect_version(db: sqlite3.Connection, path: Path) -> int | None:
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


def create_current(db: sqlite3.Connection, note: str) -> None:
    """Create the tables of an empty file at :data:`SCHEMA_VERSION`, noting why."""
    db.execute("BEGIN IMMEDIATE")
    try:
        create_tables(db)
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
    create_tables(db)
    kinds = {}
    for rid, name, kind, started, ended, meta, metrics in db.execute("SELECT * FROM _v1_runs").fetchall():
        kinds[rid] = kind
        db.execute("INSERT INTO runs VALUES (?, ?, ?, ?, ?, ?)", (rid, name, kind, started, ended, metrics))
        db.executemany(UPSERT_META, [(rid, k, to_json(v)) for k, v in json.loads(meta or "{}").items()])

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
                   None if cnt is None else json.dumps(cnt), to_json(x) if x else None)
    db.executemany("INSERT INTO telemetry VALUES (" + ",".join("?" * 23) + ")", telemetry())
    db.execute("INSERT INTO p_agg (run_id, t_fleet, p_kW, alpha, p_ref_kW) "
               "SELECT run_id, t, p_kW, alpha, p_ref_kW FROM _v1_p_agg ORDER BY run_id, t")
    for _id, rid, t, seq, alpha, mode, n, target, env, meta in db.execute(
            "SELECT * FROM _v1_commands ORDER BY id").fetchall():
        if mode == "regulate-signal":    # schema 1 kept the coordinator's signal frames with the commands
            db.execute(INSERT_EVENT, (rid, t, "signal", None, meta or "{}"))
            continue
        # schema 1's t: simulated seconds for offline load following, the coordinator's wall clock otherwise
        ts, tf = (None, t) if kinds.get(rid) == "loadfollow" else (t, None)
        db.execute(INSERT_COMMAND, (rid, ts, tf, seq, alpha, mode, n, target, None, env, meta))
    for rid, t, agent, event, detail in db.execute(
            "SELECT run_id, t, agent, event, detail FROM _v1_membership ORDER BY id").fetchall():
        db.execute(INSERT_EVENT, (rid, t, event, agent, to_json({"detail": detail} if detail else {})))
    db.execute("INSERT INTO windows SELECT * FROM _v1_windows")
    db.execute("INSERT INTO drops SELECT * FROM _v1_drops")
    for t in old:
        db.execute(f"DROP TABLE _v1_{t}")


def _from_fleet_history(db: sqlite3.Connection) -> None:
    """from the fleet harness's history (events, telemetry, samples, meta; one run, no version)"""
    old = ("events", "telemetry", "samples", "meta")
    _rename_old(db, old, "_v0_")
    create_tables(db)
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
    db.executemany(UPSERT_META, [(rid, k, to_json(v)) for k, v in meta.items()])
    # the old writer's queue kinds were table names; shed records are counted by record kind now
    db.executemany(ADD_DROPS, [(rid, "shed:" + {"events": "event", "samples": "sample"}.get(k, k), n)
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
            db.execute(INSERT_COMMAND, (rid, ts, None, d.get("seq"), d.get("alpha"), d.get("mode"), d.get("n"), None,
                                  d.get("expires"), None, to_json(rest)))
        else:
            db.execute(INSERT_EVENT, (rid, ts, kind, agent, to_json(d)))
    for t in old:
        db.execute(f"DROP TABLE _v0_{t}")


# every older version has one step towards the current one: version -> (next version, migration)
_MIGRATIONS: dict[int, tuple[int, Callable[[sqlite3.Connection], None]]] = {
    0: (2, _from_fleet_history),
    1: (2, _from_store_v1),
}


def migrate(db: sqlite3.Connection, version: int) -> None:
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
