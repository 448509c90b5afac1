"""The ``consensus`` checker (limits ``consensus_eps``, ``converge_within_s``; staleness bound
``liveness_gap_s``).

Every live agent's frequency is within ε (relative) of the mean natural frequency of the live set,
within ``converge_within_s`` of every heal (fault end, join, leave), and at the end of the run. The
live set is the membership (liveliness joins and leaves), not whoever reported lately; each member
is judged by its latest report, which must be at most ``liveness_gap_s`` old (a time with a staler
member is not converged; the oldest report and how often the bound was exceeded are reported). The
error is the worst member's. With emulated hosts cut apart (``net_partition``), each connected
component of the gossip graph is judged against its own live mean.
"""

from __future__ import annotations

import math
import warnings

import numpy as np

# the faults that perturb the frequency consensus: one table
from tclbase.schema.nemesis import CONSENSUS_FAULTS

from .history import Run
from .scenario import FleetScenario
from .timeline import fault_windows, latest_at, membership
from .verdict import Verdict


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
        f, age = latest_at(d["f"], d["t_run"], grid)
        fn, _ = latest_at(d["fnat"], d["t_run"], grid)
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


def check_consensus(run: Run, sc: FleetScenario) -> Verdict:
    eps, within = sc.checkers.consensus_eps, sc.checkers.converge_within_s
    # each live member is judged by its latest report, at most liveness_gap_s old (what the liveness
    # checker promises of every agent that should be alive); an older one makes the time unjudgeable
    stale_s = sc.checkers.liveness_gap_s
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
                                                  "staleness": staleness},
                   figure={"grid": grid, "err": err, "side_curves": side_curves, "eps": eps})
