"""A recorded run as a timeline of dashboard frames (``tclfleet dashboard RUN_FOLDER``).

Every record of the run is read from its store in time order (telemetry streamed in chunks, the
small tables at once), fed to a :class:`~tclfleet.dashboard.board.Board`, and a frame with its
grid is taken every ``step_s`` of wall time: the page's time slider moves over these frames.
"""

from __future__ import annotations

import heapq
import json
import math
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from coordinator.store import RUN_FOLDER_STORE, TelemetryStore
from coordinator.store_records import MEMBERSHIP_EVENTS
from coordinator.store_schema import StoreError
from tclbase.errors import UsageError

from .board import Board, comfort_band


def store_path(path: str | Path) -> Path:
    """The store of a run folder (``history.sqlite`` inside it) or a store file itself."""
    p = Path(path)
    if p.is_dir():
        p = p / RUN_FOLDER_STORE
    if not p.is_file():
        raise UsageError(f"{path}: no recorded run here (expected a run folder with {RUN_FOLDER_STORE}, or a store file)")
    return p


def _records(st: TelemetryStore, run_id: int) -> Iterator[tuple[float, int, str, dict[str, Any]]]:
    """Every record of the run as ``(ts, order, kind, record)``, merged in time order."""
    small: list[tuple[float, int, str, dict[str, Any]]] = []
    pa = st.p_agg(run_id)
    for i in range(pa["ts"].size):
        if math.isfinite(pa["ts"][i]):
            small.append((float(pa["ts"][i]), 1, "sample", {"ts": float(pa["ts"][i]), "p_agg": float(pa["p_kW"][i]),
                                                            "n_live": int(pa["n_live"][i]) if math.isfinite(pa["n_live"][i]) else None}))
    for m in st.membership(run_id):
        if m["ts"] is not None:
            small.append((m["ts"], 0, "membership", m))
    for c in st.commands(run_id):
        if c["ts"] is not None:
            small.append((c["ts"], 2, "command", c))
    for e in st.events(run_id):
        if e["ts"] is None or (e["agent"] is not None and e["kind"] in MEMBERSHIP_EVENTS):
            continue   # membership events came above
        if e["kind"] == "signal":
            small.append((e["ts"], 2, "signal", {"ts": e["ts"], **e["detail"]}))
        else:
            small.append((e["ts"], 3, "event", e))
    small.sort(key=lambda x: (x[0], x[1]))
    tele = ((r["ts"], 0, "telemetry", {"ts": r["ts"], "frame": {**r, "src": r["agent"], **(r.get("extra") or {})}})
            for r in st.iter_telemetry(run_id) if r["ts"] is not None)
    yield from heapq.merge(small, tele, key=lambda x: (x[0], x[1]))


def replay(path: str | Path, step_s: float = 0.5,
           progress: Callable[[float], None] | None = None) -> tuple[Board, list[dict[str, Any]]]:
    """Read the run at ``path`` into a board and its frames (one every ``step_s`` wall seconds).

    Returns
    -------
    board : Board
        The state at the run's end (its events are the run's).
    frames : list of dict
        Frames with their grids, in time order.
    """
    db = store_path(path)
    try:
        st = TelemetryStore(db, readonly=True)
    except StoreError as e:
        raise UsageError(f"{db}: {e}") from None
    with st:
        run = st.run()
        meta = run.get("meta") or {}
        agents = meta.get("agents") if isinstance(meta.get("agents"), dict) else {}
        fleet = next((c.get("fleet") for c in agents.values() if isinstance(c, dict) and c.get("fleet")), None)
        board = Board(str(fleet or meta.get("fleet") or run["name"]),
                      t0=meta.get("t0", run.get("started")), agents=list(agents),
                      comfort=comfort_band(agents.values()), title=run["name"])
        frames: list[dict[str, Any]] = []
        next_t = None
        end = run.get("ended")
        for ts, _, kind, rec in _records(st, run["id"]):
            if next_t is None:
                next_t = ts
            while ts >= next_t:
                frames.append(board.frame(next_t))
                next_t += step_s
                if progress is not None and end:
                    progress(next_t)
            board.feed(kind, rec)
        if next_t is not None:
            frames.append(board.frame(next_t))
    # the checkers' verdicts of a fleet run folder (written with its report), at the run's end
    vj = db.parent / "verdicts.json"
    if vj.is_file() and frames:
        try:
            board.verdicts(json.loads(vj.read_text()).get("verdicts", []), ts=frames[-1]["ts"])
        except (ValueError, AttributeError, KeyError):
            pass   # an unreadable verdicts file: the replay shows the run without them
    return board, frames
