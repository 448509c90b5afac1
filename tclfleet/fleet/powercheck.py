"""The checkers of what the fleet did to the grid and to the rooms:

* ``desync`` (limits ``settle_s``, ``desync_margin_pct``): in each desynchronised phase (after
  ``settle_s``, and ``settle_s/2`` clear of every disturbance and membership change) the ripple of
  P_agg (half peak-to-peak / mean) within ``desync_margin_pct`` of the floor the law predicts for
  the live fleet (eq. (11) steady state, same d, P, slots, α).
* ``comfort`` (limit ``comfort_dm_per_h_max``): degree-minutes outside the deadband per agent-hour
  of fleet time, within the limit for the fleet mean **and for every agent** (the worst one is
  named).
* ``regulation`` (limits ``regulation_min_composite``, ``regulation_settle_s``): the PJM Manual 12
  composite score of the regulate phase, the response metered from the agents' energy counters.
  With ``[weather]`` the baseline moves and the fleet estimates it: the response is scored against
  the **true** baseline (the harness knows every agent's thermostat and weather:
  :func:`tclfleet.fleet.weather.true_baseline`), the coordinator's signed estimate reported beside
  it (its error as % of the base and of the capacity).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from tclbase.schema.nemesis import CONSENSUS_FAULTS

from .history import Run
from .scenario import FleetScenario
from .timeline import fault_windows, phase_windows
from .verdict import Verdict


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


def check_desync(run: Run, sc: FleetScenario) -> Verdict:
    settle, margin = sc.checkers.settle_s, sc.checkers.desync_margin_pct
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
    for a, b, mode, alpha in phase_windows(sc, run.duration):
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
    summary = "; ".join(f"{r['phase']} ±{r['fluct_pct']:.1f} %" + (f" (floor {r['floor_pct']:.1f} %, allowed "
                                                                    f"{r['allowed_pct']:.1f} %)" if "floor_pct" in r
                                                                    else "") for r in rows)
    return Verdict("desync", passed, summary or "no desynchronised phase long enough to judge", {"phases": rows},
                   figure={"phases": phase_windows(sc, run.duration)})


def check_comfort(run: Run, sc: FleetScenario) -> Verdict:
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
    limit = sc.checkers.comfort_dm_per_h_max
    vals = list(dm_h.values())
    mean = float(np.mean(vals)) if vals else math.nan
    worst_agent = max(dm_h, key=dm_h.__getitem__) if dm_h else None
    worst_dm = dm_h[worst_agent] if worst_agent else math.nan
    over = sorted(a for a, v in dm_h.items() if v > limit)
    passed = bool(dm_h) and mean <= limit and not over
    return Verdict("comfort", passed, f"mean {mean:.2f} °C·min per agent-hour, worst agent {worst_agent} "
                   f"{worst_dm:.2f} (limit {limit:g} for both; {len(over)} agents over it), worst excursion "
                   f"{worst:.2f} °C", {"mean_dm_per_h": mean, "worst_C": worst, "worst_agent": worst_agent,
                                       "worst_dm_per_h": worst_dm, "agents_over_limit": over[:20],
                                       "n_over_limit": len(over)},
                   figure={"dm_per_h": vals, "limit": limit})


def regulation_series(run: Run, sc: FleetScenario, step: float = 10.0) -> dict[str, Any] | None:
    """Signal and response of the regulate phase on a grid of ``step`` fleet seconds.

    The response is metered, not snapshotted: each agent reports its energy counter E (kWh) and
    the fleet's mean power over a grid interval is Σ_i ΔE_i / Δt (agents' counters interpolated
    at the grid times). The signal is what the coordinator signed (observer's ``signal`` events,
    held until the next), normalised response ``(P − base) / cap`` with the frame's own baseline
    and capacity."""
    phases = phase_windows(sc, sc.duration_s)
    reg = [(a, b) for a, b, mode, _ in phases if mode == "regulate"]
    sig = run.events_of("signal")
    if not reg or not sig or not run.agents:
        return None
    any_cfg = next(iter(run.agents.values()))
    S, epoch = float(any_cfg["speedup"]), float(any_cfg["epoch"])
    to_fleet = lambda t_run: (t_run + run.t0 - epoch) * S  # noqa: E731
    a, b = reg[0]
    fa = to_fleet(a + sc.checkers.regulation_settle_s)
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
    out = {"t": grid[:-1] - fa, "p": p, "r": r, "base": base, "cap": cap, "resp": (p - base) / cap}
    fw = sc.fleet_weather()
    if fw is not None:
        from .weather import true_baseline

        # each agent counts while its meter reports (a killed agent's counter stops, and its draw)
        meter = {a: (float(np.nanmin(arr["t_fleet"])), float(np.nanmax(arr["t_fleet"])))
                 for a, arr in run.tm.items() if arr["t_fleet"].size}
        mid = 0.5 * (grid[:-1] + grid[1:])
        true, amb = true_baseline(fw.series, run.agents, mid, meter)
        out.update(base=true, base_est=base, resp=(p - true) / cap, ambient=amb, outdoor=fw.outdoor(mid))
    return out


def baseline_error(ser: dict[str, Any], n: int) -> dict[str, float]:
    """The signed (estimated) baseline against the true one over the scored samples: mean and worst
    absolute error, % of the true base and % of the capacity."""
    est, true, cap = ser["base_est"][:n], ser["base"][:n], ser["cap"][:n]
    err = np.abs(est - true)
    return {"baseline_true_kW": float(np.mean(true)), "baseline_est_kW": float(np.mean(est)),
            "baseline_err_pct_base": float(np.mean(err / true) * 100),
            "baseline_err_pct_cap": float(np.mean(err / cap) * 100),
            "baseline_err_max_pct_base": float(np.max(err / true) * 100),
            "baseline_err_max_pct_cap": float(np.max(err / cap) * 100),
            "baseline_bias_pct_cap": float(np.mean((est - true) / cap) * 100),
            "ambient_mean_C": float(np.nanmean(ser["ambient"][:n])),
            "outdoor_min_C": float(np.min(ser["outdoor"][:n])), "outdoor_max_C": float(np.max(ser["outdoor"][:n]))}


def check_regulation(run: Run, sc: FleetScenario) -> Verdict:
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
    limit = sc.checkers.regulation_min_composite
    details = {**sc_.as_dict(), "samples": int(n), "capacity_kW": float(np.median(ser["cap"])),
               "baseline_kW": float(np.median(ser["base"])),
               "rmse_pct": float(np.sqrt(np.mean((ser["resp"][:n] - ser["r"][:n]) ** 2)) * 100)}
    against = ""
    if "base_est" in ser:     # weather: scored against the true baseline, the estimate's error beside it
        details.update(baseline_error(ser, n), scored_against="true baseline")
        against = (f"; against the true baseline, estimate off by {details['baseline_err_pct_base']:.2f} % of base "
                   f"({details['baseline_err_pct_cap']:.1f} % of capacity)")
    return Verdict("regulation", sc_.composite >= limit,
                   f"PJM composite {sc_.composite:.3f} (limit {limit:g}): accuracy {sc_.accuracy:.3f}, delay "
                   f"{sc_.delay:.3f}, precision {sc_.precision:.3f} over {n * 10 / 60:.0f} fleet minutes{against}",
                   details, figure={"series": ser})
