"""Checkers: each reads the recorded history of a fleet run and returns a verdict and a plot.

* ``consensus``      every live agent's frequency within ε (relative) of the mean natural
                     frequency of the live set, within ``converge_within_s`` of every heal
                     (fault end, join, leave), and at the end of the run. The live set is the
                     membership (liveliness joins and leaves), not whoever reported lately; each
                     member is judged by its latest report, which must be at most
                     ``liveness_gap_s`` old (a time with a staler member is not converged; the
                     oldest report and how often the bound was exceeded are reported). The error
                     is the worst member's.
* ``desync``         in each desynchronised phase (after ``settle_s``, and ``settle_s/2`` clear of
                     every disturbance and membership change) the ripple of P_agg
                     (half peak-to-peak / mean) within ``desync_margin_pct`` of the floor the
                     law predicts for the live fleet (eq. (11) steady state, same d, P, slots, α).
* ``comfort``        degree-minutes outside the deadband per agent-hour of fleet time, within
                     ``comfort_dm_per_h_max`` for the fleet mean **and for every agent** (the
                     worst one is named).
* ``command_safety`` no agent ever ran an (α, mode) pair that no valid signed command carried
                     (besides its initial mode at α = 0 and the thermostat fallback when a command
                     expires); the run sent forged **and** replayed commands, and every agent live
                     across each such burst counted a rejection of every one of them (forged:
                     ``bad_signature``/``unknown_key``; replayed: ``replayed``, or ``expired``).
* ``liveness``       every agent that should be alive (not killed/stopped, router up) reported
                     at least every ``liveness_gap_s``.
* ``accounting``     per agent: gossip frames received + injected duplicates = dropped invalid +
                     dropped by the nemesis + accepted (+ still in the delay heap, never < 0); and
                     fleet-wide, in every window free of membership and process events (kills,
                     stops, restarts, joins, leaves, neighbour-list changes), the frames sent
                     (Δ ``tx_gossip`` of each agent × the live agents listening to it) equal the
                     frames the receivers counted (Δ ``rx_gossip``) within the interpolation slack:
                     the nemesis' link faults, partitions and duplicates act after a frame is
                     received and are counted there, so nothing else may go missing.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from coordinator.store import TelemetryStore

# the faults that need emulated hosts and those that perturb the frequency consensus: one table
from tclbase.schema.scenarios import CONSENSUS_FAULTS, NET_FAULTS

from .scenario import FleetScenario


@dataclass
class Verdict:
    name: str
    passed: bool
    summary: str
    details: dict[str, Any] = field(default_factory=dict)
    plot: str | None = None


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


def load(db: Path, sc: FleetScenario) -> Run:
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
            d["fl"].append(r["extra"].get("fl", r["f"]))   # the law's frequency (older agents: f)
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


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def fault_windows(run: Run) -> list[tuple[float, float, str]]:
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


def _shade(ax, run: Run) -> None:
    for a, b, name in fault_windows(run):
        if b > a:
            ax.axvspan(a, b, color="tab:red", alpha=0.12)
        else:
            ax.axvline(a, color="tab:red", lw=0.8, ls=":")
        ax.text(a, ax.get_ylim()[1], name, fontsize=6, rotation=90, va="top", color="tab:red")


def _latest_at(arr: np.ndarray, times: np.ndarray, grid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Value of the latest frame at or before each grid time, and its age (s)."""
    idx = np.searchsorted(times, grid, side="right") - 1
    ok = idx >= 0
    val = np.where(ok, arr[np.clip(idx, 0, None)], np.nan)
    age = np.where(ok, grid - times[np.clip(idx, 0, None)], np.inf)
    return val, age


def components(run: Run, groups: list[list[int]]) -> list[list[str]]:
    """The connected components of the gossip graph once the emulated hosts are cut into
    ``groups``: an edge survives only between two agents whose hosts are in the same group (hosts
    in no group form one more group together). Each component agrees on its own live mean."""
    host_of = (run.hosts or {}).get("agents", {})
    count = (run.hosts or {}).get("count", 1)
    side = {h: g for g, hs in enumerate(groups) for h in hs}
    side.update({h: len(groups) for h in range(count) if h not in side})
    grp = {a: side.get(host_of.get(a, 0), len(groups)) for a in run.agents}
    seen: set[str] = set()
    out = []
    for a in sorted(run.agents):
        if a in seen:
            continue
        comp, todo = [], [a]
        seen.add(a)
        while todo:
            x = todo.pop()
            comp.append(x)
            for y in run.agents[x].get("neighbours", []):
                if y in run.agents and y not in seen and grp[y] == grp[x]:
                    seen.add(y)
                    todo.append(y)
        out.append(sorted(comp))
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


