"""Telemetry store: WAL mode, per-sample commits surviving SIGKILL, bad frames dropped and counted
(by the wire's validator, the only one), the write-behind queue (bounded, shed and counted,
batched), and files of both older formats migrated on open."""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import time

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from coordinator.store import TelemetryStore
from coordinator.store_records import BadFrame, validate_telemetry
from coordinator.store_schema import SCHEMA_VERSION, StoreError
from edge_agent import wire

WIRE_REASONS = {"malformed", "schema", "kind", "version", "range", "nonfinite", "size"}


def frame(i, agent="a1", **kw):
    """A telemetry frame as an agent sends it (every field the wire requires)."""
    f = {"k": "tm", "v": 1, "src": agent, "ts": 1.8e9 + i, "t": float(i), "s": i % 2, "T": 24.0 + 0.01 * i,
         "f": 0.003, "fnat": 0.0031, "P": 1.66 * (i % 2), "mode": "desync", "alpha": 0.0628, "slot": 3, "guard": 0,
         "ovr": 0, "cons": {"y": 0.003, "z": 1.0, "r": i, "D": 2, "est": 0.003}, "cnt": {"rx": i}, "duty": 0.5,
         "dnat": 0.5, "Prated": 1.66, "lock": 0, "offer": [0.1, 0.2], "E": 0.5 * i}
    f.update(kw)
    return f


def test_wal_and_round_trip(tmp_path):
    db = tmp_path / "s.db"
    with TelemetryStore(db) as s:
        assert s.db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        assert s.version == SCHEMA_VERSION
        run = s.begin_run("r1", "emulation", {"n": 2})
        assert s.add_telemetry(run, msgpack.packb(frame(0)), ts=5.0)
        assert s.add_telemetry(run, frame(1, agent="a2"), ts=6.0)
        s.add_p_agg(run, 0.0, 3.2, alpha=0.1, p_ref_kW=3.0)
        w = s.writer(run)
        assert w.command(0.1, ts=7.0, seq=7, mode="desync", n=2, envelope=b"\x01\x02", moved=1)
        assert w.membership("a2", "join", ts=0.5, detail="slot 1")
        assert w.event("fault", None, ts=8.0, fault="kill")
        s.end_run(run, {"rmse": 1.5})
    with TelemetryStore(db, readonly=True) as s:
        r = s.run("r1")
        assert r["metrics"] == {"rmse": 1.5} and r["meta"] == {"n": 2} and r["ended"] is not None
        tm = s.telemetry(r["id"])
        assert [x["agent"] for x in tm] == ["a1", "a2"] and tm[1]["T"] == pytest.approx(24.01)
        assert tm[1]["ts"] == 6.0 and tm[1]["sent_ts"] == 1.8e9 + 1 and tm[1]["t"] == 1.0
        assert tm[1]["round"] == 1 and tm[1]["cnt"] == {"rx": 1} and tm[1]["extra"]["offer"] == [0.1, 0.2]
        assert s.p_agg(r["id"])["p_ref_kW"][0] == 3.0
        c = s.commands(r["id"])[0]
        assert c["seq"] == 7 and c["ts"] == 7.0 and c["detail"] == {"moved": 1}
        assert s.db.execute("SELECT envelope FROM commands").fetchone()[0] == b"\x01\x02"
        assert s.membership(r["id"]) == [{"ts": 0.5, "agent": "a2", "event": "join", "detail": "slot 1"}]
        assert [e["kind"] for e in s.events(r["id"])] == ["join", "fault"]
        assert s.counts(r["id"])["membership"] == 1
        with pytest.raises(StoreError, match="no run"):
            s.run("nope")


