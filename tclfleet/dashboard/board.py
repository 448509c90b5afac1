"""The dashboard's model of a fleet: records in, frames out.

A :class:`Board` takes the same records every tclfleet recorder takes (``(kind, record)`` as
:data:`coordinator.store_records.RECORD_KINDS`: telemetry, sample, command, signal, membership, event,
meta) — from the fleet harness's history as it is written, from its own Zenoh intake, or from a
recorded store — and keeps the latest state of every agent. :meth:`Board.frame` turns that state
into one *frame*, a small JSON-able map the page draws:

``t``, ``ts``       run time (s since the run's ``t0``) and wall time (unix s) of the frame
``live``            live agents (liveliness tokens, or the harness's sample of them)
``p_agg``           aggregate power, kW (eq. (2): the latest P of the live agents that are ON)
``base``            the baseline Σ P d of the live agents, kW (the regulation signal's, when one runs)
``target``          the regulation target base + r·cap, kW (``None`` without a regulation signal)
``f_spread``        (max − min) / mean of the live agents' frequency estimates (eq. (10) drives it to 0)
``f_cv``            their standard deviation / mean
``T``               temperature band of the live agents, °C: min, 10th, 50th, 90th percentile, max
``modes``           live agents per mode
``on`` / ``up``     every agent's switch state and liveness, one bit each in the order of
                    :attr:`Board.agents` (LSB first, base64): the LED grid
``cmd``             command totals: valid ones seen, ones the observer rejected (forged, replayed),
                    and what the agents report applying / rejecting (their telemetry counters)

Alongside the frames it keeps an event list (nemesis faults and heals, commands, rejected
commands, checker verdicts) with increasing ids, so that a page can ask for what it has not seen.
Frames carry the grid only when asked (``bits=True``): a page needs the latest grid, not a history
of them.
"""

from __future__ import annotations

import base64
import itertools
import math
import threading
import time
from collections import deque
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

__all__ = ["Board", "pack_bits"]

# event kinds of the history worth showing, and how to say them (the rest stay in the history)
# faults that happen at an instant (no heal follows): the page marks them, it opens no window
INSTANT_FAULTS = ("kill_worker", "churn", "forge")
SHOWN_EVENTS = ("fault", "heal", "command_rejected", "signal_rejected", "forged", "process_kill",
                "process_start", "verdict", "phase", "nemesis_error", "fleet_up")


def pack_bits(bits: np.ndarray) -> str:
    """Boolean array → base64 of its bits, least significant bit first (what the page unpacks)."""
    return base64.b64encode(np.packbits(np.asarray(bits, dtype=bool), bitorder="little").tobytes()).decode()


def _agent_order(name: str) -> tuple[int, str]:
    # a0, a1, …, a10 in numeric order (the grid reads like the fleet's numbering)
    head = name.rstrip("0123456789")
    tail = name[len(head):]
    return (int(tail) if tail else -1, head)


