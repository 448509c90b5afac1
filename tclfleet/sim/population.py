"""Population simulator: N TCLs under one law, ticked on the shared fleet clock.

Per control tick (``h = m dt``): the consensus frequency advances by eq. (10) (exact on the
complete graph, backward Euler on sparse graphs), the control schedule sets α / consensus /
phase lock, and the tick law of :mod:`edge_agent.law.tick` advances every TCL — event-driven by
default (compiled by numba for long runs, :mod:`tclfleet.sim.kernels`, with the same switching as
the numpy form), sample by sample with ``time.engine = "stepped"``. Aggregate power is kept at every
sample ``dt``; temperatures, phases and frequencies of a sample of TCLs at ``output_every``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from msgspec.structs import replace

from coordinator.slots import balanced_slots, horizon_slots  # noqa: F401  (balanced_slots re-exported for the simulator)
from edge_agent.law import (
    ComfortAccumulator,
    ImplicitConsensus,
    LawConfig,
    TCLParams,
    TCLState,
    complete_graph_step,
    da_tick,
    da_tick_events,
    hysteresis_tick,
    hysteresis_tick_events,
    kuramoto_tick,
    laplacian,
    natural_cycle,
    order_parameter,
    rc_from_cycle,
    set_duty,
    step_decay,
    time_constant,
)
from edge_agent.law.state import start_anchored_arcs
from tclbase import topology
from tclfleet import metrics as M

from .hysteresis_events import FreeThermostatChunks, chunk_ticks
from .scenario import Scenario, ScenarioError


@dataclass
class SimResult:
    """Everything a run produced (arrays are numpy)."""

    scenario: Scenario
    t: np.ndarray                 # sample times, s
    p_agg: np.ndarray             # aggregate power per sample, kW
    alpha: np.ndarray             # α in force per sample, rad
    tick_t: np.ndarray            # tick start times, s
    f_stats: np.ndarray           # per output row: mean, std, min, max of f (Hz), order parameter
    out_t: np.ndarray             # output times, s
    sample_ids: np.ndarray
    sample_T: np.ndarray          # (n_out, n_sample) °C
    sample_s: np.ndarray
    sample_theta: np.ndarray
    sample_f: np.ndarray
    params: TCLParams
    comfort: dict[str, float]
    overrides: int
    slots: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))  # phase slot k_i per TCL
    lockouts: int = 0             # control ticks in which the compressor protection held a switch
    law: LawConfig | None = None
    metrics: dict[str, Any] = field(default_factory=dict)


def initial_state(sc: Scenario, p: TCLParams, rng: np.random.Generator) -> tuple[TCLState, np.ndarray]:
    """The fleet's state at t = 0 and its phase slots (eq. (11)'s k_j), drawn from ``rng`` right
    after :func:`build_fleet` drew ``p`` from it: the one rule for both, so a caller that needs the
    slots before the run (the delay calculator of :mod:`tclfleet.sim.regulate`) gets the very
    permutation the run simulates."""
    n = sc.n
    T0 = rng.uniform(p.Tmin, p.Tmax) if sc.T0 == "band" else np.full(n, float(sc.T0))
    theta0 = rng.uniform(0, 2 * np.pi, n) if sc.phase0 == "random" else np.zeros(n)
    st = TCLState(T=T0, s=(rng.random(n) < p.d).astype(np.int8), theta=theta0, f=p.f_nat.copy())
    if sc.law_settings.arc_anchor == "start":   # regulation from t = 0: no arc move when the signal starts
        st.duty, st.arc = p.d.copy(), start_anchored_arcs(p.d)
    if sc.slots == "random":
        slots = rng.permutation(n)
    elif sc.slots == "balanced":
        D = layout_forecast(sc, p)
        slots = balanced_slots(layout_duty(sc, p)) if D is None else \
            horizon_slots(D, p.P, edges=sc.law_settings.arc_edges, seed=sc.seed)
    else:
        slots = np.arange(n)
    return st, slots


def layout_duty(sc: Scenario, p: TCLParams) -> np.ndarray:
    """The duties balanced slots are laid out for: each TCL's own, or — a weather-driven regulation
    run — the natural duty each forecasts for the regulation's start from its weather (a layout
    made two hours early for the duties of then would start the regulation already scrambled by
    the drift: the last hours of the shipped afternoon score 0.005–0.01 lower)."""
    if sc.weather is None or sc.regulation is None:
        return p.d
    from edge_agent.law.ambient import ambient_cycle

    clim = climate(sc, p)
    return ambient_cycle(p.R, p.C, p.P, clim.ambient(float(sc.regulation.start)), p.Ts, p.delta,
                         clim.Ta_lo, clim.Ta_hi)[1]


FORECAST_STEP_S = 1800.0   # the duty forecast a weather-driven layout is balanced over: every half hour


def layout_forecast(sc: Scenario, p: TCLParams) -> np.ndarray | None:
    """A weather-driven regulation run's duty forecast (T, N): each TCL's natural duty at its own
    ambient every :data:`FORECAST_STEP_S` over the regulation, from its start (the weather file is
    the forecast; a real fleet's comes from its weather service). None otherwise. Balanced slots
    are then laid out to stay balanced over it (:func:`coordinator.slots.horizon_slots`: at N =
    1,000 the Miami afternoon's last hours score 0.97-0.98 instead of 0.93)."""
    if sc.weather is None or sc.regulation is None:
        return None
    from edge_agent.law.ambient import ambient_cycle

    clim = climate(sc, p)
    t0 = float(sc.regulation.start)
    ts = t0 + np.arange(0.0, float(sc.regulation.duration) + 1e-9, FORECAST_STEP_S)
    return np.array([ambient_cycle(p.R, p.C, p.P, clim.ambient(t), p.Ts, p.delta, clim.Ta_lo, clim.Ta_hi)[1]
                     for t in ts])


def build_fleet(sc: Scenario, rng: np.random.Generator) -> TCLParams:
    """Draw per-TCL parameters; derive (R, C) from (f, d) or (f, d) from (R, C), eq. (1)."""
    n = sc.n
    P = sc.params["P"].sample(rng, n)
    Ts = sc.params["Ts"].sample(rng, n)
    delta = sc.params["delta"].sample(rng, n)
    Ta = sc.params["Ta"].sample(rng, n)
    if "R" in sc.params:
        R = sc.params["R"].sample(rng, n)
        C = sc.params["C"].sample(rng, n)
        try:
            f, d = natural_cycle(R, C, P, Ta, Ts, delta)
        except ValueError as e:
            raise ScenarioError("fleet.R", sc.source.get("fleet", {}).get("R"), str(e)) from None
    else:
        f = sc.params["f"].sample(rng, n)
        d = sc.params["d"].sample(rng, n)
        R, C = rc_from_cycle(f, d, P, Ta, Ts, delta)
    p = TCLParams(P=P, R=R, C=C, Ta=Ta, Ts=Ts, delta=delta, d=d, f_nat=f)
    clim = climate(sc, p)
    if clim is not None:    # (f, d) above are the design point at fleet.Ta; the run starts in its weather
        clim.step(p, 0.0)
    return p


def climate(sc: Scenario, p: TCLParams):
    """The scenario's :class:`~.climate.Climate` over the fleet ``p`` (None: constant ambient)."""
    if sc.weather is None:
        return None
    from .climate import Climate
    return Climate.for_fleet(sc.weather, sc.weather_dir, p, sc.seed, sc.duration)


def law_config(sc: Scenario, p: TCLParams | None = None) -> LawConfig:
    """The scenario's law, its ``"auto"`` lock-outs resolved over the fleet ``p`` (its shortest
    natural run, :func:`edge_agent.law.auto_lockout_s`; the hysteresis and Kuramoto baselines and a
    call without ``p`` run without lock-out)."""
    law = sc.law_settings
    if p is not None and sc.law == "da":
        return law.resolved(p.d, p.f_nat).validate()
    return replace(law, min_on=0.0 if law.min_on == "auto" else law.min_on,
                    min_off=0.0 if law.min_off == "auto" else law.min_off).validate()


def _check_event_engine(sc: Scenario, p: TCLParams, cfg: LawConfig, clim=None) -> str:
    """The event engine needs at most one switch per TCL per tick; else fall back to stepping.
    Under weather the natural cycles move: the bound holds for their extremes over the run."""
    if sc.engine != "events" or sc.law == "kuramoto":
        return "stepped"
    dlo, dhi, fmax = (p.d, p.d, float(p.f_nat.max())) if clim is None else clim.duty_extremes(p, sc.duration)
    if sc.law == "da":
        if cfg.lockout and min(cfg.min_on, cfg.min_off) < cfg.h:
            return "stepped"   # a lock-out shorter than a tick may allow two switches in it
        # regulated duties reach 0.1 beyond the own duty at most (flexibility is a few per cent)
        dd = 0.1 if sc.regulation is not None else 0.0
        shortest = np.min(np.minimum(dlo - dd, 1 - dhi - dd) / (fmax * cfg.cycle_factor * (1 + cfg.max_rate_dev)))
    else:
        shortest = _shortest_run(p, dlo, dhi, fmax)
    return "events" if cfg.h < 0.9 * shortest else "stepped"


def _shortest_run(p: TCLParams, dlo=None, dhi=None, fmax=None) -> float:
    """A lower bound of every natural ON and OFF run of the fleet, s (its own duties and frequencies)."""
    dlo = p.d if dlo is None else dlo
    dhi = p.d if dhi is None else dhi
    fmax = float(p.f_nat.max()) if fmax is None else fmax
    return float(np.min(np.minimum(dlo, 1 - dhi) / fmax))


def simulate(sc: Scenario, progress: bool = True, controller=None) -> SimResult:
    """Run a scenario and return its :class:`SimResult` (no files written).

    ``controller`` (optional) is called at the start of every control tick as
    ``controller(t, p, st, cfg, alpha) -> alpha``, after consensus and before the law: it may set
    the duty channel (:func:`edge_agent.law.set_duty`), move set points (``p.Tmin``/``p.Tmax``)
    or return another α — how :mod:`tclfleet.sim.regulate` drives regulation and its baselines.
    """
    rng = np.random.default_rng(sc.seed)
    p = build_fleet(sc, rng)
    cfg = law_config(sc, p)
    n, m, h = sc.n, cfg.samples_per_tick, cfg.h
    n_ticks = int(round(sc.duration / h))
    st, slots = initial_state(sc, p, rng)
    omega = None
    if sc.law == "kuramoto":
        omega = sc.omega.sample(rng, n)  # type: ignore[union-attr]

    implicit = None
    if sc.law == "da" and sc.topology != "complete" and sc.W > 0:
        edges = topology.make(sc.topology, n, seed=sc.seed, k=int(sc.topo_opts["k"]),
                              chords=int(sc.topo_opts["chords"]), p=sc.topo_opts["p"])
        implicit = ImplicitConsensus(laplacian(n, edges), sc.W, h)

    clim = climate(sc, p)
    engine = _check_event_engine(sc, p, cfg, clim)
    clock_anchor = clock_anchor_s(sc) if cfg.phase_clock == "integrated" else 0.0
    decay = step_decay(cfg.dt, p.R, p.C)
    log_decay = -cfg.dt / time_constant(p.R, p.C)
    decay_m = np.exp(m * log_decay)
    kern = _event_kernels(engine, p, cfg, slots, log_decay, decay_m, n * n_ticks)

    out_every = int(round(sc.output_every / h))
    n_out = n_ticks // out_every + 1
    ns = sc.sample_tcls
    sample_ids = np.sort(rng.choice(n, ns, replace=False)) if ns else np.zeros(0, dtype=int)
    p_agg = np.empty(n_ticks * m)
    alpha_s = np.empty(n_ticks * m)
    out_t = np.empty(n_out)
    f_stats = np.empty((n_out, 5))
    sT, sS, sTh, sF = (np.empty((n_out, ns)) for _ in range(4))
    comfort = ComfortAccumulator(n)
    # with the compiled kernels, what else touches every TCL each tick runs over their blocks and
    # threads too (the same bits: tclfleet.sim.kernel_run)
    comfort_add = comfort.add if kern is None else (lambda *a: kern.comfort(comfort, *a))
    consensus = complete_graph_step if kern is None else kern.consensus
    order_r = order_parameter if kern is None else kern.order_parameter

    def record(row: int, t: float) -> None:
        out_t[row] = t
        f_stats[row] = (st.f.mean(), st.f.std(), st.f.min(), st.f.max(), order_r(st.theta))
        sT[row], sS[row], sTh[row], sF[row] = (st.T[sample_ids], st.s[sample_ids],
                                               st.theta[sample_ids], st.f[sample_ids])

    sched = sc.schedule
    si = 0
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=n_ticks, desc=f"simulate {sc.name}", unit="tick", mininterval=0.5,
                   disable=None, leave=False)
    row = 0
    # a free thermostat fleet nothing else moves runs several ticks a pass (numpy event engine)
    chunk = (chunk_ticks(out_every, h, _shortest_run(p)) if engine == "events" and kern is None
             and sc.law == "hysteresis" and controller is None and clim is None else 1)
    chunks = FreeThermostatChunks(p, m, log_decay) if chunk > 1 else None
    for c0 in range(0, n_ticks if chunk > 1 else 0, chunk):
        k = min(chunk, n_ticks - c0)
        if c0 % out_every == 0:
            record(row, c0 * h)
            row += 1
        p_agg[c0 * m:(c0 + k) * m], T_starts = chunks.advance(st, k)
        comfort.add_many(T_starts, p.Tmin, p.Tmax, h)
        for tick in range(c0, c0 + k):
            while si + 1 < len(sched) and sched[si + 1].t <= tick * h + 1e-9:
                si += 1
            alpha_s[tick * m:(tick + 1) * m] = sched[si].alpha
        if bar is not None:
            bar.update(k)
    for tick in range(n_ticks if chunk == 1 else 0):
        t = tick * h
        while si + 1 < len(sched) and sched[si + 1].t <= t + 1e-9:
            si += 1
        phase = sched[si]
        if clim is not None and tick:
            df = clim.step(p, t)        # the ambient at the tick's start, held over it (eq. (1) exact)
            if sc.law == "da" and phase.consensus:
                st.f = st.f + df        # dynamic average consensus: Σ f follows Σ f_nat(t)
            if controller is None and st.duty is not None:
                set_duty(p, st, None, cfg)   # a start-anchored duty channel follows the moving d
        comfort_add(st.T, p.Tmin, p.Tmax, h)
        if tick % out_every == 0:
            record(row, t)
            row += 1
        sl = slice(tick * m, (tick + 1) * m)
        alpha_s[sl] = phase.alpha
        if sc.law == "da":
            if not phase.consensus:
                st.f = p.f_nat.copy()
            elif sc.W > 0:
                st.f = consensus(st.f, sc.W, h) if implicit is None else implicit.step(st.f)
            lock = phase.lock
            cfg_t = cfg if lock else _free(cfg)
            if t < clock_anchor:      # the integrated clock starts at the anchor (clock_anchor_s)
                cfg_t = replace(cfg_t, phase_clock="time")
            alpha = phase.alpha if controller is None else controller(t, p, st, cfg_t, phase.alpha)
            alpha_s[sl] = alpha
            if kern is not None:
                kern.da(st, t, alpha, cfg_t, out=p_agg[sl])
            elif engine == "events":
                p_agg[sl] = da_tick_events(p, st, t, slots, alpha, cfg_t, log_decay, decay_m)
            else:
                p_agg[sl] = da_tick(p, st, t, slots, alpha, cfg_t, decay).astype(float) @ p.P
        elif sc.law == "hysteresis":
            if controller is not None:
                controller(t, p, st, cfg, phase.alpha)
            if kern is not None:
                kern.hysteresis(st, out=p_agg[sl])
            elif engine == "events":
                p_agg[sl] = hysteresis_tick_events(p, st, cfg, log_decay, decay_m)
            else:
                p_agg[sl] = hysteresis_tick(p, st, cfg, decay).astype(float) @ p.P
        else:
            p_agg[sl] = kuramoto_tick(p, st, omega, sc.K, phase.alpha, cfg, decay).astype(float) @ p.P
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    if row < n_out:
        record(row, n_ticks * h)
        row += 1
    res = SimResult(scenario=sc, t=np.arange(n_ticks * m) * cfg.dt, p_agg=p_agg, alpha=alpha_s,
                    tick_t=np.arange(n_ticks) * h, f_stats=f_stats[:row], out_t=out_t[:row],
                    sample_ids=sample_ids, sample_T=sT[:row], sample_s=sS[:row], sample_theta=sTh[:row],
                    sample_f=sF[:row], params=p, comfort=comfort.summary(), overrides=int(st.overrides.sum()),
                    slots=slots, lockouts=int(st.lockouts.sum()), law=cfg)
    res.metrics = summarise(res, engine)
    res.metrics["events_kernel"] = "numba" if kern is not None else "numpy" if engine == "events" else None
    return res


def _event_kernels(engine: str, p: TCLParams, cfg: LawConfig, slots: np.ndarray, log_decay: np.ndarray,
                   decay_m: np.ndarray, tcl_ticks: int):
    """The compiled event ticks (:mod:`tclfleet.sim.kernels`) when the event engine runs, numba is
    installed and the run is long enough to pay for loading them (:func:`kernels.worth_it`);
    ``None``: the numpy event engine of :mod:`edge_agent.law.tick` (same switching)."""
    from . import kernels

    if engine != "events" or not kernels.worth_it(tcl_ticks):
        return None
    from .kernel_run import EventKernels

    return EventKernels(p, cfg, slots, log_decay, decay_m)


def clock_anchor_s(sc: Scenario) -> float:
    """When the integrated slot-phase clock (``phase_clock = "integrated"``) starts, s: the
    regulation's start, else the start of the steady state — the consensus has converged by then,
    so every TCL anchors its clock on the same ``2π f t`` (eq. (11)); before it, the law runs on
    that clock as written."""
    return float(sc.regulation.start) if sc.regulation is not None else float(sc.steady_after)


def _free(cfg: LawConfig) -> LawConfig:
    """The law with the phase lock off: each TCL free-runs at its own frequency."""
    return replace(cfg, phase_mode="locked", lock_gain=0.0)


def summarise(res: SimResult, engine: str) -> dict[str, Any]:
    """Metrics of a run: steady-state mean/RMS power and fluctuation, eq. (12) RMSE, comfort."""
    sc, p = res.scenario, res.params
    steady = res.t >= sc.steady_after
    ps = res.p_agg[steady]
    target = float(p.P @ p.d)  # Σ P d: the mean an ideal fleet draws whatever α is
    last = res.f_stats[-1]
    return {
        "scenario": sc.name,
        "n": sc.n,
        "law": sc.law,
        "engine": engine,
        "seed": sc.seed,
        "p_mean_kW": float(ps.mean()),
        "p_rms_kW": M.rms(ps),
        "p_target_kW": target,
        "fluctuation_pct": M.fluctuation_pct(ps),
        "std_pct": float(ps.std() / ps.mean() * 100),
        "rmse_pct_total": M.rmse_pct(np.full(res.p_agg.size, target), res.p_agg, target),
        "rmse_pct_steady": M.rmse_pct(np.full(ps.size, target), ps, target),
        "relative_error_pct_steady": M.relative_error_pct(np.full(ps.size, target), ps),
        "f_mean_Hz": float(last[0]),
        "f_spread_rel": float((last[3] - last[2]) / last[0]),
        "order_parameter_final": float(last[4]),
        "comfort": res.comfort,
        "guard_overrides": res.overrides,
        "lockouts": res.lockouts,
        "min_on_s": res.law.min_on if res.law else 0.0,
        "min_off_s": res.law.min_off if res.law else 0.0,
        "steady_after_s": sc.steady_after,
        "duration_s": sc.duration,
    }
