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

:func:`load_history` reads a recorded run back as arrays (:class:`Run`), for the checkers.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from coordinator.store import RUN_FOLDER_STORE, TelemetryStore
from coordinator.store_writers import WriteBehind

if TYPE_CHECKING:
    from .scenario import FleetScenario

__all__ = ["HISTORY_FILE", "SERIES", "History", "Run", "load_history"]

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


# counters kept as time series per agent (columns ``c:<name>`` of Run.tm), for the checkers that
# difference them over intervals
SERIES = ("tx_gossip", "rx_gossip", "worker_rx_overload", "cmd_rx", "cmd_applied", "cmd_rejected_bad_signature",
          "cmd_rejected_unknown_key", "cmd_rejected_replayed", "cmd_rejected_expired", "cmd_next_key")


@dataclass
class Run:
    """The history in arrays."""

    t0: float
    duration: float
    agents: dict[str, dict]
    tm: dict[str, dict[str, np.ndarray]]
    counters: dict[str, dict]
    events: list[dict]
    samples: np.ndarray
    hosts: dict[str, Any] | None = None     # emulated hosts: {"agents": {agent: host}, "count", ...}

    def events_of(self, *kinds: str) -> list[dict]:
        return [e for e in self.events if e["kind"] in kinds]


# the per-agent telemetry arrays of Run.tm and the store's telemetry fields they hold
_TM_ARRAYS = {"t_fleet": "t", "s": "s", "T": "T", "f": "f", "fnat": "fnat", "P": "P", "alpha": "alpha",
              "slot": "slot", "guard": "guard", "ovr": "ovr", "E": "E", "duty": "duty", "lock": "lock",
              "D": "degree"}


def load_history(db: Path, sc: FleetScenario) -> Run:
    """The fleet run recorded in the store ``db`` (a run folder's history), times re-based on the
    moment the fleet was up (meta ``t0``), whatever the recorder's own origin. Valid commands the
    observer verified are events of kind ``command`` here, in time order with the others."""
    with TelemetryStore(db, readonly=True) as st:
        run = st.run()
        rid, meta = run["id"], run["meta"]
        t0 = meta.get("t0", 0.0)
        tm: dict[str, dict[str, list]] = {}
        last_cnt: dict[str, dict] = {}
        for r in st.iter_telemetry(rid):
            d = tm.get(r["agent"])
            if d is None:
                d = tm[r["agent"]] = {c: [] for c in ("t_run", *_TM_ARRAYS, "fl", "mode", *(f"c:{k}" for k in SERIES))}
            d["t_run"].append(r["ts"] - t0)
            for c, f in _TM_ARRAYS.items():
                d[c].append(r[f])
            d["fl"].append(r["extra"].get("fl", r["f"]))   # the law's frequency (a history without it: f)
            d["mode"].append(r["mode"])
            cnt = last_cnt[r["agent"]] = r["cnt"]
            for k in SERIES:
                d[f"c:{k}"].append(cnt.get(k, 0))
        events = st.events(rid) + [
            {"ts": c["ts"], "kind": "command", "agent": None,
             "detail": {**c["detail"], "seq": c["seq"], "alpha": c["alpha"], "mode": c["mode"], "n": c["n"],
                        "expires": c["expires"]}} for c in st.commands(rid)]
        pa = st.p_agg(rid)
    arrays = {a: {c: np.asarray(v) for c, v in d.items()} for a, d in tm.items()}
    events.sort(key=lambda e: e["ts"])
    for e in events:
        e["t_run"] = e["ts"] - t0
    samples = np.column_stack([pa["ts"] - t0, pa["p_kW"], pa["n_live"], pa["n_reporting"]]).reshape(-1, 4)
    return Run(t0=t0, duration=sc.duration_s, agents=meta.get("agents", {}), tm=arrays,
               counters=last_cnt, events=events, samples=samples, hosts=meta.get("hosts"))