def test_bad_frames_dropped_counted_never_half_written(tmp_path):
    bad = [b"\xc1garbage", msgpack.packb([1, 2]), msgpack.packb(frame(0, s=2)), msgpack.packb(frame(0, T=float("nan"))),
           frame(0, f="fast"), frame(0, src=""), frame(0, k="g"), {k: v for k, v in frame(0).items() if k != "P"},
           frame(0, mode="party"), frame(0, slot=1.5), b"x" * 5000, frame(0, s=True),
           frame(0, extra_field=1), {k: v for k, v in frame(0).items() if k not in ("k", "v")}, frame(0, v=2)]
    with TelemetryStore(tmp_path / "s.db") as s:
        run = s.begin_run("r")
        for b in bad:
            assert not s.add_telemetry(run, b)
        assert s.db.execute("SELECT COUNT(*) FROM telemetry").fetchone()[0] == 0
        counts = s.drop_counts(run)
        assert sum(counts.values()) == len(bad)
        assert set(counts) <= WIRE_REASONS
        # a batch: good rows committed together, bad ones counted
        n = s.add_telemetry_many(run, [frame(1), bad[2], frame(2), bad[0]])
        assert n == 2 and s.db.execute("SELECT COUNT(*) FROM telemetry").fetchone()[0] == 2
        assert sum(s.drop_counts(run).values()) == len(bad) + 2
        # a failing batch (bad run id → foreign key) leaves nothing behind
        with pytest.raises(sqlite3.IntegrityError):
            s.add_telemetry_many(9999, [frame(3), frame(4)])
        assert s.db.execute("SELECT COUNT(*) FROM telemetry").fetchone()[0] == 2


def test_the_store_accepts_exactly_what_the_wire_accepts():
    """One validator: for frames the wire accepts the store keeps them as decoded, for the others
    it drops them under the wire's own reason."""
    for f in (frame(3), frame(4, s=7), frame(5, cnt={"x": -1}), frame(6, offer=[1, 2]), frame(7, P=-1.0)):
        raw = wire.encode_telemetry({k: v for k, v in f.items() if k not in ("k", "v")})
        try:
            want = wire.decode_telemetry(raw)
        except wire.Drop as e:
            with pytest.raises(BadFrame) as got:
                validate_telemetry(f)
            assert got.value.reason == e.reason
        else:
            assert validate_telemetry(f) == want == validate_telemetry(raw)


def test_sink_for_the_service_records(tmp_path):
    """The records coordinator/service.py emits, written from another thread."""
    import threading

    with TelemetryStore(tmp_path / "s.db") as s:
        run = s.begin_run("svc", "emulation")
        sink = s.sink(run)
        recs = [("membership", {"ts": 10.0, "agent": "a1", "event": "join"}),
                ("telemetry", {"ts": 10.5, "frame": frame(1)}),
                ("telemetry", {"ts": 10.6, "frame": frame(2, s=7)}),
                ("sample", {"ts": 11.0, "t": 1.5, "p_agg": 12.5, "n_live": 3, "n_reporting": 3, "alpha": 0.2}),
                ("command", {"ts": 12.0, "n": 3, "alpha": 2.09, "mode": "desync", "moved": 1, "bytes": 180}),
                ("signal", {"ts": 12.5, "t": 2.0, "r": 0.3, "cap": 1.0, "base": 5.0}),
                ("membership", {"ts": 13.0, "agent": "a1", "event": "leave"}),
                ("weird", {})]
        th = threading.Thread(target=lambda: [sink(k, r) for k, r in recs])
        th.start()
        th.join()
        assert len(s.telemetry(run)) == 1
        assert [m["event"] for m in s.membership(run)] == ["join", "leave"]
        pa = s.p_agg(run)
        assert pa["p_kW"].tolist() == [12.5] and pa["t"].tolist() == [1.5] and pa["n_live"].tolist() == [3]
        c = s.commands(run)
        assert c[0]["n"] == 3 and c[0]["detail"] == {"moved": 1, "bytes": 180}
        assert s.events(run, ["signal"])[0]["detail"] == {"t": 2.0, "r": 0.3, "cap": 1.0, "base": 5.0}
        assert s.drop_counts(run) == {"range": 1, "unknown_kind": 1}


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=300))
def test_validate_telemetry_fuzz(raw):
    try:
        validate_telemetry(raw)
    except BadFrame as e:
        assert e.reason in WIRE_REASONS