def consensus_state(run: Run, grid: np.ndarray, stale_s: float,
                    parts: list[list[str]] | None = None) -> dict[str, np.ndarray]:
    """The consensus at each grid time, judged on the **live set from membership** (not on who
    happened to report lately): the truth is the mean natural frequency of every live member (of
    each part, with ``parts``), and each live member's error is taken from its latest report —
    which must be at most ``stale_s`` old. ``err``: the max relative error over the live members,
    ``inf`` where a live member had no report that recent (the judge cannot vouch for it), or where
    nobody is live; ``n_live``, ``n_stale`` (live members without a recent report), ``oldest``
    (age of the oldest latest report of a live member, s)."""
    mem = membership(run)
    names = [a for a in sorted(run.tm) if a in mem]
    n = len(names)
    F = np.full((n, grid.size), np.nan)
    FN = np.full((n, grid.size), np.nan)
    AGE = np.full((n, grid.size), np.inf)
    LIVE = np.zeros((n, grid.size), dtype=bool)
    for i, a in enumerate(names):
        d = run.tm[a]
        f, age = _latest_at(d["f"], d["t_run"], grid)
        fn, _ = _latest_at(d["fnat"], d["t_run"], grid)
        # a member's natural frequency is known from any of its reports (before its first one too)
        fn = np.where(np.isnan(fn), float(d["fnat"][0]) if d["fnat"].size else np.nan, fn)
        F[i], FN[i], AGE[i] = f, fn, age
        for lo, hi in mem[a]:
            LIVE[i] |= (grid >= lo) & (grid < hi)
    with np.errstate(invalid="ignore", divide="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)   # nobody live (router down): NaN, not a warning
        FNL = np.where(LIVE, FN, np.nan)
        truth = np.full_like(FN, np.nan)
        if parts is None:
            truth[:] = np.nanmean(FNL, axis=0) if n else np.nan
        else:
            row = {a: i for i, a in enumerate(names)}
            for comp in parts:
                idx = [row[a] for a in comp if a in row]
                if idx:
                    truth[idx] = np.nanmean(FNL[idx], axis=0)
        fresh = LIVE & (AGE <= stale_s)
        stale = LIVE & ~fresh
        e = np.where(fresh, np.abs(F - truth) / truth, np.nan)
        err = np.nanmax(np.where(np.isnan(e) & fresh, np.inf, e), axis=0) if n else np.full(grid.size, np.inf)
    n_live, n_stale = LIVE.sum(axis=0), stale.sum(axis=0)
    err = np.where((n_live == 0) | (n_stale > 0) | np.isnan(err), np.inf, err)
    # the oldest latest report of a live member that has reported (one yet to report is stale too)
    seen = LIVE & np.isfinite(AGE)
    oldest = np.where(seen.any(axis=0), np.max(np.where(seen, AGE, 0.0), axis=0, initial=0.0), np.nan) if n else \
        np.full(grid.size, np.nan)
    return {"err": err, "n_live": n_live, "n_stale": n_stale, "oldest": oldest,
            "n_unreported": (LIVE & ~np.isfinite(AGE)).sum(axis=0)}


def consensus_error(run: Run, grid: np.ndarray, window: float, parts: list[list[str]] | None = None) -> np.ndarray:
    """Max relative error of the live members' consensus frequency at each grid time, against the
    live mean of the whole fleet, or (``parts``) of each agent's own part of it; ``window``: the
    staleness bound on each member's latest report (:func:`consensus_state`)."""
    return consensus_state(run, grid, window, parts)["err"]


def check_consensus(run: Run, sc: FleetScenario, out: Path) -> Verdict:
    eps, within = sc.checks["consensus_eps"], sc.checks["converge_within_s"]
    # each live member is judged by its latest report, at most liveness_gap_s old (what the liveness
    # checker promises of every agent that should be alive); an older one makes the time unjudgeable
    stale_s = sc.checks["liveness_gap_s"]
    grid = np.arange(0.0, run.duration, 0.25)
    state = consensus_state(run, grid, stale_s)
    err = state["err"]
    heals = [0.0] + [e["t_run"] for e in run.events_of("heal", "join", "leave") if 0 <= e["t_run"] < run.duration
                     and (e["kind"] != "heal" or e["detail"]["fault"] in CONSENSUS_FAULTS)]
    heals = sorted(set(round(h, 3) for h in heals))
    disturb = sorted(heals + [w[0] for w in fault_windows(run) if w[2] in CONSENSUS_FAULTS])
    results, failed = [], []
    for h in heals:
        nxt = [x for x in disturb if x > h + 1e-6]
        horizon = min(nxt[0] if nxt else run.duration, run.duration)
        if horizon - h < within:   # disturbed again before it had the time it is allowed
            continue
        sel = (grid >= h) & (grid <= h + within)
        okt = grid[sel][err[sel] <= eps]
        t_conv = float(okt[0] - h) if okt.size else None
        results.append({"heal_t": h, "converged_after_s": t_conv})
        if t_conv is None:
            failed.append(h)
    # emulated hosts cut apart: once leases expire and membership restarts consensus, each side's
    # agents agree on their own side's live mean (judged per connected component, within the cut)
    sides, side_failed, side_curves = [], [], []
    cuts = {(e["detail"]["t_s"]): e for e in run.events_of("fault") if e["detail"]["fault"] == "net_partition"}
    for lo, hi, name in fault_windows(run):
        if name != "net_partition":
            continue
        ev = min(cuts.values(), key=lambda e: abs(e["t_run"] - lo), default=None)
        groups = (ev or {}).get("detail", {}).get("groups") or []
        parts = components(run, groups)
        sel = (grid >= lo) & (grid < hi)
        perr = consensus_error(run, grid[sel], stale_s, parts)
        okt = grid[sel][perr <= eps]
        t_side = float(okt[0] - lo) if okt.size else None
        side_curves.append((grid[sel], perr))
        sides.append({"from": lo, "to": hi, "groups": groups, "components": len(parts),
                      "sides_converged_after_s": t_side, "final_side_error": float(perr[-1]) if perr.size else None})
        if t_side is None or not perr.size or perr[-1] > eps:
            side_failed.append(lo)
    final = float(err[-1]) if err.size else math.inf
    passed = not failed and not side_failed and final <= eps
    stale_times = int(np.sum(state["n_stale"] > 0))
    oldest = float(np.nanmax(state["oldest"])) if np.any(np.isfinite(state["oldest"])) else math.nan
    staleness = {"bound_s": stale_s, "oldest_report_s": oldest, "grid_times_with_stale_member": stale_times,
                 "grid_times": int(grid.size), "final_live": int(state["n_live"][-1]) if grid.size else 0,
                 "final_stale": int(state["n_stale"][-1]) if grid.size else 0}
    plt = _plt()
    fig, ax = plt.subplots(figsize=(9, 3.6), dpi=110)
    ax.semilogy(grid, np.maximum(err, 1e-16), lw=0.8, label="against the whole live mean")
    for i, (g, pe) in enumerate(side_curves):   # hosts cut apart: each agent against its own side's mean
        ax.semilogy(g, np.maximum(pe, 1e-16), lw=1.0, color="tab:green",
                    label="against its own side's mean (hosts cut apart)" if i == 0 else None)
    ax.axhline(eps, color="k", ls="--", lw=0.8, label=f"ε = {eps:g}")
    ax.set_xlabel("time since fleet up [s]")
    ax.set_ylabel("max |f_i − mean f_nat| / mean")
    ax.set_title("consensus on the live set")
    _shade(ax, run)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "check_consensus.png")
    plt.close(fig)
    times = [r["converged_after_s"] for r in results if r["converged_after_s"] is not None]
    summary = f"final error {final:.2e} (ε {eps:g}); "
    if results:
        summary += f"{len(results) - len(failed)}/{len(results)} heals re-converged within {within:g} s"
        summary += f", slowest {max(times):.1f} s" if times else ""
    else:
        summary += f"no heal was left {within:g} s undisturbed to judge"
    if sides:
        summary += (f"; {len(sides) - len(side_failed)}/{len(sides)} host cuts: every side agreed on its own "
                    "live mean within the cut")
    summary += (f"; judged on {staleness['final_live']} live members at the end, oldest report of a live member "
                f"{oldest:.1f} s (bound {stale_s:g} s, exceeded at {stale_times} of {grid.size} times)")
    return Verdict("consensus", passed, summary, {"heals": results, "final_error": final, "host_cuts": sides,
                                                  "staleness": staleness}, "check_consensus.png")