class Board:
    """The latest state of a fleet, fed by records, read as frames (thread-safe).

    Parameters
    ----------
    fleet : str
        Fleet name (shown).
    t0 : float, optional
        Unix time of the run's start (run time 0); a ``meta`` record ``t0`` sets it too. Until
        known, run time counts from the first record.
    agents : iterable of str, optional
        Agents known in advance (the grid's order); others are appended as they appear.
    comfort : (float, float), optional
        The comfort band, °C (drawn with the temperatures).
    keep : int
        Frames kept for a page that opens late (the curves start from them).
    keep_events : int
        Events kept (the newest; older ones are dropped and counted in :attr:`events_dropped`): a run
        that faults for hours cannot grow the board without bound.
    """

    def __init__(self, fleet: str, t0: float | None = None, agents: Iterable[str] = (),
                 comfort: tuple[float, float] | None = None, keep: int = 4000, title: str | None = None,
                 keep_events: int = 10_000) -> None:
        self.fleet = fleet
        self.title = title or fleet
        self.t0 = t0
        self.comfort = comfort
        self.lock = threading.Lock()
        self.index: dict[str, int] = {}
        self.agents: list[str] = []
        n0 = 64
        self._s = np.zeros(n0, bool)
        self._up = np.zeros(n0, bool)
        self._T = np.full(n0, np.nan)
        self._f = np.full(n0, np.nan)
        self._P = np.zeros(n0)
        self._Pr = np.full(n0, np.nan)     # rated power, kW (telemetry Prated): the baseline is Σ P_rated d
        self._d = np.full(n0, np.nan)
        self._mode: list[str | None] = [None] * n0
        self._cnt: list[Mapping[str, int] | None] = [None] * n0
        self._sample: dict[str, Any] | None = None
        self._signal: dict[str, Any] | None = None
        self._valid_cmds = 0
        self._rejected_cmds = 0
        self._last_cmd: dict[str, Any] | None = None
        self._first_ts: float | None = None
        self._last_ts: float | None = None
        self.events: deque[dict[str, Any]] = deque(maxlen=keep_events)
        self._next_event = 0            # id of the next event (ids keep counting when old events are dropped)
        self.events_dropped = 0
        self.frames: deque[dict[str, Any]] = deque(maxlen=keep)
        self.fed = 0
        for a in sorted(agents, key=_agent_order):
            self._slot(a)

    # ------------------------------------------------------------------ input
    def _slot(self, agent: str) -> int:
        i = self.index.get(agent)
        if i is not None:
            return i
        i = len(self.agents)
        self.index[agent] = i
        self.agents.append(agent)
        if i >= self._s.size:   # grow by doubling (10,000 agents: a handful of copies in all)
            m = 2 * self._s.size
            self._s = np.resize(self._s, m)
            self._s[i:] = False
            self._up = np.resize(self._up, m)
            self._up[i:] = False
            for name in ("_T", "_f", "_d", "_Pr"):
                a = np.full(m, np.nan)
                a[:i] = getattr(self, name)[:i]
                setattr(self, name, a)
            P = np.zeros(m)
            P[:i] = self._P[:i]
            self._P = P
            self._mode += [None] * (m - len(self._mode))
            self._cnt += [None] * (m - len(self._cnt))
        return i

    def run_time(self, ts: float) -> float:
        t0 = self.t0 if self.t0 is not None else (self._first_ts if self._first_ts is not None else ts)
        return ts - t0

    def feed(self, kind: str, rec: Mapping[str, Any]) -> None:
        """Take one record (``kind`` as :data:`coordinator.store_records.RECORD_KINDS`); unknown ones are ignored."""
        with self.lock:
            self.fed += 1
            ts = rec.get("ts")
            if isinstance(ts, (int, float)) and math.isfinite(ts):
                if self._first_ts is None:
                    self._first_ts = float(ts)
                self._last_ts = float(ts) if self._last_ts is None else max(self._last_ts, float(ts))
            if kind == "telemetry":
                self._telemetry(rec)
            elif kind == "sample":
                self._sample = dict(rec)
            elif kind == "membership":
                i = self._slot(rec["agent"])
                ev = rec.get("event")
                if ev in ("join", "leave"):
                    self._up[i] = ev == "join"
            elif kind == "signal":
                self._signal = dict(rec)
            elif kind == "command":
                self._valid_cmds += 1
                self._last_cmd = {"alpha": rec.get("alpha"), "mode": rec.get("mode"), "n": rec.get("n")}
                # one event per change of what is commanded (re-signed copies are counted, not listed)
                prev = next((e for e in reversed(self.events) if e["kind"] == "command"), None)
                if prev is None or prev["mode"] != rec.get("mode") or prev["alpha"] != rec.get("alpha"):
                    self._event("command", rec.get("ts"), mode=rec.get("mode"), alpha=rec.get("alpha"),
                                n=rec.get("n"))
            elif kind == "event":
                k = rec.get("kind")
                if k in ("command_rejected", "signal_rejected"):
                    self._rejected_cmds += 1
                if k in SHOWN_EVENTS:
                    detail = dict(rec.get("detail") or {})
                    if k == "fault":
                        params = detail.get("params") or {}
                        detail["instant"] = detail.get("fault") in INSTANT_FAULTS or (
                            detail.get("fault") in ("kill", "host_kill") and not params.get("restart_after_s"))
                    self._event(k, rec.get("ts"), agent=rec.get("agent"), **detail)
            elif kind == "meta":
                if rec.get("key") == "t0" and isinstance(rec.get("value"), (int, float)):
                    # the run starts when the fleet is up: frames taken while it came up get negative times
                    self.t0 = float(rec["value"])
                    for fr in self.frames:
                        fr["t"] = round(fr["ts"] - self.t0, 3)
                elif rec.get("key") == "agents" and isinstance(rec.get("value"), Mapping):
                    for a in sorted(rec["value"], key=_agent_order):
                        self._slot(a)
                    if self.comfort is None:
                        self.comfort = comfort_band(rec["value"].values())

    def _telemetry(self, rec: Mapping[str, Any]) -> None:
        fr = rec.get("frame", rec)
        agent = fr.get("src") or rec.get("agent")
        if not isinstance(agent, str) or not isinstance(fr, Mapping):
            return
        i = self._slot(agent)
        self._s[i] = fr.get("s") == 1
        self._T[i] = float(fr.get("T", math.nan))
        self._f[i] = float(fr.get("f", math.nan))
        self._P[i] = float(fr.get("P", 0.0))
        d, pr = fr.get("dnat"), fr.get("Prated")
        if isinstance(d, (int, float)):
            self._d[i] = float(d)
        if isinstance(pr, (int, float)):
            self._Pr[i] = float(pr)
        self._mode[i] = fr.get("mode")
        self._cnt[i] = fr.get("cnt")

    def _event(self, kind: str, ts: Any, **detail: Any) -> None:
        ts = float(ts) if isinstance(ts, (int, float)) else (self._last_ts or time.time())
        ev = {"id": self._next_event, "kind": kind, "ts": ts, **{k: _plain(v) for k, v in detail.items()}}
        ev["t"] = None   # run time, filled when read (t0 may arrive after the event)
        self._next_event += 1
        if len(self.events) == self.events.maxlen:
            self.events_dropped += 1
        self.events.append(ev)

    def verdicts(self, verdicts: Iterable[Any], ts: float | None = None) -> None:
        """Checker verdicts (objects or maps with ``name``, ``passed``, ``summary``) as events at ``ts``
        (default now)."""
        with self.lock:
            for v in verdicts:
                get = v.get if isinstance(v, Mapping) else lambda k, v=v: getattr(v, k)
                self._event("verdict", time.time() if ts is None else ts, name=str(get("name")),
                            passed=bool(get("passed")), summary=str(get("summary")))

    # ------------------------------------------------------------------ output
    def frame(self, ts: float | None = None, bits: bool = True) -> dict[str, Any]:
        """The fleet now (or as of the last record, for a replay: ``ts`` given) as one frame."""
        with self.lock:
            n = len(self.agents)
            ts = float(ts if ts is not None else time.time())
            up = self._up[:n].copy()
            s = self._s[:n] & up
            T = self._T[:n][up]
            f = self._f[:n][up]
            f = f[np.isfinite(f) & (f > 0)]
            T = T[np.isfinite(T)]
            computed_p = float(self._P[:n][s].sum())
            smp = self._sample
            live = int(up.sum())
            if smp is not None and ts - float(smp.get("ts", 0.0)) < 5.0:
                # the harness's own sample of P_agg and the live count (what the history holds)
                p_agg, live = float(smp["p_agg"]), int(smp.get("n_live", live))
            else:
                p_agg = computed_p
            sig = self._signal
            if sig is not None and ts - float(sig.get("ts", 0.0)) < 30.0:
                base = float(sig["base"])
                target = base + float(sig["r"]) * float(sig["cap"])
            else:
                d = self._d[:n][up]
                P = self._Pr[:n][up]
                ok = np.isfinite(d) & np.isfinite(P)
                base = float((P[ok] * d[ok]).sum()) if ok.any() else None
                target = None
            modes: dict[str, int] = {}
            for i in np.flatnonzero(up):
                m = self._mode[i] or "?"
                modes[m] = modes.get(m, 0) + 1
            applied = rejected_by_agents = 0
            for i in range(n):
                c = self._cnt[i]
                if c:
                    applied += int(c.get("cmd_applied", 0))
                    rejected_by_agents += sum(int(v) for k, v in c.items() if k.startswith("cmd_rejected_"))
            fr = {"t": round(self.run_time(ts), 3), "ts": ts, "live": live, "n_agents": n,
                  "p_agg": round(p_agg, 3), "base": None if base is None else round(base, 3),
                  "target": None if target is None else round(target, 3),
                  "f_spread": float((f.max() - f.min()) / f.mean()) if f.size > 1 else None,
                  "f_cv": float(f.std() / f.mean()) if f.size > 1 else None,
                  "f_mean": float(f.mean()) if f.size else None,
                  "T": [round(float(x), 3) for x in np.percentile(T, [0, 10, 50, 90, 100])] if T.size else None,
                  "modes": modes,
                  "cmd": {"valid": self._valid_cmds, "rejected": self._rejected_cmds, "applied": applied,
                          "rejected_by_agents": rejected_by_agents,
                          "mode": None if self._last_cmd is None else self._last_cmd["mode"],
                          "alpha": None if self._last_cmd is None else self._last_cmd["alpha"]}}
            if bits:
                fr["on"] = pack_bits(s)
                fr["up"] = pack_bits(up)
            return fr

    def events_since(self, after: int = -1) -> list[dict[str, Any]]:
        """Events with ``id > after``, their run time filled in."""
        with self.lock:
            first = self.events[0]["id"] if self.events else 0
            skip = max(0, after + 1 - first)
            return [dict(ev, t=round(self.run_time(ev["ts"]), 3))
                    for ev in itertools.islice(self.events, skip, None)]

    def meta(self) -> dict[str, Any]:
        """What a page needs once: the fleet, its agents (the grid's order), the comfort band, t0."""
        with self.lock:
            return {"fleet": self.fleet, "title": self.title, "agents": list(self.agents), "t0": self.t0,
                    "comfort": None if self.comfort is None else list(self.comfort)}

    def tick(self) -> dict[str, Any]:
        """Take a frame now and keep it (without its grid: only the latest grid is ever drawn)."""
        fr = self.frame()
        with self.lock:
            self.frames.append({k: v for k, v in fr.items() if k not in ("on", "up")})
        return fr


def comfort_band(agent_cfgs: Iterable[Mapping[str, Any]]) -> tuple[float, float] | None:
    """The widest band ``Ts ± δ/2`` over the agents' configs, °C (``None`` without Ts and δ)."""
    lo, hi = math.inf, -math.inf
    for c in agent_cfgs:
        if isinstance(c, Mapping) and isinstance(c.get("Ts"), (int, float)) and isinstance(c.get("delta"), (int, float)):
            lo = min(lo, c["Ts"] - c["delta"] / 2)
            hi = max(hi, c["Ts"] + c["delta"] / 2)
    return (lo, hi) if lo <= hi else None


def _plain(v: Any) -> Any:
    """JSON-safe copy of an event detail (numbers that are not finite become None)."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, (str, int, bool)) or v is None:
        return v
    if isinstance(v, Mapping):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v[:50]]   # an event lists at most 50 agents (a worker's kill lists them all)
    return str(v)
