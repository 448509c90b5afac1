"""The ``byzantine`` checker: how the honest agents fared beside hostile ones (Jepsen-style: it reads
the recorded history of a fleet run and returns a verdict). Its limits are the ``byzantine_*`` keys
of ``[checkers]`` (:class:`tclbase.schema.fleet.FleetCheckers`, where their defaults are declared).

The hostile agents are the ones the nemesis turned (``fault`` events of kind ``byzantine``); every
other agent is honest. Judged, over the part of the run after the first attack (plus
``byzantine_settle_s``):

* **consensus** — the frequency each honest agent's law runs at (telemetry ``fl``: its
  consensus estimate inside the plausible band and the signed anchor, PROTOCOL.md §3) against
  the mean natural frequency of the honest agents alive then (the *honest* mean, not the
  fleet's); the largest relative error over the last ``byzantine_window_s`` must stay within
  ``byzantine_consensus_tol`` (1 %). The raw gossip estimate (telemetry ``f``) is reported beside
  it, not judged: every quarantine restarts the round fleet-wide, and a restarted estimate is the
  agent's own natural frequency until the round converges again.
* **aggregate** — with regulation: P_agg metered from the energy counters
  (:func:`tclfleet.fleet.powercheck.regulation_series`) never further from the baseline than
  ``byzantine_excursion`` × the committed capacity (1.5), and the largest deviation from
  base + r · cap is reported.
* **comfort** — no honest agent outside its deadband + the guard margin (in telemetry), give or
  take what its temperature drifts in one control tick (the guard acts at tick boundaries:
  ``delta · f / min(d, 1 − d)`` °C/s, the deadband's swing over the shorter half-cycle, times
  the tick ``dt · samples_per_tick``).
* **membership** — after each killed worker (``process_kill``), every honest survivor that had
  neighbours on it reports, within ``lease_s`` + ``byzantine_leave_slack_s``, a live degree (telemetry
  ``cons.D``) no larger than its configured neighbours less the dead ones: a compromised host that
  keeps claiming them (``impersonate``) must not keep them present.
* **leaked key** — after each ``leaked_key`` event every honest agent live throughout applied a
  newer valid command within ``byzantine_obey_s`` (none was locked out), and none ran the leaked α.
* **key rotation** — after each ``rotate_key`` event every honest agent live throughout applied a
  command verified by the new key (telemetry ``cmd_next_key``) within one re-sign period
  (``resign_every_s``, plus two telemetry periods for the report to arrive).
"""

from __future__ import annotations

import numpy as np

from .history import Run
from .powercheck import regulation_series
from .scenario import FleetScenario
from .verdict import Verdict


def hostile_agents(run: Run) -> dict[str, str]:
    """Agent -> attack, for every agent the nemesis turned hostile."""
    out: dict[str, str] = {}
    for e in run.events_of("fault"):
        d = e["detail"]
        if d.get("fault") == "byzantine":
            out.update(d.get("hostile", {}))
    return out