def _phase_windows(sc: FleetScenario, duration: float) -> list[tuple[float, float, str, float | None]]:
    out = []
    for i, p in enumerate(sc.phases):
        end = sc.phases[i + 1].t_s if i + 1 < len(sc.phases) else duration
        out.append((p.t_s, min(end, duration), p.mode, p.alpha))
    return out


def predicted_floor(run: Run, t: float, alpha: float | None, window: float) -> tuple[float, float, float]:
    """(floor fluctuation %, predicted mean kW, α used) for the live agents at time ``t``."""
    from tclfleet.metrics import fluctuation_pct, steady_state_aggregate

    d, P, k, al = [], [], [], []
    for a, arr in run.tm.items():
        i = np.searchsorted(arr["t_run"], t, side="right") - 1
        if i < 0 or t - arr["t_run"][i] > window or a not in run.agents:
            continue
        d.append(run.agents[a]["d"])
        P.append(run.agents[a]["P"])
        k.append(arr["slot"][i])
        al.append(arr["alpha"][i])
    if not d:
        return math.nan, math.nan, math.nan
    a_used = float(np.median(al)) if alpha is None else alpha
    theta = np.linspace(0, 2 * np.pi, 2048, endpoint=False)
    pa = steady_state_aggregate(theta, np.array(d), np.array(P), np.array(k), a_used)
    return fluctuation_pct(pa), float(np.dot(P, d)), a_used


