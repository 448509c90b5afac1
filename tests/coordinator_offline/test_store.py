"""Telemetry store: WAL mode, per-sample commits surviving SIGKILL, bad frames dropped and counted."""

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

from coordinator.store import BadFrame, StoreError, TelemetryStore, validate_frame


def frame(i, agent="a1", **kw):
    f = {"k": "tm", "v": 1, "src": agent, "ts": 1.8e9 + i, "t": float(i), "s": i % 2, "T": 24.0 + 0.01 * i,
         "f": 0.003, "P": 1.66, "mode": "desync", "alpha": 0.0628, "slot": 3, "cnt": {"rx": i}}
    f.update(kw)
    return f


def test_wal_and_round_trip(tmp_path):
    db = tmp_path / "s.db"
    with TelemetryStore(db) as s:
        assert s.db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        run = s.begin_run("r1", "emulation", {"n": 2})
        assert s.add_telemetry(run, msgpack.packb(frame(0)))
        assert s.add_telemetry(run, frame(1, agent="a2"))
        s.add_p_agg(run, 0.0, 3.2, alpha=0.1, p_ref_kW=3.0)
        s.add_command(run, 0.0, 0.1, seq=7, mode="desync", n=2, envelope=b"\x01\x02")
        s.add_membership(run, 0.5, "a2", "join", "slot 1")
        s.end_run(run, {"rmse": 1.5})
    with TelemetryStore(db, readonly=True) as s:
        r = s.run("r1")
        assert r["metrics"] == {"rmse": 1.5} and r["meta"] == {"n": 2} and r["ended"] is not None
        tm = s.telemetry(r["id"])
        assert [x["agent"] for x in tm] == ["a1", "a2"] and tm[1]["T"] == pytest.approx(24.01)
        assert s.p_agg(r["id"])["p_ref_kW"][0] == 3.0
        assert s.commands(r["id"])[0]["seq"] == 7
        assert s.membership(r["id"])[0]["event"] == "join"
        with pytest.raises(StoreError, match="no run"):
            s.run("nope")


def test_bad_frames_dropped_counted_never_half_written(tmp_path):
    bad = [b"\xc1garbage", msgpack.packb([1, 2]), msgpack.packb(frame(0, s=2)), msgpack.packb(frame(0, T=float("nan"))),
           frame(0, f="fast"), frame(0, src=""), frame(0, k="g"), {k: v for k, v in frame(0).items() if k != "P"},
           frame(0, mode="party"), frame(0, slot=1.5), b"x" * 5000, frame(0, s=True)]
    with TelemetryStore(tmp_path / "s.db") as s:
        run = s.begin_run("r")
        for b in bad:
            assert not s.add_telemetry(run, b)
        assert s.db.execute("SELECT COUNT(*) FROM telemetry").fetchone()[0] == 0
        counts = s.drop_counts(run)
        assert sum(counts.values()) == len(bad)
        assert set(counts) <= {"malformed", "schema", "type", "range", "size"}
        # a batch: good rows committed together, bad ones counted
        n = s.add_telemetry_many(run, [frame(1), bad[2], frame(2), bad[0]])
        assert n == 2 and s.db.execute("SELECT COUNT(*) FROM telemetry").fetchone()[0] == 2
        assert sum(s.drop_counts(run).values()) == len(bad) + 2
        # a failing batch (bad run id → foreign key) leaves nothing behind
        with pytest.raises(sqlite3.IntegrityError):
            s.add_telemetry_many(9999, [frame(3), frame(4)])
        assert s.db.execute("SELECT COUNT(*) FROM telemetry").fetchone()[0] == 2


def test_sink_for_the_service_records(tmp_path):
    """The history records coordinator/service.py emits, written from another thread."""
    import threading

    with TelemetryStore(tmp_path / "s.db") as s:
        run = s.begin_run("svc", "emulation")
        sink = s.sink(run)
        recs = [("membership", {"ts": 10.0, "agent": "a1", "event": "join"}),
                ("telemetry", frame(1)),
                ("telemetry", frame(2, s=7)),
                ("sample", {"ts": 11.0, "t": 1.5, "p_agg": 12.5, "n_live": 3, "n_reporting": 3, "alpha": 0.2}),
                ("command", {"ts": 12.0, "n": 3, "alpha": 2.09, "mode": "desync", "moved": 1, "bytes": 180}),
                ("membership", {"ts": 13.0, "agent": "a1", "event": "leave"}),
                ("weird", {})]
        th = threading.Thread(target=lambda: [sink(k, r) for k, r in recs])
        th.start()
        th.join()
        assert len(s.telemetry(run)) == 1
        assert [m["event"] for m in s.membership(run)] == ["join", "leave"]
        assert s.p_agg(run)["p_kW"].tolist() == [12.5]
        c = s.commands(run)
        assert c[0]["n"] == 3 and c[0]["meta"]["moved"] == 1
        assert s.drop_counts(run) == {"range": 1, "unknown_kind": 1}


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=300))
def test_validate_frame_fuzz(raw):
    try:
        validate_frame(raw)
    except BadFrame as e:
        assert e.reason in {"malformed", "schema", "type", "range", "size"}


WRITER = r"""
import sys, time
from coordinator.store import TelemetryStore
s = TelemetryStore(sys.argv[1])
run = s.begin_run("crash")
print(run, flush=True)
i = 0
while True:
    s.add_telemetry(run, {"src": "a%d" % (i % 7), "t": float(i), "s": i % 2, "T": 24.0, "f": 0.003, "P": 1.66})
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
