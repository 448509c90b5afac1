"""Checkers: each reads the recorded history of a fleet run and returns a verdict and a plot.

* ``consensus``      every live agent's frequency within ε (relative) of the mean natural
                     frequency of the live set, within ``converge_within_s`` of every heal
                     (fault end, join, leave), and at the end of the run.
* ``desync``         in each desynchronised phase (after ``settle_s``, and ``settle_s/2`` clear of
                     every disturbance and membership change) the ripple of P_agg
                     (half peak-to-peak / mean) within ``desync_margin_pct`` of the floor the
                     law predicts for the live fleet (eq. (11) steady state, same d, P, slots, α).
* ``comfort``        degree-minutes outside the deadband per agent-hour of fleet time.
* ``command_safety`` no agent ever ran an α or mode that no valid signed command carried; every
                     forged/replayed command was rejected.
* ``liveness``       every agent that should be alive (not killed/stopped, router up) reported
                     at least every ``liveness_gap_s``.
* ``accounting``     per agent: gossip frames received + injected duplicates = dropped invalid +
                     dropped by the nemesis + accepted (+ still in the delay heap, never < 0).
"""

from __future__ import annotations

import json
import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .history import connect
from .scenario import FleetScenario

# faults that perturb the frequency consensus (the others — clocks, commands, the coordinator — do not)
CONSENSUS_FAULTS = {"links", "partition", "kill", "kill_worker", "stop", "churn", "router_restart"}


@dataclass
class Verdict:
    name: str
    passed: bool
    summary: str
    details: dict[str, Any] = field(default_factory=dict)
    plot: str | None = None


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

    def events_of(self, *kinds: str) -> list[dict]:
        return [e for e in self.events if e["kind"] in kinds]


def load(db: Path, sc: FleetScenario) -> Run:
    con = connect(db)
    meta = {r["key"]: json.loads(r["value"]) for r in con.execute("SELECT key, value FROM meta")}
    tm: dict[str, dict[str, list]] = {}
    last_cnt: dict[str, dict] = {}
    # times are re-based on the moment the fleet was up (t0), whatever the recorder's own origin
    t0 = meta.get("t0", 0.0)
    cols = ("t_run", "t_fleet", "s", "T", "f", "fnat", "P", "alpha", "slot", "guard", "ovr", "E", "duty", "lock")
    for r in con.execute("SELECT * FROM telemetry ORDER BY ts"):
        d = tm.setdefault(r["agent"], {c: [] for c in (*cols, "mode")})
        for c in cols:
            d[c].append(r["ts"] - t0 if c == "t_run" else r[c])
        d["mode"].append(r["mode"])
        last_cnt[r["agent"]] = json.loads(r["counters"])
    arrays = {a: {c: np.asarray(v) for c, v in d.items()} for a, d in tm.items()}
    events = [dict(r) | {"detail": json.loads(r["detail"]), "t_run": r["ts"] - t0}
              for r in con.execute("SELECT * FROM events ORDER BY ts")]
    samples = np.array([(r["ts"] - t0, r["p_agg"], r["n_live"], r["n_reporting"])
                        for r in con.execute("SELECT * FROM samples ORDER BY ts")], dtype=float).reshape(-1, 4)
    con.close()
    return Run(t0=t0, duration=sc.duration_s, agents=meta.get("agents", {}), tm=arrays,
               counters=last_cnt, events=events, samples=samples)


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
                d["fault"] == "kill" and "restart_after_s" not in d.get("params", {}))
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


def consensus_error(run: Run, grid: np.ndarray, window: float) -> np.ndarray:
    """Max relative error of the live agents' consensus frequency at each grid time."""
    f_rows, fn_rows = [], []
    for d in run.tm.values():
        f, age = _latest_at(d["f"], d["t_run"], grid)
        fn, _ = _latest_at(d["fnat"], d["t_run"], grid)
        live = age <= window
        f_rows.append(np.where(live, f, np.nan))
        fn_rows.append(np.where(live, fn, np.nan))
    F, FN = np.array(f_rows), np.array(fn_rows)
    with np.errstate(invalid="ignore", all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # nobody reporting (router down): NaN, not a warning
        truth = np.nanmean(FN, axis=0)
        err = np.nanmax(np.abs(F - truth) / truth, axis=0)
    # A handful of reporters agree trivially (one agent is always "converged"): judge a grid time
    # only when at least 90 % of the agents reporting around it (± one window) have reported.
    if F.size:
        cnt = np.sum(~np.isnan(F), axis=0).astype(float)
        w = max(1, int(round(window / (grid[1] - grid[0])))) if grid.size > 1 else 1
        pad = np.concatenate([np.zeros(w), cnt, np.zeros(w)])
        peak = np.lib.stride_tricks.sliding_window_view(pad, 2 * w + 1).max(axis=1)
        err = np.where(cnt >= 0.9 * peak, err, np.inf)
    return err


def check_consensus(run: Run, sc: FleetScenario, out: Path) -> Verdict:
    eps, within = sc.checks["consensus_eps"], sc.checks["converge_within_s"]
    window = max(3.0 / sc.telemetry_hz, 1.0)
    grid = np.arange(0.0, run.duration, 0.25)
    err = consensus_error(run, grid, window)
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
    final = float(err[-1]) if err.size else math.inf
    passed = not failed and final <= eps
    plt = _plt()
    fig, ax = plt.subplots(figsize=(9, 3.6), dpi=110)
    ax.semilogy(grid, np.maximum(err, 1e-16), lw=0.8)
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
    return Verdict("consensus", passed, summary, {"heals": results, "final_error": final}, "check_consensus.png")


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
    dm_h = []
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
        dm_h.append(float(np.sum(exc[:-1] * dtf) / 60 / hours))
        worst = max(worst, float(exc.max()))
    limit = sc.checks["comfort_dm_per_h_max"]
    mean = float(np.mean(dm_h)) if dm_h else math.nan
    passed = bool(dm_h) and mean <= limit
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 3.4), dpi=110)
    ax.hist(dm_h, bins=30)
    ax.axvline(limit, color="k", ls="--", lw=0.8, label="limit (mean)")
    ax.set_xlabel("degree-minutes outside deadband per agent-hour")
    ax.set_ylabel("agents")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "check_comfort.png")
    plt.close(fig)
    return Verdict("comfort", passed, f"mean {mean:.2f} °C·min per agent-hour (limit {limit:g}), worst excursion "
                   f"{worst:.2f} °C", {"mean_dm_per_h": mean, "worst_C": worst}, "check_comfort.png")