def check_desync(run: Run, sc: FleetScenario, out: Path) -> Verdict:
    settle, margin = sc.checks["settle_s"], sc.checks["desync_margin_pct"]
    window = max(3.0 / sc.telemetry_hz, 1.0)
    s = run.samples
    # the ripple is judged only where the fleet had time to re-settle after a disturbance
    quiet = np.ones(len(s), dtype=bool)
    for lo, hi, name in fault_windows(run):
        if name in CONSENSUS_FAULTS - {"links"}:  # lossy links do not unsettle a locked fleet
            quiet &= ~((s[:, 0] >= lo) & (s[:, 0] < hi + settle / 2))
    for e in run.events_of("join", "leave"):
        quiet &= ~((s[:, 0] >= e["t_run"]) & (s[:, 0] < e["t_run"] + settle / 2))
    rows, failed = [], []
    for a, b, mode, alpha in _phase_windows(sc, run.duration):
        sel = (s[:, 0] >= a + settle) & (s[:, 0] < b) & (s[:, 3] >= 0.95 * s[:, 2]) & quiet
        if mode != "desync" or sel.sum() < 10:
            # other phases are shown, not judged: their whole span, past the first few seconds
            sel = (s[:, 0] >= a + min(settle / 4, 0.25 * (b - a))) & (s[:, 0] < b) & (s[:, 3] >= 0.95 * s[:, 2])
            if mode != "desync" and sel.sum() >= 10:
                p = s[sel, 1]
                rows.append({"phase": mode, "from": a, "to": b, "fluct_pct": float(0.5 * np.ptp(p) / p.mean() * 100)})
            continue
        p = s[sel, 1]
        fl = float(0.5 * np.ptp(p) / p.mean() * 100)
        floor, mean_pred, a_used = predicted_floor(run, (a + b) / 2, alpha, window)
        # P_agg is summed from asynchronous telemetry snapshots: a TCL that switches between two
        # agents' frames shifts the sampled sum by one TCL either way, so small fleets get at least
        # two TCLs' worth of allowance (a synchronised fleet is still ~100 % off)
        p_max = max((c["P"] for c in run.agents.values()), default=0.0)
        allowed = floor + max(margin, 2 * 100 * p_max / p.mean())
        ok = fl <= allowed
        rows.append({"phase": mode, "from": a, "to": b, "fluct_pct": fl, "floor_pct": floor, "alpha": a_used,
                     "allowed_pct": allowed, "mean_kW": float(p.mean()), "predicted_mean_kW": mean_pred,
                     "passed": ok})
        if not ok:
            failed.append(a)
    judged = [r for r in rows if "floor_pct" in r]
    passed = bool(judged) and not failed
    plt = _plt()
    fig, ax = plt.subplots(figsize=(9, 3.6), dpi=110)
    if s.size:
        ax.plot(s[:, 0], s[:, 1], lw=0.7)
    for a, _b, mode, _ in _phase_windows(sc, run.duration):
        ax.axvline(a, color="k", lw=0.6, ls=":")
        ax.text(a, ax.get_ylim()[0], f" {mode}", fontsize=8, va="bottom")
    ax.set_xlabel("time since fleet up [s]")
    ax.set_ylabel("P_agg from telemetry [kW]")
    ax.set_title("aggregate power: " + ", ".join(f"{r['phase']} ±{r['fluct_pct']:.1f} %" +
                                                 (f" (floor {r['floor_pct']:.1f} %)" if "floor_pct" in r else "")
                                                 for r in rows))
    _shade(ax, run)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "check_desync.png")
    plt.close(fig)
    summary = "; ".join(f"{r['phase']} ±{r['fluct_pct']:.1f} %" + (f" (floor {r['floor_pct']:.1f} %, allowed "
                                                                    f"{r['allowed_pct']:.1f} %)" if "floor_pct" in r
                                                                    else "") for r in rows)
    return Verdict("desync", passed, summary or "no desynchronised phase long enough to judge", {"phases": rows},
                   "check_desync.png")


