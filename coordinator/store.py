"""Telemetry store: one SQLite file in WAL mode (embedded, no server).

Tables
------
``runs``        one row per run (name, kind, start/end, JSON metadata, JSON metrics)
``telemetry``   agent samples: fleet clock ``t``, wall ``ts``, switch ``s``, temperature ``temp_C``,
                frequency ``f``, power ``P``, mode, α, slot (+ the rest of the frame as JSON)
``p_agg``       aggregate power per time: ``p_kW``, α in force, ``p_ref_kW``
``commands``    α commands issued: seq, α, mode, n, P_norm target, signed envelope (BLOB)
``membership``  join / leave / fault / slot events per agent
``windows``     load-following control windows (JSON row per window)
``drops``       bad telemetry frames per run and reason (dropped, never half-written)

Durability: every ``add_*`` call is its own transaction, committed before it returns. In WAL
mode a committed transaction survives the writer process being killed (SIGKILL) — the test
suite kills a writer subprocess mid-stream and checks that every sample it reported committed
is there. ``synchronous = NORMAL`` (default) is durable against process crashes;
``synchronous="FULL"`` also against power loss, at the price of an fsync per commit. Batched
``add_*_many`` calls are atomic: all rows of a batch or none.
"""

from __future__ import annotations

import functools
import json
import math
import sqlite3
import threading
import time
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import msgpack

from edge_agent.modes import MODES

SCHEMA_VERSION = 1
_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS runs (
  id INTEGER PRIMARY KEY, name TEXT NOT NULL, kind TEXT NOT NULL, started REAL NOT NULL, ended REAL,
  meta TEXT NOT NULL DEFAULT '{}', metrics TEXT);
CREATE TABLE IF NOT EXISTS telemetry (
  id INTEGER PRIMARY KEY, run_id INTEGER NOT NULL REFERENCES runs(id), agent TEXT NOT NULL, t REAL NOT NULL,
  ts REAL, s INTEGER NOT NULL CHECK (s IN (0, 1)), temp_C REAL NOT NULL, f REAL NOT NULL, P REAL NOT NULL,
  mode TEXT, alpha REAL, slot INTEGER, extra TEXT);
CREATE INDEX IF NOT EXISTS telemetry_run_t ON telemetry(run_id, t);
CREATE TABLE IF NOT EXISTS p_agg (
  run_id INTEGER NOT NULL REFERENCES runs(id), t REAL NOT NULL, p_kW REAL NOT NULL, alpha REAL, p_ref_kW REAL,
  PRIMARY KEY (run_id, t));
CREATE TABLE IF NOT EXISTS commands (
  id INTEGER PRIMARY KEY, run_id INTEGER NOT NULL REFERENCES runs(id), t REAL NOT NULL, seq INTEGER,
  alpha REAL NOT NULL, mode TEXT, n INTEGER, p_norm_target REAL, envelope BLOB, meta TEXT);
CREATE TABLE IF NOT EXISTS membership (
  id INTEGER PRIMARY KEY, run_id INTEGER NOT NULL REFERENCES runs(id), t REAL NOT NULL, agent TEXT NOT NULL,
  event TEXT NOT NULL CHECK (event IN ('join', 'leave', 'fault', 'slot', 'recover')), detail TEXT);
CREATE TABLE IF NOT EXISTS windows (
  run_id INTEGER NOT NULL REFERENCES runs(id), idx INTEGER NOT NULL, t0 REAL NOT NULL, t1 REAL NOT NULL,
  data TEXT NOT NULL, PRIMARY KEY (run_id, idx));
CREATE TABLE IF NOT EXISTS drops (
  run_id INTEGER NOT NULL REFERENCES runs(id), reason TEXT NOT NULL, count INTEGER NOT NULL,
  PRIMARY KEY (run_id, reason));
