"""The store's SQLite schema (version 2): the tables, the statements that write them, the version.

Tables
------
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
"""

from __future__ import annotations

import sqlite3

SCHEMA_VERSION = 2

DDL = """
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

INSERT_TELEMETRY = ("INSERT INTO telemetry (run_id, ts, agent, t_fleet, sent_ts, s, temp_C, f, fnat, P, mode, alpha, "
                    "slot, guard, ovr, round, degree, E, duty, lock, counters, extra) "
                    "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)")
INSERT_P_AGG = ("INSERT INTO p_agg (run_id, ts, t_fleet, p_kW, n_live, n_reporting, alpha, p_ref_kW) "
                "VALUES (?, ?, ?, ?, ?, ?, ?, ?)")
INSERT_COMMAND = ("INSERT INTO commands (run_id, ts, t_fleet, seq, alpha, mode, n, p_norm_target, expires, envelope, "
                  "detail) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)")
INSERT_EVENT = "INSERT INTO events (run_id, ts, kind, agent, detail) VALUES (?, ?, ?, ?, ?)"
UPSERT_META = "INSERT OR REPLACE INTO run_meta VALUES (?, ?, ?)"
ADD_DROPS = ("INSERT INTO drops VALUES (?, ?, ?) ON CONFLICT(run_id, reason) DO UPDATE SET "
             "count = count + excluded.count")
# telemetry fields kept in their own columns (the rest of a frame goes to ``extra``)
FRAME_FIELDS_IN_COLUMNS = frozenset(("k", "v", "src", "ts", "t", "s", "T", "f", "fnat", "P", "mode", "alpha", "slot",
                                     "guard", "ovr", "E", "duty", "lock", "cnt"))


class StoreError(Exception):
    """The file is not a tclfleet store (or is newer than this code), or a run does not exist."""


def create_tables(db: sqlite3.Connection) -> None:
    """The tables and indexes of :data:`SCHEMA_VERSION` (in the caller's transaction)."""
    for stmt in DDL.split(";"):
        if stmt.strip():
            db.execute(stmt)