def check_comfort(run: Run, sc: FleetScenario, out: Path) -> Verdict:
    """Degree-minutes outside the deadband per agent-hour, against ``comfort_dm_per_h_max`` for the
    fleet mean **and for the worst agent**: one TCL far out of its band fails the run however many
    others sit inside theirs."""
    dm_h: dict[str, float] = {}
    worst = 0.0
    for a, arr in run.tm.items():
        cfg = run.agents.get(a)
        if cfg is None or arr["t_fleet"].size < 2:
            continue
        lo, hi = cfg["Ts"] - cfg["delta"] / 2, cfg["Ts"] + cfg["delta"] / 2
        T = arr["T"]
        exc = np.maximum(T - hi, 0) + np.maximum(lo - T, 0)
        dtf = np.clip(np.diff(arr["t_fleet"]), 0, None)
        hours = dtf.sum() / 3600
        if hours <= 0:
            continue
        dm_h[a] = float(np.sum(exc[:-1] * dtf) / 60 / hours)
        worst = max(worst, float(exc.max()))
    limit = sc.checks["comfort_dm_per_h_max"]
    vals = list(dm_h.values())
    mean = float(np.mean(vals)) if vals else math.nan
    worst_agent = max(dm_h, key=dm_h.__getitem__) if dm_h else None
    worst_dm = dm_h[worst_agent] if worst_agent else math.nan
    over = sorted(a for a, v in dm_h.items() if v > limit)
    passed = bool(dm_h) and mean <= limit and not over
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 3.4), dpi=110)
    ax.hist(vals, bins=30)
    ax.axvline(limit, color="k", ls="--", lw=0.8, label="limit (mean and every agent)")
    ax.set_xlabel("degree-minutes outside deadband per agent-hour")
    ax.set_ylabel("agents")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "check_comfort.png")
    plt.close(fig)
    return Verdict("comfort", passed, f"mean {mean:.2f} °C·min per agent-hour, worst agent {worst_agent} "
                   f"{worst_dm:.2f} (limit {limit:g} for both; {len(over)} agents over it), worst excursion "
                   f"{worst:.2f} °C", {"mean_dm_per_h": mean, "worst_C": worst, "worst_agent": worst_agent,
                                       "worst_dm_per_h": worst_dm, "agents_over_limit": over[:20],
                                       "n_over_limit": len(over)}, "check_comfort.png")


def _at(arr: dict, key: str, t: float) -> float:
    """Counter ``key`` of one agent at time ``t``, linear between its reports."""
    return float(np.interp(t, arr["t_run"], arr[f"c:{key}"]))


FORGED_REASONS = ("cmd_rejected_bad_signature", "cmd_rejected_unknown_key")
REPLAY_REASONS = ("cmd_rejected_replayed", "cmd_rejected_expired")


def check_command_safety(run: Run, sc: FleetScenario, out: Path, valid_alphas: list[float] | None = None) -> Verdict:
    cmds = run.events_of("command")
    alphas = {float(e["detail"]["alpha"]) for e in cmds}
    if valid_alphas is not None:
        alphas &= set(map(float, valid_alphas))
    pairs = {(float(e["detail"]["alpha"]), e["detail"]["mode"]) for e in cmds if float(e["detail"]["alpha"]) in alphas}
    fallback = {(a, "thermostat") for a in alphas | {0.0}}   # an expired command leaves its α in place
    bad = []
    for a, arr in run.tm.items():
        allowed = pairs | fallback | {(0.0, run.agents.get(a, {}).get("initial_mode", "free"))}
        for al, mode, t in zip(arr["alpha"], arr["mode"], arr["t_run"]):
            if (float(al), mode) not in allowed:
                bad.append({"agent": a, "t": float(t), "alpha": float(al), "mode": str(mode)})
                break
    # every forged and every replayed command: rejected by every agent live across the burst
    forges = run.events_of("forged")
    n_forged = sum(e["detail"].get("forged", 0) for e in forges)
    n_replayed = sum(e["detail"].get("replayed", 0) for e in forges)
    settle = 2.0 / sc.telemetry_hz + 1.0   # the rejections show in the next telemetry frames
    downs = expected_down(run)
    missed, judged = [], 0
    for e in forges:
        tf, nf, nr = e["t_run"], e["detail"].get("forged", 0), e["detail"].get("replayed", 0)
        for a, arr in run.tm.items():
            t = arr["t_run"]
            i0 = np.searchsorted(t, tf, side="right") - 1            # last report before the burst
            i1 = np.searchsorted(t, tf + settle, side="left")        # first report after it settled
            if i0 < 0 or i1 >= t.size or tf - t[i0] > sc.checks["liveness_gap_s"]:
                continue                                             # not live across the burst
            if any(lo <= t[i1] and t[i0] <= hi for lo, hi in downs.get(a, [])):
                continue                                             # killed, stopped or router down
            if arr["c:cmd_rx"][i1] < arr["c:cmd_rx"][i0]:
                continue                                             # restarted: counters reset
            judged += 1
            got_f = sum(arr[f"c:{k}"][i1] - arr[f"c:{k}"][i0] for k in FORGED_REASONS)
            got_r = sum(arr[f"c:{k}"][i1] - arr[f"c:{k}"][i0] for k in REPLAY_REASONS)
            if got_f < nf or got_r < nr:
                missed.append({"agent": a, "t": tf, "forged": nf, "rejected_forged": int(got_f), "replayed": nr,
                               "rejected_replayed": int(got_r)})
    rejected = {k: sum(c.get(k, 0) for c in run.counters.values()) for k in
                ("cmd_rejected_bad_signature", "cmd_rejected_replayed", "cmd_rejected_expired",
                 "cmd_rejected_unsigned", "cmd_rejected_malformed", "cmd_rejected_unknown_key")}
    applied = sum(c.get("cmd_applied", 0) for c in run.counters.values())
    sent_both = n_forged > 0 and n_replayed > 0
    passed = not bad and sent_both and judged > 0 and not missed
    summary = (f"{len(bad)} agents ran an unauthorised (α, mode); {n_forged} forged and {n_replayed} replayed "
               f"commands sent, {len(missed)} of {judged} agent×burst judgements missed a rejection; rejections "
               f"{ {k.removeprefix('cmd_rejected_'): v for k, v in rejected.items() if v} }, {applied} applied")
    if not sent_both:
        summary += " — the run sent no forged and replayed commands to judge (nemesis fault 'forge')"
    return Verdict("command_safety", passed, summary, {"violations": bad[:20], "rejected": rejected,
                                                      "forged_sent": n_forged + n_replayed, "forged": n_forged,
                                                      "replayed": n_replayed, "judged": judged,
                                                      "missed": missed[:20], "applied": applied})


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


