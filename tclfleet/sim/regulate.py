"""Regulation on the population simulator: a fleet follows a grid operator's signal in mean power.

``regulate(scenario, signal, method)`` runs the scenario's fleet (converging and desynchronising
until ``[regulation] start``), then plays the signal ``r(t) ∈ [−1, 1]`` for ``duration`` seconds
and scores the response ``(P_agg − Σ P d) / capacity`` against it by PJM Manual 12
(:mod:`coordinator.score`). Three methods, on the same fleet and the same hour:

* ``"tclfleet"`` — the duty channel of eq. (11) (:mod:`edge_agent.law.regulation`): each TCL
  turns ``r · capacity`` into its own Δd from its flexibility (state of charge, comfort band,
  lock-out); the fleet totals it needs are exact sums here (the ideal consensus; the networked
  fleet gossips them);
* ``"alpha"`` — the paper's load following as it stands: every ``alpha_window`` the delay
  calculator picks the α whose steady RMS is ``Σ P d + capacity · r̄`` (α only reshapes the ripple);
* ``"setpoint"`` — the classic baseline: a set-point offset ``ΔTs = −r · capacity / Σ (1/R_i)``
  broadcast to plain thermostats (steady state of eq. (1): ``ΔP = −ΔTs Σ 1/R``), which is known
  to synchronise the population and rebound (Callaway 2009).

Regulation's settings (:data:`REGULATION_DEFAULTS`): balanced phase slots, ON arcs anchored at
their slot's start, the switch cycling 1.25× the consensus frequency and the compressor lock-out on
("auto"), the shipped ``regulation_case1.toml``'s. :func:`regulation_defaults` fills in those a
scenario leaves unset, and says which: the ``[control]`` keys count as set only in a regulation
scenario (one with a ``[regulation]`` table) — a plain scenario's ``[control]`` was written for a
plain run (Case 1's random slots), and is regulated with these. On PJM 2017-08-02 21:00, Case 1 scores 0.879 with its
plain settings and 0.990 with these. The plain law's defaults (non-regulation runs) are unchanged.

Comfort is judged against each TCL's own deadband (never a shifted one): TCL-minutes beyond
deadband + guard margin, degree-minutes outside the deadband, the worst excursion, sampled every
control tick. Switchings are counted against the free thermostat's ``2 f_i`` per second.
"""

from __future__ import annotations

import copy
import logging
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from coordinator.regsignal import Signal, SignalError, parse_signal, pjm_hours, pjm_signal, read_signal_csv
from tclbase.schema.law import REGULATION_SETTINGS

from .controllers import (
    HOUR,
    SCORE_TAIL,
    AlphaController,
    Commitment,
    DutyController,
    NullController,
    SetpointController,
    _Controller,
)
from .population import SimResult, simulate
from .scenario import ScenarioError, parse_scenario

METHODS = ("tclfleet", "alpha", "setpoint")
#: (table, key) -> the value a regulation run uses when the scenario leaves it unset (module docstring)
REGULATION_DEFAULTS: dict[tuple[str, str], Any] = {
    ("control", "slots"): "balanced",
    **{("control", k): v for k, v in REGULATION_SETTINGS.items()},
    ("control", "min_on"): "auto",
    ("control", "min_off"): "auto",
}
log = logging.getLogger(__name__)
SCORE_STEP = 10.0      # PJM scores 10-s samples


@dataclass
class RegulationResult:
    method: str
    signal: Signal
    sim: SimResult
    t: np.ndarray              # 10-s sample times from the signal's start, s
    response: np.ndarray       # (P_agg − baseline)/capacity per 10-s sample (the hour + tail)
    target: np.ndarray         # r per 10-s sample (the hour)
    metrics: dict[str, Any]
    T_sample: np.ndarray       # temperatures of sample TCLs at each tick of the hour, °C
    t_ticks: np.ndarray
    baseline_est: np.ndarray = None   # type: ignore[assignment]  # Σ P d per 10-s sample, kW (the fleet's estimate)
    baseline_true: np.ndarray = None  # type: ignore[assignment]  # the counterfactual's P_agg per 10-s sample, kW
    capacity: np.ndarray = None       # type: ignore[assignment]  # committed capacity per 10-s sample, kW
    ambient: np.ndarray = None        # type: ignore[assignment]  # mean building ambient per tick, °C
    weather: Any = None               # the buildings' weather (tclbase.weather.BuildingWeather), None: constant


