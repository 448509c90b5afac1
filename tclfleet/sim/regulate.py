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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from coordinator.regsignal import Signal, SignalError, parse_signal, pjm_hours, pjm_signal, read_signal_csv
from edge_agent.law import allocate, regulation_state, set_duty
from edge_agent.law.comfort import excursion
from edge_agent.law.regulation import fill_level
from tclbase.schema.law import REGULATION_SETTINGS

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
SCORE_TAIL = 300.0     # response kept past the hour so that every window can search every shift


# ---------------------------------------------------------------------------------------------- hosts
@dataclass
class Tally:
    """What a controller saw at every control tick of the signal: comfort and switchings."""

    n: int
    h: float
    margin: float
    beyond_s: np.ndarray = field(default=None)  # type: ignore[assignment]
    degree_min: np.ndarray = field(default=None)  # type: ignore[assignment]
    worst: float = 0.0
    switches: int = 0
    ticks: int = 0
    rho_max: float = 0.0
    short_ticks: int = 0
    last_s: np.ndarray | None = None
    last_held: np.ndarray | None = None
    violations: int = 0
    lockouts0: int | None = None
    lockouts: int = 0
    shortest: list[int] = field(default_factory=lambda: [1 << 40, 1 << 40])   # OFF, ON runs, samples
    T_trace: list[np.ndarray] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.beyond_s = np.zeros(self.n)
        self.degree_min = np.zeros(self.n)

    def runs(self, s: np.ndarray, held: np.ndarray, m: int, min_samples: tuple[int, int]) -> None:
        """Check the runs that ended in the last tick against the lock-out (from the law's own
        ``held`` counters: a run ended at sample ``m − held`` of the tick, after ``held_before + m − held``
        samples). The lock-out is at least a tick, so a TCL switches at most once per tick."""
        if self.last_s is not None and self.last_held is not None:
            ended = np.nonzero(s != self.last_s)[0]
            if ended.size:
                length = self.last_held[ended] + m - held[ended]
                left = self.last_s[ended]          # the state the run was in
                need = np.where(left == 1, min_samples[0], min_samples[1])
                fresh = self.last_held[ended] < 1 << 39   # runs that started inside the record
                self.violations += int(np.count_nonzero((length < need) & fresh))
                for state in (0, 1):
                    sel = fresh & (left == state)
                    if sel.any():
                        self.shortest[state] = min(self.shortest[state], int(length[sel].min()))
        self.last_held = held.copy()

    def add(self, T: np.ndarray, s: np.ndarray, Tmin: np.ndarray, Tmax: np.ndarray, sample: np.ndarray) -> None:
        e = excursion(T, Tmin, Tmax)
        self.beyond_s += (e > self.margin + 1e-9) * self.h
        self.degree_min += e * (self.h / 60.0)
        self.worst = max(self.worst, float(e.max(initial=0.0)))
        if self.last_s is not None:
            self.switches += int(np.count_nonzero(s != self.last_s))
        self.last_s = s.copy()
        self.ticks += 1
        self.T_trace.append(T[sample].copy())


class _Controller:
    """Called by :func:`simulate` at each tick; acts during ``[start, start + duration)``."""

    def __init__(self, sig: Signal, start: float, capacity: float, baseline: float, n: int, h: float,
                 margin: float, sample: np.ndarray) -> None:
        self.sig, self.start, self.cap, self.base = sig, start, capacity, baseline
        self.end = start + sig.duration + SCORE_TAIL
        self.tally = Tally(n, h, margin)
        self.sample = sample
        self.Tmin0 = self.Tmax0 = None

    def r(self, t: float) -> float:
        return float(self.sig.at(t - self.start)) if self.start <= t < self.start + self.sig.duration else 0.0

    def observe(self, t: float, p, st, cfg=None) -> None:
        if self.start <= t < self.start + self.sig.duration:
            if self.Tmin0 is None:
                self.Tmin0, self.Tmax0 = p.Tmin.copy(), p.Tmax.copy()
            if cfg is not None and cfg.lockout:
                self.tally.runs(st.s, st.held, cfg.samples_per_tick, cfg.lockout_samples())
                total = int(st.lockouts.sum())
                if self.tally.lockouts0 is None:
                    self.tally.lockouts0 = total
                self.tally.lockouts = total - self.tally.lockouts0
            self.tally.add(st.T, st.s, self.Tmin0, self.Tmax0, self.sample)


class DutyController(_Controller):
    """tclfleet regulation: a common duty offset where flexibility allows (exact fleet totals)."""

    fill = True

    def __call__(self, t: float, p, st, cfg, alpha: float) -> float:
        self.observe(t, p, st, cfg)
        if not self.start <= t < self.end:
            set_duty(p, st, None, cfg)
            return alpha
        up, down, _ = regulation_state(p, st, cfg)
        req = self.r(t) * self.cap
        if self.fill:
            lam = fill_level(abs(req), p.P, up if req >= 0 else down)
            dd = np.sign(req) * np.minimum(lam, up if req >= 0 else down)
            rho = 1.0 if abs(req) >= float(p.P @ (up if req >= 0 else down)) else 0.0
        else:
            dd, rho = allocate(req, float(p.P @ up), float(p.P @ down), up, down)
        if t < self.start + self.sig.duration:
            self.tally.rho_max = max(self.tally.rho_max, rho)
            self.tally.short_ticks += int(rho >= 1.0 and req != 0.0 and abs(req) > float(p.P @ (up if req > 0 else down)))
        set_duty(p, st, dd, cfg)
        return alpha