def test_write_behind_batches_sheds_and_counts(tmp_path):
    with TelemetryStore(tmp_path / "s.db") as s:
        run = s.begin_run("wb", "fleet")
        wb = s.write_behind(run, flush_s=60.0, max_rows=5, max_bytes=1 << 20)
        with s._lock:     # the writer cannot commit: its queue fills and what does not fit is shed
            queued = [wb.telemetry(frame(i), ts=100.0 + i) for i in range(8)]
            wb.meta("t0", 99.0)                   # meta is never shed
            wb.event("fault", None, ts=1.0, fault="kill")
            assert s.counts(run)["telemetry"] == 0
        assert 5 <= queued.count(True) <= 6 and not all(queued)
        wb.close()
        got, shed = s.counts(run)["telemetry"], wb.shed
        assert got == queued.count(True) and got + shed["telemetry"] == 8
        drops = s.drop_counts(run)
        assert drops["shed:telemetry"] == shed["telemetry"] > 0 and drops["shed:event"] == shed["event"] == 1
        assert s.run(run)["meta"]["t0"] == 99.0
        assert [x["ts"] for x in s.telemetry(run)] == sorted(100.0 + i for i, q in enumerate(queued) if q)


WRITER = r"""
import sys, time
from coordinator.store import TelemetryStore
s = TelemetryStore(sys.argv[1])
run = s.begin_run("crash")
print(run, flush=True)
i = 0
while True:
    s.add_telemetry(run, {"k": "tm", "v": 1, "src": "a%d" % (i % 7), "ts": 1.8e9, "t": float(i), "s": i % 2,
                          "T": 24.0, "f": 0.003, "fnat": 0.003, "P": 1.66, "mode": "desync", "alpha": 0.0, "slot": 0,
                          "guard": 0, "ovr": 0, "cons": {"y": 0.0, "z": 1.0, "r": 0, "D": 0, "est": 0.0},
                          "cnt": {}, "duty": 0.5, "dnat": 0.5, "Prated": 1.66, "lock": 0, "offer": [0.0, 0.0],
                          "E": 0.0}, ts=1e9 + i)
    s.add_p_agg(run, float(i), 100.0 + i)
    print(i, flush=True)   # reported only after both commits returned
    i += 1
"""


def test_sigkilled_writer_loses_no_committed_sample(tmp_path):
    db = tmp_path / "crash.db"
    p = subprocess.Popen([sys.executable, "-c", WRITER, str(db)], stdout=subprocess.PIPE, text=True,
                         env={**os.environ, "PYTHONPATH": os.getcwd()})
    run = int(p.stdout.readline())
    last = -1
    deadline = time.time() + 20
    while last < 300 and time.time() < deadline:
        line = p.stdout.readline()
        if not line:
            break
        last = int(line)
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    assert last >= 300, "writer too slow"
    with TelemetryStore(db) as s:       # recovery from the WAL happens on open
        tm = s.telemetry(run)
        pa = s.p_agg(run)
        assert s.db.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    # every sample the writer reported as committed is there, in order, with nothing half-written
    assert len(tm) >= last + 1 and pa["t"].size >= last + 1
    assert [x["t"] for x in tm[: last + 1]] == [float(i) for i in range(last + 1)]
    assert all(x["T"] == 24.0 and x["P"] == 1.66 for x in tm)
    assert list(pa["p_kW"][: last + 1]) == [100.0 + i for i in range(last + 1)]


def test_not_a_store(tmp_path):
    f = tmp_path / "junk.db"
    f.write_bytes(b"not sqlite at all" * 100)
    with pytest.raises(StoreError, match="not a tclfleet store"):
        TelemetryStore(f)
    with pytest.raises(StoreError, match="no such store"):
        TelemetryStore(tmp_path / "missing.db", readonly=True)
    other = tmp_path / "other.db"
    con = sqlite3.connect(other)
    con.execute("CREATE TABLE things (x)")
    con.commit()
    con.close()
    with pytest.raises(StoreError, match="not a tclfleet store"):
        TelemetryStore(other)
    with TelemetryStore(tmp_path / "new.db") as s:
        s.db.execute("INSERT INTO schema_version VALUES (?, 0, 'from the future')", (SCHEMA_VERSION + 1,))
    with pytest.raises(StoreError, match="reads up to"):
        TelemetryStore(tmp_path / "new.db", readonly=True)


# ------------------------------------------------------------------ files of the older formats