def check_liveness(run: Run, sc: FleetScenario, out: Path) -> Verdict:
    gap_max = sc.checks["liveness_gap_s"]
    grace = 6.0   # reconnect after a router restart / restart of a process
    downs = expected_down(run)
    worst, failures = 0.0, []
    for a, arr in run.tm.items():
        t = np.concatenate([[0.0], arr["t_run"][arr["t_run"] >= 0], [run.duration]])
        iv = downs.get(a, [])
        start_t = arr["t_run"][0] if arr["t_run"].size else run.duration
        for x, y in zip(t[:-1], t[1:]):
            if y - x <= gap_max:
                continue
            mid_excused = any(lo - gap_max <= x and y <= hi + grace + gap_max or (lo <= y and x <= hi + grace)
                              for lo, hi in iv)
            if x < start_t or mid_excused:
                continue
            worst = max(worst, y - x)
            failures.append({"agent": a, "from": float(x), "to": float(y)})
    passed = not failures
    return Verdict("liveness", passed, f"{len(failures)} unexpected silences > {gap_max:g} s"
                   + (f", longest {worst:.1f} s" if failures else ""), {"failures": failures[:20]})


# events that change who sends to whom, or interrupt the transport: reconciliation windows end there
BREAKS = ("process_kill", "process_stop", "process_cont", "process_start", "join", "leave", "neighbours")


def _neighbour_lists(run: Run, t: float) -> dict[str, set[str]]:
    """Each agent's neighbour list at ``t``: its configuration, then the harness's run-time changes."""
    nb = {a: set(c.get("neighbours", [])) for a, c in run.agents.items()}
    for e in run.events_of("neighbours"):
        if e["t_run"] <= t and e["agent"]:
            nb[e["agent"]] = set(e["detail"]["nbrs"])
    return nb


def reconcile_windows(run: Run, sc: FleetScenario) -> list[dict]:
    """Frames sent against frames received, per window free of :data:`BREAKS` (see the module doc)."""
    period = 1.0 / sc.telemetry_hz
    lead, lag = max(6.0, 2 * period), 0.5      # reconnection after a restart; frames in flight
    # packets really lost in the network (emulated hosts) are lost before any counter sees them:
    # only windows clear of packet-level faults reconcile fleet-wide
    net = [(lo, hi) for lo, hi, name in fault_windows(run) if name in NET_FAULTS]
    cuts = sorted({0.0, run.duration, *(e["t_run"] for e in run.events if e["kind"] in BREAKS),
                   *(t for w in net for t in w)})
    proc_of: dict[str, str] = {}
    for e in run.events_of("process_start"):
        for a in e["detail"].get("agents", []):
            proc_of[a] = e["detail"]["process"]
    rows = []
    for x, y in zip(cuts[:-1], cuts[1:]):
        # both ends need reports around them: no window end within a report period of the run's end
        A, B = max(x, 0.0) + lead, min(y - lag, run.duration - 1.5 * period)
        if B - A < max(4 * period, 5.0) or any(lo < y and x < hi for lo, hi in net):
            continue
        # the agents reporting around both ends (a stopped or dead one does not, and is not counted)
        alive = [a for a, arr in run.tm.items() if arr["t_run"].size
                 and np.any((arr["t_run"] <= A) & (arr["t_run"] >= A - 1.5 * period))
                 and np.any((arr["t_run"] >= B) & (arr["t_run"] <= B + 1.5 * period))]
        if not alive:
            continue
        live = set(alive)
        # a neighbour not seen at both ends (reconnecting, dead, or its reports lost) may have sent
        # frames nobody can count: only receivers whose every neighbour is in the balance take part
        nb = _neighbour_lists(run, A)
        receivers = [i for i in alive if nb.get(i, set()) <= live]
        listeners = {a: 0 for a in alive}
        for i in receivers:
            for j in nb.get(i, ()):
                if j in listeners:
                    listeners[j] += 1
        sent = recv = 0.0
        shed: dict[str, float] = {}
        for a in alive:
            arr = run.tm[a]
            sent += (_at(arr, "tx_gossip", B) - _at(arr, "tx_gossip", A)) * listeners[a]
            w = proc_of.get(a, a)
            shed[w] = max(shed.get(w, 0.0), _at(arr, "worker_rx_overload", B) - _at(arr, "worker_rx_overload", A))
        for i in receivers:
            recv += _at(run.tm[i], "rx_gossip", B) - _at(run.tm[i], "rx_gossip", A)
        # Interpolating a counter between two reports errs by up to the frames of one report period
        # (k rounds) times the agent's links, either way and independently from agent to agent: the
        # sums err by ~k·sqrt(Σ (1 + in + out)²); 4 of those, plus 0.2 % for frames in flight. A
        # frame shed by an overloaded worker may have had every hosted listener.
        k = max(1.0, 1.0 / (sc.gossip_period_s * sc.telemetry_hz))
        rx_set = set(receivers)
        links = [1 + len(nb.get(a, set()) & live) * (a in rx_set) + listeners[a] for a in alive]
        slack = 4.0 * k * math.sqrt(sum(x * x for x in links)) + sc.checks["accounting_slack"] + 0.002 * sent
        shed_allow = sum(shed.values()) * max(listeners.values(), default=0)
        ok = -slack <= sent - recv <= slack + shed_allow
        rows.append({"from": A, "to": B, "agents": len(alive), "receivers": len(receivers), "sent": round(sent), "received": round(recv),
                     "missing": round(sent - recv), "slack": round(slack + shed_allow), "passed": bool(ok)})
    return rows


