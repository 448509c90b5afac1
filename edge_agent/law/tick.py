"""One control tick of a TCL's law — the single definition run by every host.

A *tick* is the control period ``h = m · dt``: at its start the comfort guard and the phase
lock are evaluated (and, outside this module, the consensus frequency is updated); then the
switch is sampled ``m`` times, every ``dt`` seconds, and the temperature is advanced exactly
(eq. (1)) with the switch held between samples. Within the tick the phase is
``θ_j = θ + j · (ω dt)`` — written exactly like this in the agent and in the C++ core, so the
three hosts produce the same switching sequence (golden vectors in ``tests/golden``).

Two implementations of the same tick:

* :func:`da_tick` / :func:`hysteresis_tick` step sample by sample (the reference, used by the
  agent and the golden vectors);
* :func:`da_tick_events` / :func:`hysteresis_tick_events` jump straight to each TCL's switching
  sample — analytic for eq. (11), where the phase is linear within a tick — and return the
  aggregate power directly. They cost O(N) per tick instead of O(m N); the population simulator
  uses them, and tests prove them equal to the reference.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from tclbase.schema.law import LawConfig

from .comfort import GUARD_FREE, apply_guard, guard_update
from .state import TCLParams, TCLState, duty_and_phase
from .switching import TWO_PI, kuramoto_rate, locked_phase_rate, phase_switch, slot_phase
from .thermal import step_decay


def _tick_start(p: TCLParams, st: TCLState, t: float, k: NDArray, alpha: float,
                cfg: LawConfig) -> NDArray[np.float64]:
    """Guard update and phase-rate choice at the start of a tick; returns ``ω dt`` (rad)."""
    if cfg.guard:
        st.guard, engaged = guard_update(st.T, st.guard, p.Tmin, p.Tmax, cfg.guard_margin)
        st.overrides += engaged
    else:
        st.guard[:] = GUARD_FREE
    # the fleet may cycle faster than its consensus frequency (regulation: a smaller swing inside
    # the deadband leaves room to shift the orbit); 1.0 is eq. (11) as written
    f = st.f if cfg.cycle_factor == 1.0 else st.f * cfg.cycle_factor
    clock = phase_clock(st, f, t, cfg)
    if cfg.phase_mode == "absolute":
        st.theta = (slot_phase(f, t, k, alpha) if clock is None else clock + alpha * np.asarray(k, dtype=float)) % TWO_PI
        omega = TWO_PI * f
    else:
        omega = locked_phase_rate(st.theta, f, t, k, alpha, cfg.lock_gain, cfg.max_rate_dev, clock)
    if clock is not None:
        st.clock = _advance_phase(clock, TWO_PI * f * cfg.h)
    return omega * cfg.dt


def phase_clock(st: TCLState, f: NDArray, t: float, cfg: LawConfig) -> NDArray | None:
    """The slot phase's clock for this tick, rad (``None``: ``2π f t``, eq. (11) as written).

    ``cfg.phase_clock = "integrated"``: ``2π ∫ f dt``, advanced by the caller over each tick; the
    first such tick anchors it at ``2π f t mod 2π``, so switching clocks moves no phase. Eq. (11)'s
    ``2π f t`` is that integral only while ``f`` is constant: a consensus frequency that follows
    the weather (``edge_agent.law.ambient``) would move every target by ``2π t Δf`` — at
    ``t ~ 10⁴ s`` a fraction of a per cent of ``f`` is a whole slot, and the lock could not follow."""
    if cfg.phase_clock != "integrated":
        st.clock = None
        return None
    if st.clock is None:
        st.clock = (TWO_PI * f * t) % TWO_PI
    return st.clock


def da_tick(p: TCLParams, st: TCLState, t: float, k: NDArray, alpha: float, cfg: LawConfig,
            decay: NDArray[np.float64] | None = None) -> NDArray[np.int8]:
    """Reference tick of the distributed-averaging law, eq. (11), sample by sample.

    Parameters
    ----------
    p, st : TCLParams, TCLState
        Parameters and state (``st`` is updated in place; ``st.f`` is the consensus frequency
        for this tick, set by the caller from eq. (10) or the gossip layer; ``st.duty`` the duty
        channel, see :func:`set_duty`).
    t : float
        Fleet clock at the start of the tick, s.
    k : array_like of int
        Phase slots; ``alpha`` the phase separation, rad.
    cfg : LawConfig
    decay : array, optional
        ``exp(-dt/tau)`` (precomputed by callers that tick repeatedly).

    Returns
    -------
    numpy.ndarray of int8, shape ``(m, N)``
        Switch state at each sample of the tick. The compressor protection (``cfg.min_on``,
        ``cfg.min_off``) holds the switch in a state younger than its minimum, whatever the law
        or the guard ask; each tick in which it did so counts one in ``st.lockouts``.
    """
    if decay is None:
        decay = step_decay(cfg.dt, p.R, p.C)
    inc = _tick_start(p, st, t, np.asarray(k), alpha, cfg)
    duty, s0, th = duty_and_phase(p, st)
    m = cfg.samples_per_tick
    out = np.empty((m, p.n), dtype=np.int8)
    T = st.T
    cur, held = st.s, st.held
    if cfg.lockout:
        on_min, off_min = cfg.lockout_samples()
        need = np.where(cur == 1, on_min, off_min)
        blocked = np.zeros(p.n, dtype=bool)
    for j in range(m):
        s = apply_guard(phase_switch(th + j * inc, s0), st.guard)
        if cfg.lockout:
            stop = (s != cur) & (held < need)
            blocked |= stop
            s = np.where(stop, cur, s).astype(np.int8)
        switched = s != cur
        held = np.where(switched, 1, held + 1)
        if cfg.lockout:
            need = np.where(switched, np.where(s == 1, on_min, off_min), need)
        cur = s
        out[j] = s
        Teq = np.where(s == 1, p.Teq_on, p.Ta)
        T = Teq + (T - Teq) * decay
    st.T = T
    st.s = out[-1].copy()
    st.held = held
    if cfg.lockout:
        st.lockouts += blocked
    st.theta = _advance_phase(st.theta, m * inc)
    return out


def _on_arc_coordinate(theta: NDArray, d: NDArray) -> NDArray:
    """Phase measured from the start of the ON arc ``π/2 − π d``, in [0, 2π) (``theta`` in [0, 2π)).

    ``theta`` is in [0, 2π) and the arc start in (−π/2, π/2), so one conditional shift replaces
    a (much slower) floating-point modulo.
    """
    phi = theta - (0.5 * np.pi - np.pi * d)
    return np.where(phi < 0, phi + TWO_PI, np.where(phi >= TWO_PI, phi - TWO_PI, phi))


def _advance_phase(theta: NDArray, total: NDArray) -> NDArray:
    """``(theta + total) mod 2π``; a single subtraction (exact, by Sterbenz) when it suffices."""
    x = theta + total
    if np.all(total < TWO_PI):
        return np.where(x >= TWO_PI, x - TWO_PI, x)
    return x % TWO_PI


def _two_segment_temperature(T, s_a, s_b, j, m, p: TCLParams, log_decay):
    """Exact temperature after ``j`` samples at ``s_a`` then ``m − j`` at ``s_b``."""
    Ta_ = np.where(s_a == 1, p.Teq_on, p.Ta)
    Tb_ = np.where(s_b == 1, p.Teq_on, p.Ta)
    mid = Ta_ + (T - Ta_) * np.exp(j * log_decay)
    return Tb_ + (mid - Tb_) * np.exp((m - j) * log_decay)


def da_tick_events(p: TCLParams, st: TCLState, t: float, k: NDArray, alpha: float, cfg: LawConfig,
                   log_decay: NDArray[np.float64], decay_m: NDArray[np.float64]) -> NDArray[np.float64]:
    """Event-driven tick of the DA law: same result as :func:`da_tick`, O(N) work.

    Within a tick the phase is linear, so each TCL's next switching sample is found in closed
    form (then confirmed by evaluating eq. (11) at that sample and the one before, which makes
    the result equal to the reference's sample-by-sample evaluation, rounding included).
    Requires at most one switch of the law per TCL per tick: ``h (1 + ρ) f < min(d', 1 − d')``,
    and a lock-out that is either off or at least one tick long (then the switch itself happens
    at most once per tick, at the later of the law's sample and the end of the lock-out).

    Parameters
    ----------
    log_decay : array
        ``-dt / tau`` per TCL.
    decay_m : array
        ``exp(-m dt / tau)`` per TCL.

    Returns
    -------
    numpy.ndarray, shape ``(m,)``
        Aggregate power at each sample of the tick, kW (eq. (2) with η = 1).
    """
    inc = _tick_start(p, st, t, np.asarray(k), alpha, cfg)
    duty, s0, th = duty_and_phase(p, st)
    m = cfg.samples_per_tick
    guarded = bool(st.guard.any())
    s_law = phase_switch(th, s0)
    s_first = apply_guard(s_law, st.guard) if guarded else s_law
    phi = _on_arc_coordinate(th, duty)
    on = s_first == 1
    # samples until the phase leaves the ON arc / reaches its start again
    with np.errstate(divide="ignore", invalid="ignore"):
        dist = np.where(on, TWO_PI * duty - phi, TWO_PI - phi)
        x = dist / inc
        jstar = np.where(on, np.floor(x) + 1, np.ceil(x))
    np.clip(jstar, 1, m + 1, out=jstar)
    if guarded:
        jstar[st.guard != GUARD_FREE] = m + 1  # a guarded TCL holds its forced state all tick
    jstar = jstar.astype(np.int64)
    cand = np.nonzero(jstar <= m)[0]
    if cand.size:
        # confirm against the exact sample-wise definition (at most one sample off from rounding)
        jc = jstar[cand]
        th_c, inc_c, s0c, sf = th[cand], inc[cand], s0[cand], s_first[cand]
        before = phase_switch(th_c + (jc - 1) * inc_c, s0c)
        at = phase_switch(th_c + jc * inc_c, s0c)
        jc = np.where(before != sf, jc - 1, np.where(at == sf, jc + 1, jc))
        jstar[cand] = jc
    if cfg.lockout:
        return _locked_out_events(p, st, cfg, s_first, jstar, inc, log_decay, decay_m)
    change = np.nonzero((jstar >= 1) & (jstar < m))[0]
    power = _switch_once(p, st, m, s_first, np.where(s_first == 1, p.Teq_on, p.Ta), jstar, change, log_decay,
                         decay_m)
    st.theta = _advance_phase(st.theta, m * inc)
    return power


def _switch_once(p: TCLParams, st: TCLState, m: int, s_first: NDArray, Teq: NDArray, jstar: NDArray,
                 change: NDArray, log_decay: NDArray, decay_m: NDArray) -> NDArray[np.float64]:
    """The tick of the event-driven paths once the switch times are known: every TCL starts it in
    ``s_first`` (whose equilibrium temperature is ``Teq``) and those in ``change`` switch once, at
    sample ``jstar``. Updates ``st.T``, ``st.s``, ``st.held``; returns the aggregate power, ``(m,)``."""
    power = np.full(m, float(p.P @ s_first))
    s_last = s_first.copy()
    if change.size:
        s_last[change] = 1 - s_first[change]
        delta_p = np.bincount(jstar[change], weights=p.P[change] * (s_last[change] - s_first[change]),
                              minlength=m)[:m]
        power += np.cumsum(delta_p)
    # temperature: one exact segment for most TCLs, two for those that switched
    T = Teq + (st.T - Teq) * decay_m
    if change.size:
        T[change] = _two_segment_temperature(st.T[change], s_first[change], s_last[change],
                                             jstar[change], m, _Sub(p, change), log_decay[change])
    held = np.where(s_first != st.s, m, st.held + m)
    held[change] = m - jstar[change]
    st.T, st.s, st.held = T, s_last, held
    return power


def _locked_out_events(p: TCLParams, st: TCLState, cfg: LawConfig, law0: NDArray, jstar: NDArray, inc: NDArray,
                       log_decay: NDArray, decay_m: NDArray) -> NDArray[np.float64]:
    """The event tick's switch under a lock-out of at least one tick: one switch at most.

    The law asks for a switch at sample 0 (its state differs from the switch's) or at ``jstar``;
    the lock-out allows one from sample ``j_free = need − held`` on. Asked at 0: it happens at
    ``j_free`` unless the law has turned back by then (``jstar ≤ j_free``); asked at ``jstar``: at
    ``max(jstar, j_free)``. Either way the tick counts a lock-out when the wish had to wait."""
    m = cfg.samples_per_tick
    on_min, off_min = cfg.lockout_samples()
    prev = st.s
    need = np.where(prev == 1, on_min, off_min)
    j_free = np.maximum(need - st.held, 0)
    asked_now = law0 != prev
    jsw = np.where(asked_now, np.where(j_free < jstar, j_free, m + 1), np.maximum(jstar, j_free))
    sw = np.nonzero(jsw < m)[0]
    # a wish waited, or (switched at once) the law turned back within the tick and must wait
    blocked = np.where(asked_now, (j_free > 0) | (jstar < m), (jstar < m) & (j_free > jstar))
    st.lockouts += blocked
    s_last = prev.copy()
    power = np.full(m, float(p.P @ prev))
    Teq = np.where(prev == 1, p.Teq_on, p.Ta)
    T = Teq + (st.T - Teq) * decay_m
    held = st.held + m
    if sw.size:
        s_last[sw] = 1 - prev[sw]
        power += np.cumsum(np.bincount(jsw[sw], weights=p.P[sw] * (s_last[sw] - prev[sw]), minlength=m)[:m])
        T[sw] = _two_segment_temperature(st.T[sw], prev[sw], s_last[sw], jsw[sw], m, _Sub(p, sw), log_decay[sw])
        held[sw] = m - jsw[sw]
    st.T, st.s, st.held = T, s_last, held
    st.theta = _advance_phase(st.theta, m * inc)
    return power


class _Sub:
    """Row subset of TCLParams for the fields the temperature update needs."""

    def __init__(self, p: TCLParams, idx: NDArray) -> None:
        self.Teq_on = p.Teq_on[idx]
        self.Ta = p.Ta[idx]


def hysteresis_tick(p: TCLParams, st: TCLState, cfg: LawConfig,
                    decay: NDArray[np.float64] | None = None) -> NDArray[np.int8]:
    """Reference tick of the plain thermostat, eq. (1), sample by sample.

    At each sample the thermostat reads the temperature, sets the switch, and the temperature
    advances one ``dt`` with that switch. The compressor protection holds as in :func:`da_tick`
    (a thermostat taking over from the law — a command expired — may find the switch younger
    than its lock-out); ``st.held`` is kept so the law can take over again. Returns the switch
    states, shape ``(m, N)``.
    """
    if decay is None:
        decay = step_decay(cfg.dt, p.R, p.C)
    m = cfg.samples_per_tick
    out = np.empty((m, p.n), dtype=np.int8)
    T, cur, held = st.T, st.s, st.held
    if cfg.lockout:
        on_min, off_min = cfg.lockout_samples()
        blocked = np.zeros(p.n, dtype=bool)
    for j in range(m):
        s = np.where(T > p.Tmax, 1, np.where(T < p.Tmin, 0, cur)).astype(np.int8)
        if cfg.lockout:
            stop = (s != cur) & (held < np.where(cur == 1, on_min, off_min))
            blocked |= stop
            s = np.where(stop, cur, s).astype(np.int8)
        held = np.where(s != cur, 1, held + 1)
        cur = s
        out[j] = s
        Teq = np.where(s == 1, p.Teq_on, p.Ta)
        T = Teq + (T - Teq) * decay
    st.T, st.s, st.held = T, cur, held
    if cfg.lockout:
        st.lockouts += blocked
    return out


def hysteresis_tick_events(p: TCLParams, st: TCLState, cfg: LawConfig, log_decay: NDArray[np.float64],
                           decay_m: NDArray[np.float64]) -> NDArray[np.float64]:
    """Event-driven tick of the thermostat: the threshold crossing sample in closed form.

    With the switch held, ``T_j = T_eq + (T_0 − T_eq) e^{j·log_decay}`` crosses the threshold at
    ``j = ln((thr − T_eq)/(T_0 − T_eq)) / log_decay``. Rounding can move a crossing by one
    sample against the reference stepping (never more), which tests bound. Requires at most one
    switch per tick (``h`` shorter than every ON and OFF time) and natural runs longer than the
    lock-out (which a free thermostat's are: the lock-out is not applied here, ``st.held`` is kept).
    Returns aggregate power, shape ``(m,)``.
    """
    m = cfg.samples_per_tick
    s_first = np.where(st.T > p.Tmax, 1, np.where(st.T < p.Tmin, 0, st.s)).astype(np.int8)
    Teq = np.where(s_first == 1, p.Teq_on, p.Ta)
    thr = np.where(s_first == 1, p.Tmin, p.Tmax)
    with np.errstate(divide="ignore", invalid="ignore"):
        x = (thr - Teq) / (st.T - Teq)
        jcross = np.where(x > 0, np.log(np.where(x > 0, x, 1.0)) / log_decay, np.inf)
    # the sample after the crossing is the first one that reads beyond the threshold
    jstar = np.floor(jcross) + 1
    jstar = np.where(np.isfinite(jstar), np.clip(jstar, 1, m + 1), m + 1).astype(np.int64)
    change = np.nonzero(jstar < m)[0]
    return _switch_once(p, st, m, s_first, Teq, jstar, change, log_decay, decay_m)


def kuramoto_tick(p: TCLParams, st: TCLState, omega: NDArray[np.float64], K: float, alpha: float,
                  cfg: LawConfig, decay: NDArray[np.float64] | None = None) -> NDArray[np.int8]:
    """Tick of the Boolean phase-oscillator baseline, eq. (4)–(6).

    The coupling is discontinuous (Heaviside), so it is integrated by forward Euler at the
    sample step ``dt`` — as in the original model; ``dt`` must be small against ``1/ω``.
    ``st.theta`` holds φ. Returns switch states, shape ``(m, N)``.
    """
    if decay is None:
        decay = step_decay(cfg.dt, p.R, p.C)
    m = cfg.samples_per_tick
    out = np.empty((m, p.n), dtype=np.int8)
    T, phi = st.T, st.theta
    for j in range(m):
        s = phase_switch(phi, p.s0)
        out[j] = s
        Teq = np.where(s == 1, p.Teq_on, p.Ta)
        T = Teq + (T - Teq) * decay
        phi = (phi + cfg.dt * kuramoto_rate(phi, omega, K, alpha)) % TWO_PI
    st.T, st.theta, st.s = T, phi, out[-1].copy()
    return out
