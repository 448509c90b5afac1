"""The law's state: the static parameters and the dynamic state of N TCLs (arrays of shape
``(N,)``), and the duty channel regulation drives them with — what every tick of :mod:`.tick`
reads and advances, on every host."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tclbase.schema.law import LawConfig

from .regulation import arc_offset_step, base_orbit, duty_limits, flexibility, orbit_deviation
from .switching import TWO_PI, duty_bias
from .thermal import deadband, equilibrium_temperature, time_constant

HELD_LONG = 1 << 40   # "held since forever", in samples (the state before the first switch)


@dataclass
class TCLParams:
    """Static parameters of N TCLs (arrays of shape ``(N,)``).

    Attributes: power ``P`` (kW), ``R`` (°C/kW), ``C`` (kWh/°C), ambient ``Ta``, set point
    ``Ts`` and deadband ``delta`` (°C), duty cycle ``d`` and natural frequency ``f_nat`` (Hz).
    """

    P: NDArray[np.float64]
    R: NDArray[np.float64]
    C: NDArray[np.float64]
    Ta: NDArray[np.float64]
    Ts: NDArray[np.float64]
    delta: NDArray[np.float64]
    d: NDArray[np.float64]
    f_nat: NDArray[np.float64]

    def __post_init__(self) -> None:
        arrs = np.broadcast_arrays(*(np.asarray(getattr(self, k), dtype=float) for k in
                                     ("P", "R", "C", "Ta", "Ts", "delta", "d", "f_nat")))
        for k, a in zip(("P", "R", "C", "Ta", "Ts", "delta", "d", "f_nat"), arrs):
            setattr(self, k, np.ascontiguousarray(a, dtype=float))
        self.Tmin, self.Tmax = deadband(self.Ts, self.delta)
        self.s0 = duty_bias(self.d)
        self.arc = TWO_PI * self.d  # width of the ON arc of eq. (11), rad
        self.Teq_on = equilibrium_temperature(1, self.Ta, self.P, self.R)

    @property
    def n(self) -> int:
        return int(self.P.size)


@dataclass
class TCLState:
    """Dynamic state of N TCLs: temperature ``T`` (°C), switch ``s``, phase ``theta`` (rad,
    in [0, 2π)), consensus frequency ``f`` (Hz), guard state and override counts; for regulation
    the commanded duty ``duty`` (``None``: each TCL's own d), the ON-arc centre offset ``arc``
    (rad), the samples the switch has held its state ``held`` and the lock-out count
    ``lockouts`` (control ticks in which the compressor protection held back a switch)."""

    T: NDArray[np.float64]
    s: NDArray[np.int8]
    theta: NDArray[np.float64]
    f: NDArray[np.float64]
    guard: NDArray[np.int8] = field(default=None)  # type: ignore[assignment]
    overrides: NDArray[np.int64] = field(default=None)  # type: ignore[assignment]
    duty: NDArray[np.float64] | None = None
    arc: NDArray[np.float64] = field(default=None)  # type: ignore[assignment]
    held: NDArray[np.int64] = field(default=None)  # type: ignore[assignment]
    lockouts: NDArray[np.int64] = field(default=None)  # type: ignore[assignment]
    clock: NDArray[np.float64] | None = None   # the integrated slot-phase clock, rad (tick.phase_clock)

    def __post_init__(self) -> None:
        n = np.asarray(self.T).size
        self.T = np.array(self.T, dtype=float).reshape(n)
        self.s = np.array(self.s, dtype=np.int8).reshape(n)
        self.theta = np.array(self.theta, dtype=float).reshape(n)
        self.f = np.array(self.f, dtype=float).reshape(n)
        if self.guard is None:
            self.guard = np.zeros(n, dtype=np.int8)
        if self.overrides is None:
            self.overrides = np.zeros(n, dtype=np.int64)
        if self.duty is not None:
            self.duty = np.array(self.duty, dtype=float).reshape(n)
        self.arc = np.zeros(n) if self.arc is None else np.array(self.arc, dtype=float).reshape(n)
        self.held = np.full(n, HELD_LONG, dtype=np.int64) if self.held is None else \
            np.array(self.held, dtype=np.int64).reshape(n)
        self.lockouts = np.zeros(n, dtype=np.int64) if self.lockouts is None else \
            np.array(self.lockouts, dtype=np.int64).reshape(n)
        if self.clock is not None:
            self.clock = np.array(self.clock, dtype=float).reshape(n)

    def copy(self) -> TCLState:
        return TCLState(self.T.copy(), self.s.copy(), self.theta.copy(), self.f.copy(),
                        self.guard.copy(), self.overrides.copy(), None if self.duty is None else self.duty.copy(),
                        self.arc.copy(), self.held.copy(), self.lockouts.copy(),
                        None if self.clock is None else self.clock.copy())


def start_anchored_arcs(d: ArrayLike) -> NDArray[np.float64]:
    """Arc-centre offsets (rad) that put every ON arc's start at phase 0: ``c = π d − π/2``."""
    return np.mod(np.pi * np.asarray(d, dtype=float) - 0.5 * np.pi, TWO_PI)


def duty_and_phase(p: TCLParams, st: TCLState) -> tuple[NDArray, NDArray, NDArray]:
    """``(duty, s0, θ − arc offset)`` in force this tick (the paper's own d and θ when unregulated)."""
    if st.duty is None:
        return p.d, p.s0, st.theta
    th = st.theta - st.arc
    return st.duty, duty_bias(st.duty), np.where(th < 0.0, th + TWO_PI, th)


def set_duty(p: TCLParams, st: TCLState, dd: ArrayLike | None, cfg: LawConfig) -> None:
    """Command the duty channel of eq. (11): ``d' = clip(d + Δd, d_min, d_max)`` (``None``: own d).

    ``d_min, d_max`` keep every ON and OFF run longer than the lock-out at the consensus
    frequency; the arc moves per ``cfg.arc_edges``. Called at a tick boundary, before the tick.
    """
    if dd is None:
        target = p.d
    else:
        lo, hi = duty_limits(st.f * cfg.cycle_factor * (1.0 + cfg.max_rate_dev), *cfg.lockout_seconds())
        target = np.clip(p.d + np.asarray(dd, dtype=float), np.maximum(lo, 1e-3), np.minimum(hi, 1.0 - 1e-3))
    if dd is None and st.duty is None:
        return
    if st.duty is None and cfg.arc_anchor == "start":
        st.arc = start_anchored_arcs(p.d)
    old = p.d if st.duty is None else st.duty
    st.arc = arc_offset_step(st.arc, old, target, cfg.arc_edges)
    st.duty = np.array(target, dtype=float)


def regulation_state(p: TCLParams, st: TCLState, cfg: LawConfig) -> tuple[NDArray, NDArray, NDArray]:
    """Each TCL's flexibility ``(up, down)`` in duty and its state of charge ``x`` (°C), now.

    The base orbit is the TCL's own duty at its consensus frequency; the envelope is the deadband
    ± (guard margin − reserve); duties stay inside the lock-out limits (eq. (1), (11);
    :mod:`edge_agent.law.regulation`)."""
    f_run = st.f * cfg.cycle_factor
    T_hi, T_lo = base_orbit(p.d, f_run, p.P, p.R, p.C, p.Ta)
    x = orbit_deviation(st.T, st.s, np.minimum(st.held, 1 << 30) * cfg.dt, T_hi, T_lo, p.P, p.R, p.C, p.Ta)
    use = cfg.guard_margin - cfg.reg_reserve
    lo, hi = duty_limits(f_run * (1.0 + cfg.max_rate_dev), *cfg.lockout_seconds())
    up, down = flexibility(p.d, x, T_hi, T_lo, p.P, p.R, time_constant(p.R, p.C), p.Tmax + use, p.Tmin - use,
                           cfg.reg_hold, lo, hi)
    return up, down, x