# coordinator/store.py, schema 1 (as it shipped)
V1_DDL = """
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE runs (
  id INTEGER PRIMARY KEY, name TEXT NOT NULL, kind TEXT NOT NULL, started REAL NOT NULL, ended REAL,
  meta TEXT NOT NULL DEFAULT '{}', metrics TEXT);
CREATE TABLE telemetry (
  id INTEGER PRIMARY KEY, run_id INTEGER NOT NULL REFERENCES runs(id), agent TEXT NOT NULL, t REAL NOT NULL,
  ts REAL, s INTEGER NOT NULL CHECK (s IN (0, 1)), temp_C REAL NOT NULL, f REAL NOT NULL, P REAL NOT NULL,
  mode TEXT, alpha REAL, slot INTEGER, extra TEXT);
CREATE INDEX telemetry_run_t ON telemetry(run_id, t);
CREATE TABLE p_agg (
  run_id INTEGER NOT NULL REFERENCES runs(id), t REAL NOT NULL, p_kW REAL NOT NULL, alpha REAL, p_ref_kW REAL,
  PRIMARY KEY (run_id, t));
CREATE TABLE commands (
  id INTEGER PRIMARY KEY, run_id INTEGER NOT NULL REFERENCES runs(id), t REAL NOT NULL, seq INTEGER,
  alpha REAL NOT NULL, mode TEXT, n INTEGER, p_norm_target REAL, envelope BLOB, meta TEXT);
CREATE TABLE membership (
  id INTEGER PRIMARY KEY, run_id INTEGER NOT NULL REFERENCES runs(id), t REAL NOT NULL, agent TEXT NOT NULL,
  event TEXT NOT NULL CHECK (event IN ('join', 'leave', 'fault', 'slot', 'recover')), detail TEXT);
CREATE TABLE windows (run_id INTEGER NOT NULL REFERENCES runs(id), idx INTEGER NOT NULL, t0 REAL NOT NULL,
  t1 REAL NOT NULL, data TEXT NOT NULL, PRIMARY KEY (run_id, idx));
CREATE TABLE drops (run_id INTEGER NOT NULL REFERENCES runs(id), reason TEXT NOT NULL, count INTEGER NOT NULL,
  PRIMARY KEY (run_id, reason));
INSERT INTO meta VALUES ('schema_version', '1');
INSERT INTO runs VALUES (1, 'coordinator', 'coordinator', 1000.0, 1100.0, '{"fleet": "f1", "mode": "desync"}',
                         '{"live": 2, "counters": {"tm_accepted": 2}}');
INSERT INTO runs VALUES (2, 'loadfollow-x', 'loadfollow', 2000.0, 2001.0, '{"method": "exact"}', '{"rmse_pct": 3.5}');
INSERT INTO telemetry VALUES (1, 1, 'a1', 10.0, 1010.0, 1, 24.5, 0.003, 1.66, 'desync', 0.5, 0,
  '{"fnat": 0.0031, "guard": 0, "ovr": 2, "cons": {"y": 0.003, "z": 1.0, "r": 7, "D": 2, "est": 0.003},
    "cnt": {"rx_gossip": 12}, "duty": 0.48, "dnat": 0.5, "Prated": 1.66, "lock": 0, "offer": [0.1, 0.2], "E": 3.0}');
INSERT INTO telemetry VALUES (2, 1, 'a2', 10.5, NULL, 0, 25.0, 0.003, 0.0, NULL, NULL, NULL, NULL);
INSERT INTO p_agg VALUES (1, 10.0, 1.66, 0.5, NULL);
INSERT INTO p_agg VALUES (1, 11.0, 3.32, 0.5, NULL);
INSERT INTO p_agg VALUES (2, 0.0, 100.0, 0.1, 99.0);
INSERT INTO commands VALUES (1, 1, 1005.0, NULL, 3.14, 'desync', 2, NULL, NULL, '{"moved": 0, "bytes": 200}');
INSERT INTO commands VALUES (2, 1, 1006.0, NULL, 0.0, 'regulate-signal', NULL, NULL, NULL, '{"r": 0.2, "cap": 1.0}');
INSERT INTO commands VALUES (3, 2, 1800.0, NULL, 0.2, 'desync', 30, 12.5, NULL, '{"method": "exact"}');
INSERT INTO membership VALUES (1, 1, 1001.0, 'a1', 'join', '');
INSERT INTO membership VALUES (2, 1, 1002.0, 'a2', 'join', 'slot 1');
INSERT INTO windows VALUES (2, 0, 0.0, 1800.0, '{"t0": 0.0, "t1": 1800.0, "p_norm_target": 12.5}');
INSERT INTO drops VALUES (1, 'range', 4);
"""