def check_accounting(run: Run, sc: FleetScenario, out: Path) -> Verdict:
    slack = sc.checks["accounting_slack"]
    bad, tot = [], {"rx": 0, "dup": 0, "invalid": 0, "nemesis": 0, "accepted": 0, "pending": 0, "tx": 0}
    for a, c in run.counters.items():
        rx, dup = c.get("rx_gossip", 0), c.get("inj_dup", 0)
        # rx_dropped also counts dropped ctl frames: every ctl frame is applied or dropped
        ctl_dropped = max(c.get("rx_ctl", 0) - c.get("ctl_faults", 0) - c.get("nbr_list_changes", 0), 0)
        inv = c.get("rx_dropped", 0) - ctl_dropped
        nem = c.get("inj_drop", 0) + c.get("inj_partition", 0)
        acc = c.get("gossip_accepted", 0)
        pending = rx + dup - inv - nem - acc
        tot["rx"] += rx
        tot["dup"] += dup
        tot["invalid"] += inv
        tot["nemesis"] += nem
        tot["accepted"] += acc
        tot["pending"] += pending
        tot["tx"] += c.get("tx_gossip", 0)
        if pending < 0 or pending > slack + 0.02 * max(rx, 1):
            bad.append({"agent": a, "pending": pending, "rx": rx})
    windows = reconcile_windows(run, sc)
    off = [w for w in windows if not w["passed"]]
    passed = not bad and bool(run.counters) and bool(windows) and not off
    sent, got = sum(w["sent"] for w in windows), sum(w["received"] for w in windows)
    return Verdict("accounting", passed,
                   f"received {tot['rx']} + duplicated {tot['dup']} = dropped by the agent (invalid, stale) {tot['invalid']} + dropped by the nemesis {tot['nemesis']}"
                   f" + accepted {tot['accepted']} + in flight {tot['pending']}; {len(bad)} agents off; "
                   f"sent × listeners {sent} vs received {got} over {len(windows)} undisturbed windows, "
                   f"{len(off)} off" + ("" if windows else " (no window long enough to reconcile)"),
                   {"totals": tot, "bad": bad[:20], "windows": windows})


def regulation_series(run: Run, sc: FleetScenario, step: float = 10.0) -> dict[str, Any] | None:
    """Signal and response of the regulate phase on a grid of ``step`` fleet seconds.

    The response is metered, not snapshotted: each agent reports its energy counter E (kWh) and
    the fleet's mean power over a grid interval is Σ_i ΔE_i / Δt (agents' counters interpolated
    at the grid times). The signal is what the coordinator signed (observer's ``signal`` events,
    held until the next), normalised response ``(P − base) / cap`` with the frame's own baseline
    and capacity."""
    phases = _phase_windows(sc, sc.duration_s)
    reg = [(a, b) for a, b, mode, _ in phases if mode == "regulate"]
    sig = run.events_of("signal")
    if not reg or not sig or not run.agents:
        return None
    any_cfg = next(iter(run.agents.values()))
    S, epoch = float(any_cfg["speedup"]), float(any_cfg["epoch"])
    to_fleet = lambda t_run: (t_run + run.t0 - epoch) * S  # noqa: E731
    a, b = reg[0]
    fa = to_fleet(a + sc.checks["regulation_settle_s"])
    # up to the last counter every surviving meter reported (a dead agent's counter stops)
    last = [float(np.nanmax(arr["t_fleet"])) for arr in run.tm.values() if arr["t_fleet"].size]
    fb = min(to_fleet(b - 2.0), float(np.percentile(last, 90)) if last else to_fleet(b))
    grid = np.arange(fa, fb + 1e-9, step)
    if grid.size < 40:
        return None
    e_sum = np.zeros(grid.size)
    for arr in run.tm.values():
        tf, E = arr["t_fleet"], arr["E"].astype(float)
        ok = np.isfinite(E)
        if ok.sum() < 2:
            continue
        tf, E = tf[ok], E[ok]
        order = np.argsort(tf, kind="stable")
        e_sum += np.interp(grid, tf[order], E[order])
    p = np.diff(e_sum) * 3600.0 / step            # kW over each interval
    ts_sig = np.array([to_fleet(e["t_run"]) for e in sig])
    idx = np.clip(np.searchsorted(ts_sig, grid[:-1] + step / 2, side="right") - 1, 0, len(sig) - 1)
    r = np.array([sig[i]["detail"]["r"] for i in idx])
    base = np.array([sig[i]["detail"]["base"] for i in idx])
    cap = np.array([sig[i]["detail"]["cap"] for i in idx])
    return {"t": grid[:-1] - fa, "p": p, "r": r, "base": base, "cap": cap, "resp": (p - base) / cap}