class AlphaController(_Controller):
    """The paper's α load following: the delay calculator's α for P_ref = Σ P d + capacity · r̄."""

    def __init__(self, *a, calc, window: float, alpha0: float, **kw) -> None:
        super().__init__(*a, **kw)
        self.calc, self.window, self.alpha = calc, window, alpha0
        self.next = self.start
        self.lo, self.hi = calc.reachable()

    def __call__(self, t: float, p, st, cfg, alpha: float) -> float:
        self.observe(t, p, st, cfg)
        if not self.start <= t < self.end:
            return alpha
        if t >= self.next - 1e-9:
            ts = t - self.start + np.arange(0.0, self.window, 2.0)
            req = self.base + self.cap * float(np.mean(self.sig.at(ts)))
            pn = float(np.clip((self.calc.rms0 - req) / self.calc.rms0 * 100.0, self.lo, self.hi))
            self.alpha = self.calc.alpha_for(pn, tol=1e-8, clip=True)
            self.next = t + self.window
        return self.alpha


class SetpointController(_Controller):
    """Broadcast set-point offset to plain thermostats: ``ΔTs = −r · capacity / Σ (1/R)``."""

    def __call__(self, t: float, p, st, cfg, alpha: float) -> float:
        self.observe(t, p, st)
        if self.Tmin0 is None:
            self.Tmin0, self.Tmax0 = p.Tmin.copy(), p.Tmax.copy()
        shift = 0.0
        if self.start <= t < self.end:
            shift = -self.r(t) * self.cap / float(np.sum(1.0 / p.R))
        p.Tmin = self.Tmin0 + shift
        p.Tmax = self.Tmax0 + shift
        return alpha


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
             capacity_frac: float | None = None) -> RegulationResult:
    """Run one regulation hour on the simulator (module docstring); returns the scored result.
    Regulation settings the scenario leaves unset take :data:`REGULATION_DEFAULTS` (logged at INFO;
    ``tclfleet regulate`` prints the line)."""
    from coordinator.score import performance_score, resample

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

    from .population import build_fleet
    fleet_rng = np.random.default_rng(sc.seed)       # as simulate() draws the fleet, then its start
    p = build_fleet(sc, fleet_rng)
    baseline = float(p.P @ p.d)
    # an explicit fraction (the caller's) wins over the scenario's kW, which wins over its fraction
    cap = capacity_frac * baseline if capacity_frac is not None else \
        reg.capacity_kW if reg.capacity_kW is not None else reg.capacity * baseline
    rng = np.random.default_rng(sc.seed + 7)
    sample = np.sort(rng.choice(sc.n, min(12, sc.n), replace=False))
    args = (sig, start, cap, baseline, sc.n, sc.control_step, sc.law_settings.guard_margin, sample)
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
    res = simulate(sc, progress=progress, controller=ctl)
    if not np.allclose(res.params.d, p.d):
        raise AssertionError("controller and simulated fleet differ")
    resp_t0 = start
    p10 = resample(res.t, res.p_agg, resp_t0, resp_t0 + dur + SCORE_TAIL, SCORE_STEP)
    r10 = resample(sig.t, sig.r, 0.0, dur, SCORE_STEP)
    resp = (p10 - baseline) / cap
    score = performance_score(r10, resp)
    n_hour = r10.size
    err = resp[:n_hour] - r10
    tal = ctl.tally
    free_sw = 2.0 * float(np.sum(p.f_nat)) * dur
    metrics = {
        "method": method, "signal": sig.label, "n": sc.n, "scenario": sc.name,
        "capacity_kW": cap, "capacity_frac": cap / baseline, "baseline_kW": baseline,
        **score.as_dict(),
        "rmse_pct": float(np.sqrt(np.mean(err ** 2)) * 100.0),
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
        "start_s": start, "duration_s": dur,
    }
    return RegulationResult(method=method, signal=sig, sim=res, t=np.arange(resp.size) * SCORE_STEP, response=resp,
                            target=r10, metrics=metrics, T_sample=np.array(tal.T_trace),
                            t_ticks=np.arange(len(tal.T_trace)) * sc.control_step)


def load_raw(path: str | Path) -> dict[str, Any]:
    from .scenario import read_toml

    raw = read_toml(path)
    parse_scenario({**raw, "regulation": raw.get("regulation", {})})
    return raw


__all__ = ["METHODS", "REGULATION_DEFAULTS", "RegulationResult", "Signal", "SignalError", "ScenarioError",
           "parse_signal", "pjm_hours", "pjm_signal", "read_signal_csv", "regulate", "regulation_defaults"]