def regulation_defaults(raw_scenario: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any], str | None]:
    """The scenario with :data:`REGULATION_DEFAULTS` filled in where it leaves them unset (module
    docstring), the ``{"table.key": value}`` filled in, and one line saying so (None if nothing was)."""
    raw = copy.deepcopy(raw_scenario)
    plain = "regulation" not in raw
    reg = raw.setdefault("regulation", {})
    ctl = raw.setdefault("control", {})
    used: dict[str, Any] = {}
    said: list[str] = []
    for (table, key), value in REGULATION_DEFAULTS.items():
        t = reg if table == "regulation" else ctl
        if key in t and not (plain and table == "control"):
            continue
        if key not in t or t[key] != value:
            used[f"{table}.{key}"] = value
            said.append(f"{table}.{key} = {value!r}" + (f" (not the file's {t[key]!r}: a plain run's, the file "
                                                        f"has no [regulation] table)" if key in t else ""))
        t[key] = value
    if not used:
        return raw, used, None
    line = f"regulation: {raw.get('name', 'the scenario')} leaves these to the regulation defaults: {', '.join(said)}"
    return raw, used, line


def regulate(raw_scenario: dict[str, Any], signal: Signal, method: str = "tclfleet", progress: bool = False,
             capacity_frac: float | None = None, counterfactual: bool = True) -> RegulationResult:
    """Regulate through the signal on the simulator (module docstring) and score it hour by hour.

    The signal may span several hours (``pjm:2017-08-01:16-24``): it is played continuously and
    every whole hour is scored by PJM Manual 12 on its own, against the **counterfactual** — the
    same fleet, weather and seed run without regulation (``counterfactual=False``: against the
    fleet's own baseline estimate ``Σ P d``, the pre-weather reading). Each hour's capacity is
    committed at its start, never above what the fleet offers then (:class:`.controllers.Commitment`).
    Regulation settings the scenario leaves unset take :data:`REGULATION_DEFAULTS` (logged at INFO;
    ``tclfleet regulate`` prints the line)."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    raw, _, line = regulation_defaults(raw_scenario)
    if line:
        log.info(line)
    sc0 = parse_scenario(raw)
    reg = sc0.regulation
    assert reg is not None
    dur = min(reg.duration, signal.duration)
    sig = signal.window(0.0, dur)
    start = reg.start
    total = start + dur + SCORE_TAIL
    raw.setdefault("time", {})
    raw["time"]["duration"] = math.ceil(total / sc0.control_step) * sc0.control_step
    raw["time"]["steady_after"] = min(start, raw["time"]["duration"] / 2)
    if method == "setpoint":
        raw["fleet"]["law"] = "hysteresis"
        raw.pop("regulation", None)
    sc = parse_scenario(raw)
    cf_raw = copy.deepcopy(raw)
    if method == "setpoint":          # the counterfactual keeps the DA law (the fleet's own baseline)
        cf_raw = copy.deepcopy(regulation_defaults(raw_scenario)[0])
        cf_raw["time"] = raw["time"]

    from .population import build_fleet
    fleet_rng = np.random.default_rng(sc.seed)       # as simulate() draws the fleet, then its start
    p = build_fleet(sc, fleet_rng)
    frac = capacity_frac if capacity_frac is not None else reg.capacity
    # an explicit fraction (the caller's) wins over the scenario's kW, which wins over its fraction
    commitment = Commitment(frac=frac, kW=None if capacity_frac is not None else reg.capacity_kW,
                            honest=reg.honest_capacity)
    rng = np.random.default_rng(sc.seed + 7)
    sample = np.sort(rng.choice(sc.n, min(12, sc.n), replace=False))
    args = (sig, start, commitment, sc.n, sc.control_step, sc.law_settings.guard_margin, sample)
    if method == "tclfleet":
        ctl: _Controller = DutyController(*args)
    elif method == "setpoint":
        ctl = SetpointController(*args)
    else:
        from coordinator.delay_calculator import DelayCalculator

        from .population import initial_state
        _, slots = initial_state(sc, p, fleet_rng)    # the slots the run simulates
        calc = DelayCalculator(p.P, p.d, k=slots)
        ctl = AlphaController(*args, calc=calc, window=reg.alpha_window, alpha0=sc.schedule[0].alpha)
    cf = _counterfactual_async(cf_raw, args) if counterfactual else None
    res = simulate(sc, progress=progress, controller=ctl)
    p_cf, cf_ctl = cf.result() if cf is not None else (None, None)
    out = _scored(method, sc, sig, start, dur, res, ctl, p_cf, cf_ctl)
    from .population import climate
    clim = climate(sc, res.params)
    out.weather = None if clim is None else clim.weather
    return out


def _counterfactual_async(raw: dict[str, Any], args: tuple):
    """The unregulated run (:class:`.controllers.NullController`) on the second core (a forked
    process; in this one where fork is unavailable): ``future.result() -> (p_agg, controller)``."""
    import concurrent.futures as cf
    import multiprocessing as mp

    if "fork" in mp.get_all_start_methods() and (os.cpu_count() or 1) > 1:
        pool = cf.ProcessPoolExecutor(1, mp_context=mp.get_context("fork"))
        fut = pool.submit(_run_counterfactual, raw, args)
        pool.shutdown(wait=False)
        return fut
    fut: cf.Future = cf.Future()
    fut.set_result(_run_counterfactual(raw, args))
    return fut


def _run_counterfactual(raw: dict[str, Any], args: tuple):
    sc = parse_scenario(raw)
    ctl = NullController(*args)
    res = simulate(sc, progress=False, controller=ctl)
    ctl.tally.T_trace = []
    return res.p_agg, ctl


def _scored(method: str, sc, sig: Signal, start: float, dur: float, res: SimResult, ctl: _Controller,
            p_cf: np.ndarray | None, cf_ctl: _Controller | None) -> RegulationResult:
    """Score every hour of the response against the counterfactual (or the estimate)."""
    from coordinator.score import performance_score, resample

    t1 = start + dur + SCORE_TAIL
    p10 = resample(res.t, res.p_agg, start, t1, SCORE_STEP)
    est10 = resample(np.asarray(ctl.est_t), np.asarray(ctl.est), start, t1, SCORE_STEP)
    # sample by sample: the counterfactual shares the regulated fleet's phases, hence most of its
    # 10-s ripple, which the difference cancels (its 5-min mean instead scores 0.03–0.15 lower)
    true10 = resample(res.t, p_cf, start, t1, SCORE_STEP) if p_cf is not None else est10
    r10 = resample(sig.t, sig.r, 0.0, dur, SCORE_STEP)
    per = int(round(HOUR / SCORE_STEP))
    tail = int(round(SCORE_TAIL / SCORE_STEP))
    n_hours = ctl.n_hours
    cap10 = np.repeat(np.asarray(ctl.caps), per)[:p10.size]
    cap10 = np.concatenate([cap10, np.full(p10.size - cap10.size, ctl.caps[-1])])
    safe = np.where(cap10 > 0, cap10, np.nan)
    resp = (p10 - true10) / safe
    resp_est = (p10 - est10) / safe
    hours = []
    for k in range(n_hours):
        a, b = k * per, min((k + 1) * per, r10.size)
        if b - a < 2:
            break
        sl = slice(a, min(b + tail, resp.size))
        cap = ctl.caps[k]
        sc_true = performance_score(r10[a:b], np.nan_to_num(resp[sl])) if cap > 0 else None
        sc_est = performance_score(r10[a:b], np.nan_to_num(resp_est[sl])) if cap > 0 else None
        base_true, base_est = float(true10[a:b].mean()), float(est10[a:b].mean())
        bias = base_est - base_true
        want = ctl.commitment.kW if ctl.commitment.kW is not None else ctl.commitment.frac * float(est10[a])
        hours.append({
            "hour": k, "start_s": a * SCORE_STEP, "composite": sc_true.composite if sc_true else 0.0,
            **({f"{key}": v for key, v in sc_true.as_dict().items() if key != "composite"} if sc_true else {}),
            "composite_vs_estimate": sc_est.composite if sc_est else 0.0,
            "baseline_true_kW": base_true, "baseline_est_kW": base_est,
            "baseline_error_pct_base": 100.0 * bias / base_true if base_true > 0 else float("nan"),
            "baseline_error_pct_capacity": 100.0 * bias / cap if cap > 0 else float("nan"),
            "baseline_rms_10s_pct_base": 100.0 * float(np.sqrt(np.mean((est10[a:b] - true10[a:b]) ** 2))) / base_true,
            "capacity_kW": cap, "capacity_wanted_kW": want,
            "offer_up_kW": ctl.offers[k][0], "offer_down_kW": ctl.offers[k][1],
            "saturated": bool(cap < want - 1e-9),
            "ambient_mean_C": float(np.mean(ctl.ambient[k * int(round(HOUR / sc.control_step)):
                                                        (k + 1) * int(round(HOUR / sc.control_step))])),
        })
    tal = ctl.tally
    free_sw = 2.0 * ctl.f_sum
    comp = [h["composite"] for h in hours]
    metrics = {
        "method": method, "signal": sig.label, "n": sc.n, "scenario": sc.name,
        "weather": None if sc.weather is None else {"file": sc.weather.file, "start": sc.weather.start or None},
        "scored_against": "counterfactual" if p_cf is not None else "estimate",
        "capacity_kW": ctl.caps[0], "capacity_frac": ctl.caps[0] / float(est10[0]), "baseline_kW": float(true10[:per].mean()),
        # a span's parts are the means over its hours (one hour: that hour's)
        **{k: float(np.mean([h.get(k, 0.0) for h in hours])) for k in ("accuracy", "delay", "precision",
                                                                       "mean_shift_s")},
        "passed": all(h.get("passed", False) for h in hours),
        **{k: int(sum(h.get(k, 0) for h in hours)) for k in ("n_windows", "n_low_variance")},
        "composite": float(np.mean(comp)), "composite_min": float(np.min(comp)), "hours_scored": len(hours),
        "composite_vs_estimate": float(np.mean([h["composite_vs_estimate"] for h in hours])),
        "baseline_error_pct_base_max": float(max(abs(h["baseline_error_pct_base"]) for h in hours)),
        "saturated_hours": [h["hour"] for h in hours if h["saturated"]],
        "rmse_pct": float(np.sqrt(np.nanmean((resp[:r10.size] - r10) ** 2)) * 100.0),
        "comfort_violation_tcl_min": float(tal.beyond_s.sum() / 60.0),
        "comfort_degree_min_mean": float(tal.degree_min.mean()),
        "comfort_worst_excursion_C": tal.worst,
        "comfort_envelope_C": sc.law_settings.guard_margin,
        "switchings_per_tcl_hour": tal.switches / sc.n / (dur / 3600.0),
        "switch_ratio": tal.switches / free_sw if free_sw > 0 else float("nan"),
        "lockouts": tal.lockouts if method != "setpoint" else None,
        "min_on_s": res.law.min_on if res.law else 0.0,
        "min_off_s": res.law.min_off if res.law else 0.0,
        "lockout_violations": tal.violations if method != "setpoint" else None,
        "shortest_on_s": tal.shortest[1] * sc.dt if tal.shortest[1] < 1 << 40 else None,
        "shortest_off_s": tal.shortest[0] * sc.dt if tal.shortest[0] < 1 << 40 else None,
        "guard_overrides": res.overrides,
        "flexibility_exhausted_ticks": tal.short_ticks,
        "counterfactual": None if cf_ctl is None else {
            "comfort_violation_tcl_min": float(cf_ctl.tally.beyond_s.sum() / 60.0),
            "switch_ratio": cf_ctl.tally.switches / free_sw if free_sw > 0 else float("nan"),
            "comfort_worst_excursion_C": cf_ctl.tally.worst},
        "hours": hours,
        "start_s": start, "duration_s": dur,
    }
    if len(hours) == 1:
        metrics["composite"] = hours[0]["composite"]
    return RegulationResult(method=method, signal=sig, sim=res, t=np.arange(resp.size) * SCORE_STEP,
                            response=np.nan_to_num(resp), target=r10, metrics=metrics, T_sample=np.array(tal.T_trace),
                            t_ticks=np.arange(len(tal.T_trace)) * sc.control_step, baseline_est=est10,
                            baseline_true=true10, capacity=cap10, ambient=np.asarray(ctl.ambient))


def load_raw(path: str | Path) -> dict[str, Any]:
    from .scenario import read_toml

    raw = read_toml(path)
    parse_scenario({**raw, "regulation": raw.get("regulation", {})})
    return raw


__all__ = ["METHODS", "REGULATION_DEFAULTS", "RegulationResult", "Signal", "SignalError", "ScenarioError",
           "parse_signal", "pjm_hours", "pjm_signal", "read_signal_csv", "regulate", "regulation_defaults"]