# tclfleet/fleet/history.py before the stores were one (no version; one run per file)
FLEET_DDL = """
CREATE TABLE events(ts REAL, t_run REAL, kind TEXT, agent TEXT, detail TEXT);
CREATE TABLE telemetry(ts REAL, t_run REAL, agent TEXT, t_fleet REAL, s INTEGER, T REAL, f REAL,
    fnat REAL, P REAL, mode TEXT, alpha REAL, slot INTEGER, guard INTEGER, ovr INTEGER, round INTEGER,
    degree INTEGER, counters TEXT, E REAL, duty REAL, lock INTEGER);
CREATE TABLE samples(ts REAL, t_run REAL, p_agg REAL, n_live INTEGER, n_reporting INTEGER);
CREATE TABLE meta(key TEXT PRIMARY KEY, value TEXT);
CREATE INDEX telemetry_agent ON telemetry(agent, t_run);
INSERT INTO meta VALUES ('t0', '5000.0');
INSERT INTO meta VALUES ('scenario', '{"name": "old_fleet", "duration_s": 10}');
INSERT INTO meta VALUES ('agents', '{"a0": {"neighbours": ["a1"]}, "a1": {"neighbours": ["a0"]}}');
INSERT INTO meta VALUES ('history_shed', '{"telemetry": 3, "samples": 1}');
INSERT INTO events VALUES (4990.0, -10.0, 'process_start', NULL, '{"process": "router"}');
INSERT INTO events VALUES (4995.0, -5.0, 'join', 'a0', '{}');
INSERT INTO events VALUES (5002.0, 2.0, 'command', NULL,
  '{"seq": 4, "alpha": 3.14, "mode": "desync", "n": 2, "expires": 5030.0, "slots": {"a0": 0, "a1": 1}}');
INSERT INTO events VALUES (5003.0, 3.0, 'fault', NULL, '{"fault": "kill", "t_s": 3}');
INSERT INTO telemetry VALUES (5001.0, 1.0, 'a0', 20.0, 1, 27.0, 0.003, 0.0031, 1.66, 'desync', 3.14, 0, 0, 0, 9, 1,
                              '{"tx_gossip": 5}', 1.5, 0.45, 0);
INSERT INTO telemetry VALUES (5001.5, 1.5, 'a1', 20.5, 0, 26.5, 0.003, 0.0029, 0.0, 'desync', 3.14, 1, 0, 0, 9, 1,
                              '{"tx_gossip": 6}', 1.0, 0.44, 0);
INSERT INTO samples VALUES (5001.0, 1.0, 1.66, 2, 2);
INSERT INTO samples VALUES (5001.5, 1.5, 1.66, 2, 2);
"""


def old_file(path, ddl):
    con = sqlite3.connect(path)
    con.executescript(ddl)
    con.commit()
    con.close()
    return path


def check_v1(s):
    runs = s.runs()[:2]
    assert [(r["id"], r["name"], r["kind"]) for r in runs] == [(1, "coordinator", "coordinator"),
                                                               (2, "loadfollow-x", "loadfollow")]
    assert runs[0]["meta"] == {"fleet": "f1", "mode": "desync"} and runs[0]["metrics"]["live"] == 2
    tm = s.telemetry(1)
    assert [x["agent"] for x in tm] == ["a1", "a2"]
    a1 = tm[0]
    # schema 1's ts was when the agent sent the frame; the frame's other fields come out of extra
    assert a1["sent_ts"] == 1010.0 and a1["ts"] is None and a1["t"] == 10.0 and a1["T"] == 24.5
    assert (a1["fnat"], a1["ovr"], a1["round"], a1["degree"], a1["duty"], a1["E"]) == (0.0031, 2, 7, 2, 0.48, 3.0)
    assert a1["cnt"] == {"rx_gossip": 12} and a1["extra"]["offer"] == [0.1, 0.2] and a1["extra"]["cons"]["y"] == 0.003
    assert tm[1]["fnat"] is None and tm[1]["cnt"] == {}
    pa = s.p_agg(1)
    assert pa["t"].tolist() == [10.0, 11.0] and pa["p_kW"].tolist() == [1.66, 3.32]
    # a coordinator's command time was its wall clock; load following's was simulated time
    c1, c2 = s.commands(1), s.commands(2)
    assert [(c["ts"], c["t"], c["alpha"]) for c in c1] == [(1005.0, None, 3.14)] and c1[0]["detail"]["bytes"] == 200
    assert [(c["ts"], c["t"], c["p_norm_target"]) for c in c2] == [(None, 1800.0, 12.5)]
    assert s.events(1, ["signal"]) == [{"ts": 1006.0, "kind": "signal", "agent": None,
                                        "detail": {"r": 0.2, "cap": 1.0}}]
    assert s.membership(1) == [{"ts": 1001.0, "agent": "a1", "event": "join", "detail": ""},
                               {"ts": 1002.0, "agent": "a2", "event": "join", "detail": "slot 1"}]
    assert s.windows(2)[0]["p_norm_target"] == 12.5 and s.drop_counts(1) == {"range": 4}