def check_byzantine(run: Run, sc: FleetScenario) -> Verdict:
    hostile = hostile_agents(run)
    attacks = [e for e in run.events_of("fault") if e["detail"].get("fault") == "byzantine"]
    if not attacks:
        return Verdict("byzantine", False, "no byzantine fault in the history: nothing to judge")
    t_attack = min(e["t_run"] for e in attacks)
    honest = [a for a in run.tm if a not in hostile and run.tm[a]["t_run"].size]
    details: dict = {"hostile": hostile, "honest": len(honest)}
    fails: list[str] = []

    # consensus against the honest mean, at the end
    t_end = min(sc.duration_s, max(float(run.tm[a]["t_run"].max()) for a in honest))
    w = sc.checkers.byzantine_window_s
    settle = sc.checkers.byzantine_settle_s
    t_from = min(max(t_end - w, t_attack + settle), t_end - 0.5)
    details["judged_from_s"] = round(t_from, 1)
    grid = np.linspace(t_from, t_end - 0.5, 20)
    errs, raw = [], []
    for t in grid:
        f, fr, fn = [], [], []
        for a in honest:
            arr = run.tm[a]
            i = np.searchsorted(arr["t_run"], t, side="right") - 1
            if i < 0 or t - arr["t_run"][i] > 5.0:
                continue          # not reporting then (dead or stopped): not in the live set
            f.append(arr["fl"][i] if "fl" in arr else arr["f"][i])
            fr.append(arr["f"][i])
            fn.append(arr["fnat"][i])
        if len(f) < 2:
            continue
        m = float(np.mean(fn))
        errs.append(float(np.max(np.abs(np.asarray(f) - m)) / m))
        raw.append(float(np.max(np.abs(np.asarray(fr) - m)) / m))
    tol = sc.checkers.byzantine_consensus_tol
    worst = max(errs) if errs else float("inf")
    details["consensus_max_rel_err"] = worst
    details["raw_estimate_max_rel_err"] = max(raw) if raw else float("inf")
    details["raw_estimate_median_rel_err"] = float(np.median(raw)) if raw else float("inf")
    if not worst <= tol:
        fails.append(f"honest consensus {worst:.2e} from the honest mean (tol {tol:g})")

    # the aggregate, with regulation
    rs = regulation_series(run, sc) if sc.regulation is not None else None
    lim = sc.checkers.byzantine_excursion
    if rs is not None:
        exc = np.abs(rs["p"] - rs["base"]) / rs["cap"]
        dev = np.abs(rs["p"] - (rs["base"] + rs["r"] * rs["cap"])) / rs["cap"]
        details.update(max_excursion_cap=float(exc.max()), max_deviation_cap=float(dev.max()))
        if not exc.max() <= lim:
            fails.append(f"P_agg {exc.max():.2f} cap from the baseline (limit {lim:g})")

    # honest comfort
    out_band = []
    for a in honest:
        cfg = run.agents.get(a, {})
        if "Ts" not in cfg:
            continue
        law = cfg.get("law") or sc.law.as_table()
        margin = float(law.get("guard_margin", 0.5))
        tick = float(law.get("dt", 1.0)) * float(law.get("samples_per_tick", 1))
        d = float(cfg.get("d", 0.5))
        margin += cfg["delta"] * float(cfg.get("f", 0.0)) / max(min(d, 1.0 - d), 0.05) * tick
        lo, hi = cfg["Ts"] - cfg["delta"] / 2 - margin, cfg["Ts"] + cfg["delta"] / 2 + margin
        arr = run.tm[a]
        T = arr["T"].astype(float)[arr["t_run"] >= t_attack + settle]
        if T.size and (np.nanmin(T) < lo - 1e-9 or np.nanmax(T) > hi + 1e-9):
            out_band.append(a)
    details["honest_outside_comfort"] = out_band[:20]
    if out_band:
        fails.append(f"{len(out_band)} honest agents outside deadband + guard margin")

    # a dead honest host's agents leave within one lease, whatever a compromised roster claims
    slack = sc.checkers.byzantine_leave_slack_s
    kept, judged = [], 0
    for e in run.events_of("process_kill"):
        dead = set(e["detail"].get("agents") or []) - set(hostile)
        if not dead:
            continue
        t_due = e["t_run"] + sc.lease_s + slack
        for a in honest:
            if a in dead:
                continue
            nb = set(run.agents.get(a, {}).get("neighbours") or [])
            lost = len(nb & dead)
            arr = run.tm[a]
            if not lost or "D" not in arr:
                continue
            i = np.searchsorted(arr["t_run"], t_due, side="left")
            if i >= arr["t_run"].size:
                continue      # not reporting by then
            judged += 1
            if int(arr["D"][i]) > len(nb) - lost:
                kept.append(a)
    details.update(membership_judged=judged, dead_kept_present=kept[:20])
    if kept:
        fails.append(f"{len(kept)} honest agents still counted dead neighbours {sc.lease_s + slack:g} s after their "
                     "worker died")

    # a leaked key signing far-future sequence numbers locks nobody out
    obey = sc.checkers.byzantine_obey_s
    _, locked, _ = _obeyed_after(run, "leaked_key", honest, obey, "cmd_applied")
    for e in run.events_of("fault"):
        leaked_alpha = e["detail"].get("alpha") if e["detail"].get("fault") == "leaked_key" else None
        if leaked_alpha is not None and any(np.any(np.isclose(run.tm[a]["alpha"], leaked_alpha)) for a in honest):
            fails.append("an honest agent ran the leaked key's alpha")
    details["locked_out"] = locked[:20]
    if locked:
        fails.append(f"{len(locked)} honest agents obeyed no command within {obey:g} s of the leaked key")

    # a key rotation: every agent obeys the new key within one re-sign period
    within = sc.resign_every_s + 2.0 / sc.telemetry_hz
    judged_rot, late, lags = _obeyed_after(run, "rotate_key", honest, within, "cmd_next_key")
    if judged_rot:
        details.update(rotation_judged=judged_rot, rotation_late=late[:20],
                       rotation_max_lag_s=max(lags) if lags else None)
    if late:
        fails.append(f"{len(late)} honest agents obeyed no command of the new key within {within:g} s of the rotation")

    summary = (f"{len(hostile)} hostile ({', '.join(sorted(set(hostile.values())))}), {len(honest)} honest: "
               f"law frequency {worst:.1e} from the honest mean (raw gossip estimate "
               f"{details['raw_estimate_max_rel_err']:.1e})")
    if rs is not None:
        summary += f", P_agg within {details['max_excursion_cap']:.2f} cap of base"
    if judged_rot:
        summary += (f", the rotated key obeyed by {judged_rot - len(late)} of {judged_rot} within "
                    f"{details['rotation_max_lag_s'] or 0:.1f} s")
    summary += "; " + ("; ".join(fails) if fails else "every bound held")
    return Verdict("byzantine", not fails, summary, details,
                   figure={"honest": honest, "hostile": hostile, "regulation": rs, "excursion_limit": lim})


def _obeyed_after(run: Run, fault: str, agents: list[str], within: float,
                  counter: str) -> tuple[int, list[str], list[float]]:
    """After each ``fault`` event, which of ``agents`` (reporting before it and after
    ``within`` s) raised telemetry counter ``counter`` within ``within`` s: (how many were judged,
    those that did not, each one's lag in s to its first report of a rise)."""
    judged, missed, lags = 0, [], []
    for e in run.events_of("fault"):
        if e["detail"].get("fault") != fault:
            continue
        t = e["t_run"]
        for a in agents:
            arr = run.tm[a]
            tr, c = arr["t_run"], arr[f"c:{counter}"]
            i0 = np.searchsorted(tr, t, side="right") - 1
            i1 = np.searchsorted(tr, t + within, side="right") - 1
            if i0 < 0 or i1 >= tr.size - 1 or i1 <= i0:
                continue          # not reporting around the event
            judged += 1
            rose = np.nonzero(c[i0:i1 + 1] > c[i0])[0]
            if rose.size:
                lags.append(float(tr[i0 + rose[0]] - t))
            else:
                missed.append(a)
    return judged, missed, lags