"""
MAX_FRAME_BYTES = 4096
MAX_AGENT_LEN = 64


class StoreError(Exception):
    """The store file is not a tclfleet store, or a run does not exist."""


class BadFrame(ValueError):
    """A telemetry frame failed validation; ``reason`` is the drop counter it is tallied under."""

    def __init__(self, reason: str, detail: str = "") -> None:
        self.reason, self.detail = reason, detail
        super().__init__(f"{reason}: {detail}" if detail else reason)


def _finite(o: Mapping, key: str, lo: float, hi: float, required: bool = True) -> float | None:
    if key not in o:
        if required:
            raise BadFrame("schema", f"missing {key}")
        return None
    v = o[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise BadFrame("type", f"{key} is {type(v).__name__}")
    v = float(v)
    if not math.isfinite(v) or not (lo <= v <= hi):
        raise BadFrame("range", f"{key} = {v!r} outside [{lo:g}, {hi:g}]")
    return v


def validate_frame(frame: Any) -> dict[str, Any]:
    """Validate one telemetry frame (msgpack bytes or a map) and return the row to insert.

    Required: ``src`` (agent id), ``t`` (fleet clock, s), ``s`` (0/1), ``T`` (°C), ``f`` (Hz),
    ``P`` (kW). Optional: ``ts`` (unix s), ``mode``, ``alpha`` (rad), ``slot``; other fields are
    kept as JSON in ``extra``. Raises :class:`BadFrame`.
    """
    if isinstance(frame, (bytes, bytearray, memoryview)):
        if len(frame) > MAX_FRAME_BYTES:
            raise BadFrame("size", f"{len(frame)} bytes > {MAX_FRAME_BYTES}")
        try:
            frame = msgpack.unpackb(bytes(frame), raw=False, strict_map_key=True, max_map_len=256,
                                    max_array_len=4096, max_str_len=4096, max_bin_len=4096, max_ext_len=0)
        except Exception as e:  # noqa: BLE001 - msgpack raises many types on garbage
            raise BadFrame("malformed", type(e).__name__) from None
    if not isinstance(frame, dict):
        raise BadFrame("malformed", "frame is not a map")
    if "k" in frame and frame["k"] != "tm":
        raise BadFrame("schema", f"kind {frame['k']!r} is not telemetry")
    src = frame.get("src")
    if not isinstance(src, str) or not (1 <= len(src) <= MAX_AGENT_LEN) or not src.isprintable():
        raise BadFrame("schema", "src must be an agent id string")
    s = frame.get("s")
    if isinstance(s, bool) or s not in (0, 1):
        raise BadFrame("range", "s must be 0 or 1")
    row = {"agent": src, "t": _finite(frame, "t", -1e12, 1e12), "ts": _finite(frame, "ts", 0, 1e11, False),
           "s": int(s), "T": _finite(frame, "T", -100, 200), "f": _finite(frame, "f", 0, 1e3),
           "P": _finite(frame, "P", 0, 1e4), "alpha": _finite(frame, "alpha", -1e3, 1e3, False)}
    mode = frame.get("mode")
    if mode is not None and mode not in MODES:
        raise BadFrame("range", "mode")
    row["mode"] = mode
    slot = frame.get("slot")
    if slot is not None and (isinstance(slot, bool) or not isinstance(slot, int) or abs(slot) > 2**62):
        raise BadFrame("type", "slot")
    row["slot"] = slot
    rest = {k: v for k, v in frame.items() if k not in {"src", "t", "ts", "s", "T", "f", "P", "alpha", "mode", "slot",
                                                          "k", "v"}}
    try:
        row["extra"] = json.dumps(rest, allow_nan=False) if rest else None
    except (TypeError, ValueError):
        raise BadFrame("type", "extra fields are not JSON-able") from None
    return row


def _locked(fn):
    """Run a reader under the store's lock (the connection is shared between threads)."""
    @functools.wraps(fn)
    def wrapper(self, *a, **kw):
        with self._lock:
            return fn(self, *a, **kw)
    return wrapper