def check_fleet(s):
    r = s.runs()[0]
    assert (r["name"], r["kind"], r["started"], r["ended"]) == ("old_fleet", "fleet", 5000.0, 5003.0)
    assert r["meta"]["t0"] == 5000.0 and set(r["meta"]["agents"]) == {"a0", "a1"} and "history_shed" not in r["meta"]
    assert s.drop_counts(r["id"]) == {"shed:telemetry": 3, "shed:sample": 1}
    tm = s.telemetry(r["id"])
    assert [(x["agent"], x["ts"], x["t"], x["T"], x["round"], x["E"]) for x in tm] == [
        ("a0", 5001.0, 20.0, 27.0, 9, 1.5), ("a1", 5001.5, 20.5, 26.5, 9, 1.0)]
    assert tm[1]["cnt"] == {"tx_gossip": 6}
    assert s.p_agg(r["id"])["ts"].tolist() == [5001.0, 5001.5]
    assert [e["kind"] for e in s.events(r["id"])] == ["process_start", "join", "fault"]
    assert s.commands(r["id"]) == [{"ts": 5002.0, "t": None, "seq": 4, "alpha": 3.14, "mode": "desync", "n": 2,
                                    "p_norm_target": None, "expires": 5030.0, "detail": {"slots": {"a0": 0, "a1": 1}}}]
    assert s.membership(r["id"])[0]["agent"] == "a0"


@pytest.mark.parametrize("ddl, check, version", [(V1_DDL, check_v1, 1), (FLEET_DDL, check_fleet, 0)],
                         ids=["coordinator-schema-1", "fleet-history"])
def test_an_old_file_opens_migrated(tmp_path, ddl, check, version):
    # read-only: a migrated copy in memory, the file left as it was
    path = old_file(tmp_path / "old.sqlite", ddl)
    before = path.read_bytes()
    with TelemetryStore(path, readonly=True) as s:
        assert s.migrated_from == version and s.version == SCHEMA_VERSION
        check(s)
    assert path.read_bytes() == before
    # writable: migrated in place, once; then it is a store like any other
    with TelemetryStore(path) as s:
        assert s.migrated_from == version
        check(s)
        notes = s.db.execute("SELECT version, note FROM schema_version").fetchall()
        assert [v for v, _ in notes] == [SCHEMA_VERSION] and notes[0][1].startswith("migrated from")
        run = s.begin_run("after", "coordinator")
        assert s.add_telemetry(run, frame(1))
    with TelemetryStore(path, readonly=True) as s:
        assert s.migrated_from is None
        check(s)
        assert len(s.telemetry(s.run("after")["id"])) == 1
    con = sqlite3.connect(path)
    assert con.execute("PRAGMA foreign_key_check").fetchall() == []
    assert not [t for (t,) in con.execute("SELECT name FROM sqlite_master") if t.startswith("_v")]
    con.close()


def test_a_failed_migration_leaves_the_old_file(tmp_path):
    path = old_file(tmp_path / "old.sqlite", V1_DDL + "INSERT INTO telemetry VALUES (3, 1, 'a3', 1.0, NULL, 1, 24.0, "
                                                        "0.003, 1.0, NULL, NULL, NULL, 'not json');")
    with pytest.raises(StoreError, match="cannot migrate from schema 1"):
        TelemetryStore(path)
    con = sqlite3.connect(path)
    assert con.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone() == ("1",)
    assert con.execute("SELECT COUNT(*) FROM telemetry").fetchone() == (3,)
    con.close()