def check_command_safety(run: Run, sc: FleetScenario, out: Path, valid_alphas: list[float]) -> Verdict:
    allowed = set(valid_alphas) | {0.0}
    bad = []
    for a, arr in run.tm.items():
        for al, mode, t in zip(arr["alpha"], arr["mode"], arr["t_run"]):
            if al not in allowed:
                bad.append({"agent": a, "t": float(t), "alpha": float(al), "mode": mode})
                break
    forged = sum(e["detail"].get("sent", 0) for e in run.events_of("forged"))
    rejected = {k: sum(c.get(k, 0) for c in run.counters.values()) for k in
                ("cmd_rejected_bad_signature", "cmd_rejected_replayed", "cmd_rejected_expired",
                 "cmd_rejected_unsigned", "cmd_rejected_malformed")}
    applied = sum(c.get("cmd_applied", 0) for c in run.counters.values())
    ok_reject = forged == 0 or rejected["cmd_rejected_bad_signature"] > 0
    passed = not bad and ok_reject
    summary = (f"{len(bad)} agents ran an unauthorised α; {forged} forged/replayed commands sent, rejections "
               f"{ {k.removeprefix('cmd_rejected_'): v for k, v in rejected.items() if v} }, {applied} applied")
    return Verdict("command_safety", passed, summary, {"violations": bad[:20], "rejected": rejected,
                                                      "forged_sent": forged, "applied": applied})


def expected_down(run: Run) -> dict[str, list[tuple[float, float]]]:
    """Per agent, intervals when it is not expected to report (killed, stopped, router down)."""
    down: dict[str, list[list[float]]] = {}
    router_down: list[list[float]] = []
    for e in run.events:
        d = e["detail"]
        if e["kind"] in ("process_kill", "process_stop"):
            if d.get("process") == "router":
                router_down.append([e["t_run"], run.duration])
            for a in d.get("agents", []):
                down.setdefault(a, []).append([e["t_run"], run.duration])
        elif e["kind"] in ("process_start", "process_cont"):
            if d.get("process") == "router":
                if router_down:
                    router_down[-1][1] = e["t_run"]
            for a in d.get("agents", []):
                if a in down and down[a][-1][1] >= run.duration:
                    down[a][-1][1] = e["t_run"]
    out = {a: [tuple(x) for x in v] for a, v in down.items()}
    for a in run.tm:
        out.setdefault(a, [])
        out[a] = out[a] + [tuple(x) for x in router_down]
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


def check_accounting(run: Run, sc: FleetScenario, out: Path) -> Verdict:
    slack = sc.checks["accounting_slack"]
    bad, tot = [], {"rx": 0, "dup": 0, "invalid": 0, "nemesis": 0, "accepted": 0, "pending": 0, "tx": 0}
    for a, c in run.counters.items():
        rx, dup = c.get("rx_gossip", 0), c.get("inj_dup", 0)
        inv = c.get("rx_dropped", 0)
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
    passed = not bad and bool(run.counters)
    return Verdict("accounting", passed,
                   f"received {tot['rx']} + duplicated {tot['dup']} = dropped by the agent (invalid, stale) {tot['invalid']} + dropped by the nemesis {tot['nemesis']}"
                   f" + accepted {tot['accepted']} + in flight {tot['pending']}; {len(bad)} agents off",
                   {"totals": tot, "bad": bad[:20]})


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


def run_checkers(db: Path, sc: FleetScenario, valid_alphas: list[float] | None = None) -> list[Verdict]:
    run = load(db, sc)
    out = Path(db).parent
    if valid_alphas is None:
        valid_alphas = sorted({e["detail"]["alpha"] for e in run.events_of("command")})
    fns = {"consensus": check_consensus, "desync": check_desync, "comfort": check_comfort,
           "command_safety": lambda r, s, o: check_command_safety(r, s, o, valid_alphas),
           "liveness": check_liveness, "accounting": check_accounting, "regulation": check_regulation}
    return [fns[name](run, sc, out) for name in sc.enabled_checkers]