class TelemetryStore:
    """A SQLite telemetry store (see module docstring). Use as a context manager or call :meth:`close`."""

    def __init__(self, path: str | Path, synchronous: str = "NORMAL", readonly: bool = False) -> None:
        if synchronous not in ("NORMAL", "FULL"):
            raise ValueError("synchronous must be NORMAL or FULL")
        self.path = Path(path)
        if readonly:
            if not self.path.exists():
                raise StoreError(f"{self.path}: no such store")
            self.db = sqlite3.connect(f"file:{self.path}?mode=ro", uri=True, isolation_level=None,
                                      check_same_thread=False)
        else:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.db = sqlite3.connect(self.path, isolation_level=None, timeout=30.0, check_same_thread=False)
        self._lock = threading.RLock()   # one connection shared by the coordinator's threads
        try:
            self.db.execute("PRAGMA foreign_keys = ON")
            if not readonly:
                mode = self.db.execute("PRAGMA journal_mode = WAL").fetchone()[0]
                if mode.lower() != "wal":
                    raise StoreError(f"{self.path}: cannot switch to WAL mode (got {mode})")
                self.db.execute(f"PRAGMA synchronous = {synchronous}")
                self.db.executescript("BEGIN;" + _SCHEMA + "COMMIT;")
                self.db.execute("INSERT OR IGNORE INTO meta VALUES ('schema_version', ?)", (str(SCHEMA_VERSION),))
            ver = self.db.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()
        except sqlite3.DatabaseError as e:
            self.db.close()
            raise StoreError(f"{self.path}: not a tclfleet store ({e})") from None
        if ver is None or int(ver[0]) != SCHEMA_VERSION:
            self.db.close()
            raise StoreError(f"{self.path}: schema version {ver and ver[0]!r}, expected {SCHEMA_VERSION}")
        self.drops: dict[tuple[int, str], int] = {}

    def __enter__(self) -> TelemetryStore:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def close(self) -> None:
        self.db.close()

    # --------------------------------------------------------------------------- writing
    def _tx(self):
        return _Tx(self.db, self._lock)

    def begin_run(self, name: str, kind: str = "run", meta: Mapping[str, Any] | None = None,
                  started: float | None = None) -> int:
        with self._tx():
            cur = self.db.execute("INSERT INTO runs (name, kind, started, meta) VALUES (?, ?, ?, ?)",
                                  (name, kind, time.time() if started is None else started,
                                   json.dumps(dict(meta or {}), default=str)))
        return int(cur.lastrowid)

    def end_run(self, run_id: int, metrics: Mapping[str, Any] | None = None) -> None:
        with self._tx():
            self.db.execute("UPDATE runs SET ended = ?, metrics = ? WHERE id = ?",
                            (time.time(), json.dumps(dict(metrics or {}), default=_json_default), run_id))

    def _drop(self, run_id: int, reason: str) -> None:
        self.drops[(run_id, reason)] = self.drops.get((run_id, reason), 0) + 1
        with self._tx():
            self.db.execute("INSERT INTO drops VALUES (?, ?, 1) ON CONFLICT(run_id, reason) DO UPDATE SET "
                            "count = count + 1", (run_id, reason))

    _TM_SQL = ("INSERT INTO telemetry (run_id, agent, t, ts, s, temp_C, f, P, mode, alpha, slot, extra) "
               "VALUES (:run_id, :agent, :t, :ts, :s, :T, :f, :P, :mode, :alpha, :slot, :extra)")

    def add_telemetry(self, run_id: int, frame: Any) -> bool:
        """Validate and commit one frame; a bad frame is dropped and counted. Returns True if stored."""
        try:
            row = validate_frame(frame)
        except BadFrame as e:
            self._drop(run_id, e.reason)
            return False
        with self._tx():
            self.db.execute(self._TM_SQL, {**row, "run_id": run_id})
        return True

    def add_telemetry_many(self, run_id: int, frames: Iterable[Any]) -> int:
        """Validate frames, commit all good ones in one transaction; bad ones are counted. Returns stored count."""
        rows, bad = [], {}
        for fr in frames:
            try:
                rows.append({**validate_frame(fr), "run_id": run_id})
            except BadFrame as e:
                bad[e.reason] = bad.get(e.reason, 0) + 1
        with self._tx():
            self.db.executemany(self._TM_SQL, rows)
            for reason, c in bad.items():
                self.db.execute("INSERT INTO drops VALUES (?, ?, ?) ON CONFLICT(run_id, reason) DO UPDATE SET "
                                "count = count + excluded.count", (run_id, reason, c))
        for reason, c in bad.items():
            self.drops[(run_id, reason)] = self.drops.get((run_id, reason), 0) + c
        return len(rows)

    def add_p_agg(self, run_id: int, t: float, p_kW: float, alpha: float | None = None,
                  p_ref_kW: float | None = None) -> None:
        """Commit one aggregate-power sample (kW at fleet time t, s)."""
        if not (math.isfinite(t) and math.isfinite(p_kW)):
            raise ValueError("t and p_kW must be finite")
        with self._tx():
            self.db.execute("INSERT INTO p_agg VALUES (?, ?, ?, ?, ?)", (run_id, float(t), float(p_kW),
                                                                       _opt(alpha), _opt(p_ref_kW)))

    def add_p_agg_many(self, run_id: int, t, p, alpha=None, p_ref=None) -> None:
        """Commit many samples atomically (arrays of equal length)."""
        import numpy as np

        t, p = np.asarray(t, dtype=float), np.asarray(p, dtype=float)
        a = np.full(t.size, np.nan) if alpha is None else np.asarray(alpha, dtype=float)
        r = np.full(t.size, np.nan) if p_ref is None else np.asarray(p_ref, dtype=float)
        if not (t.size == p.size == a.size == r.size):
            raise ValueError("t, p, alpha, p_ref must have equal length")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(p))):
            raise ValueError("t and p must be finite")
        rows = [(run_id, float(ti), float(pi), _opt(ai), _opt(ri)) for ti, pi, ai, ri in zip(t, p, a, r)]
        with self._tx():
            self.db.executemany("INSERT INTO p_agg VALUES (?, ?, ?, ?, ?)", rows)

    def add_command(self, run_id: int, t: float, alpha: float, seq: int | None = None, mode: str | None = None,
                    n: int | None = None, p_norm_target: float | None = None, envelope: bytes | None = None,
                    meta: Mapping[str, Any] | None = None) -> None:
        with self._tx():
            self.db.execute("INSERT INTO commands (run_id, t, seq, alpha, mode, n, p_norm_target, envelope, meta) "
                            "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                            (run_id, float(t), seq, float(alpha), mode, n, _opt(p_norm_target), envelope,
                             json.dumps(dict(meta or {}), default=_json_default)))

    def add_membership(self, run_id: int, t: float, agent: str, event: str, detail: str = "") -> None:
        with self._tx():
            self.db.execute("INSERT INTO membership (run_id, t, agent, event, detail) VALUES (?, ?, ?, ?, ?)",
                            (run_id, float(t), agent, event, detail))

    def add_windows(self, run_id: int, windows: list[Mapping[str, Any]]) -> None:
        with self._tx():
            self.db.executemany("INSERT INTO windows VALUES (?, ?, ?, ?, ?)",
                                [(run_id, i, float(w["t0"]), float(w["t1"]), json.dumps(dict(w), default=_json_default))
                                 for i, w in enumerate(windows)])

    def record_loadfollow(self, res: Any, name: str = "loadfollow", meta: Mapping[str, Any] | None = None) -> int:
        """Store a :class:`coordinator.loadfollow.LoadFollowResult`: P_agg, P_ref, commands, windows, metrics."""
        run = self.begin_run(name, "loadfollow", {**dict(meta or {}), "method": res.config.method,
                                                  "window_s": res.config.window_s, "target": res.config.target})
        sim = res.sim
        p_ref = res.reference(sim.t) if res.config.target == "rms_kW" else None
        self.add_p_agg_many(run, sim.t, sim.p_agg, sim.alpha, p_ref)
        for c in res.commands:
            self.add_command(run, c["t"], c["alpha"], mode="desync", n=res.calc.n, p_norm_target=c["p_norm_target"],
                             meta={"p_norm_cmd": c["p_norm_cmd"], "method": c["method"], "choose_s": c["choose_s"]})
        self.add_windows(run, res.windows)
        self.end_run(run, res.metrics)
        return run

    def sink(self, run_id: int):
        """A ``sink(kind, record)`` callable for :class:`coordinator.service` history records.

        ``"telemetry"`` (decoded frame) → :meth:`add_telemetry` (bad frames dropped and counted);
        ``"sample"`` ``{t, p_agg, alpha, ...}`` → :meth:`add_p_agg`; ``"command"`` ``{ts, n, alpha,
        mode, ...}`` → :meth:`add_command`; ``"membership"`` ``{ts, agent, event, detail?}`` →
        :meth:`add_membership`. Unknown kinds are counted as drops (``unknown_kind``).
        """
        def _sink(kind: str, rec: Mapping[str, Any]) -> None:
            if kind == "telemetry":
                self.add_telemetry(run_id, rec)
            elif kind == "sample":
                self.add_p_agg(run_id, float(rec.get("t", rec.get("ts"))), float(rec["p_agg"]), rec.get("alpha"),
                               rec.get("p_ref"))
            elif kind == "command":
                extra = {k: v for k, v in rec.items() if k not in ("ts", "alpha", "mode", "n", "seq")}
                self.add_command(run_id, float(rec.get("ts", time.time())), float(rec["alpha"]), seq=rec.get("seq"),
                                 mode=rec.get("mode"), n=rec.get("n"), envelope=rec.get("envelope"), meta=extra)
            elif kind == "signal":
                # the regulation signal frame the coordinator published (kept with the commands)
                self.add_command(run_id, float(rec.get("ts", time.time())), 0.0, mode="regulate-signal",
                                 meta={k: v for k, v in rec.items() if k != "ts"})
            elif kind == "membership":
                self.add_membership(run_id, float(rec.get("ts", time.time())), str(rec["agent"]), str(rec["event"]),
                                    str(rec.get("detail", "")))
            else:
                self._drop(run_id, "unknown_kind")
        return _sink

    # --------------------------------------------------------------------------- reading
    @_locked
    def runs(self) -> list[dict[str, Any]]:
        cur = self.db.execute("SELECT id, name, kind, started, ended, meta, metrics FROM runs ORDER BY id")
        return [{"id": r[0], "name": r[1], "kind": r[2], "started": r[3], "ended": r[4], "meta": json.loads(r[5]),
                 "metrics": json.loads(r[6]) if r[6] else None} for r in cur]

    def run(self, run: int | str) -> dict[str, Any]:
        """A run by id or by name (the latest of that name)."""
        rs = self.runs()
        for r in reversed(rs):
            if (isinstance(run, int) and r["id"] == run) or (isinstance(run, str) and (r["name"] == run or
                                                                                    str(r["id"]) == run)):
                return r
        raise StoreError(f"{self.path}: no run {run!r} (have: {[(r['id'], r['name']) for r in rs][:20]})")

    @_locked
    def p_agg(self, run_id: int):
        import numpy as np

        rows = self.db.execute("SELECT t, p_kW, alpha, p_ref_kW FROM p_agg WHERE run_id = ? ORDER BY t",
                               (run_id,)).fetchall()
        a = np.array(rows, dtype=float).reshape(-1, 4)
        return {"t": a[:, 0], "p_kW": a[:, 1], "alpha": a[:, 2], "p_ref_kW": a[:, 3]}

    @_locked
    def telemetry(self, run_id: int) -> list[dict[str, Any]]:
        cur = self.db.execute("SELECT agent, t, ts, s, temp_C, f, P, mode, alpha, slot FROM telemetry WHERE run_id = ? "
                              "ORDER BY t, id", (run_id,))
        keys = ("agent", "t", "ts", "s", "T", "f", "P", "mode", "alpha", "slot")
        return [dict(zip(keys, r)) for r in cur]

    @_locked
    def commands(self, run_id: int) -> list[dict[str, Any]]:
        cur = self.db.execute("SELECT t, seq, alpha, mode, n, p_norm_target, meta FROM commands WHERE run_id = ? "
                              "ORDER BY t, id", (run_id,))
        return [{"t": r[0], "seq": r[1], "alpha": r[2], "mode": r[3], "n": r[4], "p_norm_target": r[5],
                 "meta": json.loads(r[6]) if r[6] else {}} for r in cur]

    @_locked
    def membership(self, run_id: int) -> list[dict[str, Any]]:
        cur = self.db.execute("SELECT t, agent, event, detail FROM membership WHERE run_id = ? ORDER BY t, id",
                              (run_id,))
        return [{"t": r[0], "agent": r[1], "event": r[2], "detail": r[3]} for r in cur]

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