def check_regulation(run: Run, sc: FleetScenario, out: Path) -> Verdict:
    """PJM Manual 12 composite of the regulate phase against ``checkers.regulation_min_composite``."""
    from coordinator.score import performance_score

    if not any(p.mode == "regulate" for p in sc.phases):
        return Verdict("regulation", True, "no regulate phase in this scenario", {"skipped": True})
    ser = regulation_series(run, sc)
    if ser is None:
        return Verdict("regulation", False, "no signal frames or too short a regulate phase to score", {})
    tail = 30                              # 5 min of response past the scored signal
    n = ser["r"].size - tail
    if n < 30:
        return Verdict("regulation", False, f"regulate phase scores {n} samples of 10 s, need >= 30", {})
    sc_ = performance_score(ser["r"][:n], ser["resp"])
    limit = sc.checks["regulation_min_composite"]
    details = {**sc_.as_dict(), "samples": int(n), "capacity_kW": float(np.median(ser["cap"])),
               "baseline_kW": float(np.median(ser["base"])),
               "rmse_pct": float(np.sqrt(np.mean((ser["resp"][:n] - ser["r"][:n]) ** 2)) * 100)}
    plt = _plt()
    fig, ax = plt.subplots(figsize=(8, 3.2), dpi=110)
    ax.plot(ser["t"] / 60, ser["r"], color="k", lw=1.0, label="signal r (signed frames)")
    ax.plot(ser["t"] / 60, ser["resp"], lw=0.8, label="metered response (P − base)/cap")
    ax.set_xlabel("fleet minutes into the regulate phase")
    ax.set_ylabel("normalised")
    ax.set_title(f"regulation: composite {sc_.composite:.3f} (accuracy {sc_.accuracy:.2f}, delay {sc_.delay:.2f}, "
                 f"precision {sc_.precision:.2f})", fontsize=9)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "check_regulation.png")
    plt.close(fig)
    return Verdict("regulation", sc_.composite >= limit,
                   f"PJM composite {sc_.composite:.3f} (limit {limit:g}): accuracy {sc_.accuracy:.3f}, delay "
                   f"{sc_.delay:.3f}, precision {sc_.precision:.3f} over {n * 10 / 60:.0f} fleet minutes",
                   details, "check_regulation.png")


def _byzantine(run: Run, sc: FleetScenario, out: Path) -> Verdict:
    # its own module (hostile participants), which builds on this one: looked up, not imported
    import importlib
    return importlib.import_module("tclfleet.fleet.byzcheck").check_byzantine(run, sc, out)


def run_checkers(db: Path, sc: FleetScenario, valid_alphas: list[float] | None = None,
                 progress: bool = True) -> list[Verdict]:
    """Every enabled checker on the history ``db``, in order; ``progress``: a bar on stderr
    (terminal only), one step per checker, named as it runs."""
    from tclfleet.progress import bar

    run = load(db, sc)
    out = Path(db).parent
    if valid_alphas is None:
        valid_alphas = sorted({e["detail"]["alpha"] for e in run.events_of("command")})
    fns = {"consensus": check_consensus, "desync": check_desync, "comfort": check_comfort,
           "command_safety": lambda r, s, o: check_command_safety(r, s, o, valid_alphas),
           "liveness": check_liveness, "accounting": check_accounting, "regulation": check_regulation,
           "byzantine": _byzantine}
    verdicts = []
    with bar(len(sc.enabled_checkers), "checkers", unit="checker", enabled=progress, leave=False) as pb:
        for name in sc.enabled_checkers:
            pb.set_postfix_str(name)
            verdicts.append(fns[name](run, sc, out))
            pb.update(1)
    return verdicts
