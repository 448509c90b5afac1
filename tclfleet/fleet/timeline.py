"""What a fleet run's history says happened when: the nemesis' fault windows, the phases, who was a
member of the fleet and who was not expected to report, and values between reports. Shared by the
checkers and their plots."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from .history import Run

if TYPE_CHECKING:
    from .scenario import FleetScenario


def fault_windows(run: Run) -> list[tuple[float, float, str]]:
    """(start, end, fault) of every nemesis fault, in run time; an instant fault starts and ends at
    once, a fault never healed lasts to the run's end."""
    starts: dict[tuple, list[float]] = {}
    out = []
    for e in run.events:
        d = e["detail"]
        if e["kind"] == "fault":
            instant = d["fault"] in ("kill_worker", "churn", "forge") or (
                d["fault"] in ("kill", "host_kill") and "restart_after_s" not in d.get("params", {}))
            if instant:
                out.append((e["t_run"], e["t_run"], d["fault"]))
            else:
                starts.setdefault((d["fault"], d["t_s"]), []).append(e["t_run"])
        elif e["kind"] == "heal":
            s = starts.get((d["fault"], d["t_s"]))
            if s:
                out.append((s.pop(0), e["t_run"], d["fault"]))
    for (name, _), rest in starts.items():
        for s in rest:
            out.append((s, run.duration, name))
    return sorted(out)


def phase_windows(sc: FleetScenario, duration: float) -> list[tuple[float, float, str, float | None]]:
    """(start, end, mode, α) of each phase of ``sc``, cut at ``duration``."""
    out = []
    for i, p in enumerate(sc.phases):
        end = sc.phases[i + 1].t_s if i + 1 < len(sc.phases) else duration
        out.append((p.t_s, min(end, duration), p.mode, p.alpha))
    return out


def membership(run: Run) -> dict[str, list[tuple[float, float]]]:
    """Per agent, the intervals (run time) it was a member of the fleet: from each ``join`` of its
    liveliness token to the next ``leave`` (or the run's end). A history without membership
    events (hand-written ones) makes every agent that reported a member from its first report on;
    so does an agent that reported but whose token the observer never saw (it is judged, never
    silently left out)."""
    ev = run.events_of("join", "leave")
    out: dict[str, list[list[float]]] = {}
    for e in ev:
        a = e["agent"]
        if not a:
            continue
        iv = out.setdefault(a, [])
        if e["kind"] == "join":
            if not iv or iv[-1][1] < math.inf:
                iv.append([e["t_run"], math.inf])
        elif iv and iv[-1][1] == math.inf:
            iv[-1][1] = e["t_run"]
    for a, d in run.tm.items():
        if a not in out and d["t_run"].size:
            out[a] = [[float(d["t_run"][0]), math.inf]]
    return {a: [(lo, hi) for lo, hi in v] for a, v in out.items()}


def expected_down(run: Run) -> dict[str, list[tuple[float, float]]]:
    """Per agent, intervals when it is not expected to report (killed, stopped, its router down:
    the fleet's router, or with emulated hosts its own host's)."""
    down: dict[str, list[list[float]]] = {}
    router_down: dict[int | None, list[list[float]]] = {}     # host (None: the one router) -> intervals
    host_of = (run.hosts or {}).get("agents")

    def router_host(d: dict) -> int | None | bool:
        p = str(d.get("process", ""))
        if not (p == "router" or (p.startswith("router") and p[6:].isdigit())):
            return False
        return d.get("host", 0) if host_of is not None else None
    for e in run.events:
        d = e["detail"]
        h = router_host(d)
        if e["kind"] in ("process_kill", "process_stop"):
            if h is not False:
                router_down.setdefault(h, []).append([e["t_run"], run.duration])
            for a in d.get("agents", []):
                down.setdefault(a, []).append([e["t_run"], run.duration])
        elif e["kind"] in ("process_start", "process_cont"):
            if h is not False and router_down.get(h):
                router_down[h][-1][1] = e["t_run"]
            for a in d.get("agents", []):
                if a in down and down[a][-1][1] >= run.duration:
                    down[a][-1][1] = e["t_run"]
    out = {a: [tuple(x) for x in v] for a, v in down.items()}
    for a in run.tm:
        out.setdefault(a, [])
        mine = router_down.get(None, []) if host_of is None else router_down.get(host_of.get(a, 0), [])
        out[a] = out[a] + [tuple(x) for x in mine]
    return out


def latest_at(arr: np.ndarray, times: np.ndarray, grid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Value of the latest frame at or before each grid time, and its age (s)."""
    idx = np.searchsorted(times, grid, side="right") - 1
    ok = idx >= 0
    val = np.where(ok, arr[np.clip(idx, 0, None)], np.nan)
    age = np.where(ok, grid - times[np.clip(idx, 0, None)], np.inf)
    return val, age


def counter_at(arr: dict, key: str, t: float) -> float:
    """Counter ``key`` of one agent at time ``t``, linear between its reports."""
    return float(np.interp(t, arr["t_run"], arr[f"c:{key}"]))