def _opt(x: Any) -> float | None:
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def _json_default(o: Any) -> Any:
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


# ------------------------------------------------------------------------------------ report

def render_report(store_path: str | Path, run: int | str, out: str | Path, overwrite: bool = False) -> Path:
    """``tclfleet report``: plots (P_agg/P_ref, α, P_norm per window, telemetry) and a metrics table (Markdown)."""
    import matplotlib
    import numpy as np

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tclfleet.runfolder import atomic_dir, write_json

    with TelemetryStore(store_path, readonly=True) as st:
        r = st.run(run)
        rid = r["id"]
        pa = st.p_agg(rid)
        tm = st.telemetry(rid)
        cmds = st.commands(rid)
        wins = st.windows(rid)
        mem = st.membership(rid)
        drops = st.drop_counts(rid)
    with atomic_dir(out, overwrite=overwrite) as tmp:
        lines = [f"# Run {rid}: {r['name']} ({r['kind']})", ""]
        lines += ["| metric | value |", "|---|---|"]
        metrics = r["metrics"] or {}
        for k, v in metrics.items():
            if isinstance(v, dict):
                for k2, v2 in v.items():
                    lines.append(f"| {k}.{k2} | {_fmt(v2)} |")
            else:
                lines.append(f"| {k} | {_fmt(v)} |")
        lines += [f"| samples (P_agg) | {pa['t'].size} |", f"| telemetry rows | {len(tm)} |",
                  f"| commands | {len(cmds)} |", f"| membership events | {len(mem)} |",
                  f"| dropped frames | {sum(drops.values())} {drops if drops else ''} |", ""]
        if pa["t"].size:
            fig, ax = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
            th = pa["t"] / 3600
            ax[0].plot(th, pa["p_kW"], lw=0.4, color="0.6", label="P_agg")
            if np.any(np.isfinite(pa["p_ref_kW"])):
                ax[0].plot(th, pa["p_ref_kW"], lw=0.8, color="C1", label="P_ref")
            if wins:
                edges = np.array([[w["t0"], w["t1"]] for w in wins]).ravel() / 3600
                ax[0].plot(edges, np.repeat([w["p_rms_kW"] for w in wins], 2), color="C0", lw=1.6,
                           label="P_agg RMS per window")
                ax[0].plot(edges, np.repeat([w["p_mean_kW"] for w in wins], 2), color="C2", lw=1.0, ls="--",
                           label="P_agg mean per window")
            ax[0].set_ylabel("kW")
            ax[0].legend(fontsize=7)
            ax[1].plot(th, pa["alpha"], color="C4")
            ax[1].set_ylabel("α, rad")
            ax[1].set_xlabel("time, h")
            for a in ax:
                a.grid(True, alpha=0.3)
            fig.tight_layout()
            fig.savefig(tmp / "p_agg.png", dpi=110)
            plt.close(fig)
            lines.append("![P_agg](p_agg.png)")
        if wins:
            fig, ax = plt.subplots(figsize=(10, 3))
            edges = np.array([[w["t0"], w["t1"]] for w in wins]).ravel() / 3600
            ax.plot(edges, np.repeat([w["p_norm_target"] for w in wins], 2), label="target")
            ax.plot(edges, np.repeat([w["p_norm_measured"] for w in wins], 2), label="measured")
            ax.set_ylabel("P_norm, %")
            ax.set_xlabel("time, h")
            ax.legend()
            ax.grid(True, alpha=0.3)
            fig.tight_layout()
            fig.savefig(tmp / "p_norm.png", dpi=110)
            plt.close(fig)
            lines.append("![P_norm](p_norm.png)")
        if tm:
            fig, ax = plt.subplots(2, 1, figsize=(10, 5), sharex=True)
            agents = sorted({x["agent"] for x in tm})[:12]
            for a in agents:
                xs = [x for x in tm if x["agent"] == a]
                ax[0].plot([x["t"] for x in xs], [x["T"] for x in xs], lw=0.8, label=a)
                ax[1].plot([x["t"] for x in xs], [x["f"] for x in xs], lw=0.8)
            ax[0].set_ylabel("T, °C")
            ax[1].set_ylabel("f, Hz")
            ax[1].set_xlabel("fleet time, s")
            ax[0].legend(fontsize=6, ncol=4)
            fig.tight_layout()
            fig.savefig(tmp / "telemetry.png", dpi=110)
            plt.close(fig)
            lines.append("![telemetry](telemetry.png)")
        if mem:
            lines += ["", "| t | agent | event | detail |", "|---|---|---|---|"]
            lines += [f"| {m['t']:.1f} | {m['agent']} | {m['event']} | {m['detail']} |" for m in mem[:200]]
        (tmp / "report.md").write_text("\n".join(lines) + "\n")
        write_json(tmp / "metrics.json", {"run": r, "drops": drops, "samples": int(pa["t"].size),
                                          "telemetry_rows": len(tm), "commands": len(cmds)})
    return Path(out)


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)
