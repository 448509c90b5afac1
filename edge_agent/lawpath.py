"""The agent's law path: one TCL stepped by the reference tick of ``edge_agent.law``.

An agent is a population of one: it holds ``TCLParams``/``TCLState`` of size 1 and calls
:func:`edge_agent.law.da_tick` (eq. (1) exact thermal step, eq. (11) switching, comfort guard)
or :func:`edge_agent.law.hysteresis_tick` (the local thermostat, eq. (1)) — the very functions
the population simulator uses, so the switching sequence is the simulator's bit for bit
(``tests/agent/test_golden.py``). Nothing here re-implements physics.
"""

from __future__ import annotations

from operator import attrgetter

import msgspec
import numpy as np

from edge_agent.law import (
    LawConfig,
    TCLParams,
    TCLState,
    da_tick,
    hysteresis_tick,
    regulation_state,
    set_duty,
    step_decay,
)
from edge_agent.law.tick import phase_clock


def _state_of_one(field: str, cast: type) -> property:
    """A read-only property: this one TCL's ``TCLState.<field>`` (element 0) as ``cast``."""
    get = attrgetter(field)
    return property(lambda self: cast(get(self.st)[0]), doc=f"``TCLState.{field}`` of this TCL, as {cast.__name__}.")


class LawRunner:
    """Thermal model, phase and comfort guard of one TCL.

    State properties, read from :attr:`st`: ``T`` (°C), ``s`` (switch), ``theta`` (rad),
    ``guard``, ``overrides``, ``lockouts``, ``duty``; :attr:`energy` is a plain attribute.

    Parameters
    ----------
    P, R, C, Ta, Ts, delta, d, f_nat : float
        As in :class:`edge_agent.law.TCLParams` (kW, °C/kW, kWh/°C, °C, °C, °C, –, Hz).
    T0, theta0 : float
        Initial temperature (°C) and phase (rad).
    cfg : LawConfig
    """

    def __init__(self, P: float, R: float, C: float, Ta: float, Ts: float, delta: float, d: float, f_nat: float,
                 T0: float, theta0: float, cfg: LawConfig) -> None:
        cfg.validate()
        self.cfg = cfg
        # "free": the natural, uncoordinated oscillator — same tick, phase lock off
        # (every other setting kept: the lock-out protects the compressor in every mode)
        self.cfg_free = msgspec.structs.replace(cfg, phase_mode="locked", lock_gain=0.0)
        self.p = TCLParams(P=np.array([P]), R=np.array([R]), C=np.array([C]), Ta=np.array([Ta]), Ts=np.array([Ts]),
                           delta=np.array([delta]), d=np.array([d]), f_nat=np.array([f_nat]))
        self.st = TCLState(T=np.array([T0]), s=np.zeros(1), theta=np.array([theta0]), f=np.array([f_nat]))
        self.decay = step_decay(cfg.dt, self.p.R, self.p.C)
        self._k = np.zeros(1, dtype=np.int64)
        self.cfg_key = msgspec.structs.astuple(cfg)   # runners with equal keys can be ticked together (tick_many)
        self.energy = 0.0   # kWh drawn since start (a meter's counter: fleet P_agg over any window from it)
        # bumped by whoever changes ``p`` (the weather, edge_agent.agent_weather): tick_many's cache
        # of concatenated parameters is rebuilt when a runner's version moved
        self.version = 0

    def tick(self, mode: str, t: float, f: float, alpha: float, slot: int, dd_fn=None) -> np.ndarray:
        s = self._tick(mode, t, f, alpha, slot, dd_fn)
        self.energy += float(self.p.P[0]) * float(s.sum()) * self.cfg.dt / 3600.0
        return s

    def _tick(self, mode: str, t: float, f: float, alpha: float, slot: int, dd_fn=None) -> np.ndarray:
        """Advance one control tick starting at fleet time ``t``; returns the ``m`` switch samples.

        ``mode``: ``"desync"`` eq. (11) with consensus ``f``, phase separation ``alpha`` and
        ``slot``; ``"regulate"`` the same with the duty channel, whose offset ``dd_fn(up, down)``
        returns from this TCL's flexibility (:func:`edge_agent.law.regulation_state`); ``"sync"``
        with α = 0; ``"free"`` the natural frequency, no lock; ``"thermostat"`` hysteresis, eq. (1)."""
        if mode == "thermostat":
            return hysteresis_tick(self.p, self.st, self.cfg, self.decay)[:, 0]
        self._k[0] = slot
        if mode == "free":
            self.st.f[0] = self.p.f_nat[0]
            _duty(self.p, self.st, self.cfg, mode, None)
            return da_tick(self.p, self.st, t, self._k, 0.0, self.cfg_free, self.decay)[:, 0]
        self.st.f[0] = f
        _duty(self.p, self.st, self.cfg, mode, None if dd_fn is None else [dd_fn])
        a = alpha if mode in ("desync", "regulate") else 0.0
        return da_tick(self.p, self.st, t, self._k, a, self.cfg, self.decay)[:, 0]

    @property
    def duty(self) -> float:
        return float(self.p.d[0] if self.st.duty is None else self.st.duty[0])

    lockouts = _state_of_one("lockouts", int)
    T = _state_of_one("T", float)
    s = _state_of_one("s", int)
    theta = _state_of_one("theta", float)
    guard = _state_of_one("guard", int)
    overrides = _state_of_one("overrides", int)


def _duty(p: TCLParams, st: TCLState, cfg: LawConfig, mode: str, dd_fns: list | None) -> None:
    """Set the duty channel for this tick: from each TCL's ``dd_fn(up, down)`` in ``regulate``
    mode, back to the own duty cycle otherwise (the arc moving per ``cfg.arc_edges``).

    In ``desync`` mode the ``dd_fns`` (if given) are called for their side effect only: the agent
    keeps gossiping its flexibility, so the fleet totals are already converged when a signal
    arrives; the duty stays the TCL's own whatever they return."""
    if mode != "regulate" or dd_fns is None:
        if mode == "desync" and dd_fns is not None:
            up, down, _ = regulation_state(p, st, cfg)
            for fn, u, w in zip(dd_fns, up, down):
                fn(float(u), float(w))
        if st.duty is not None:
            set_duty(p, st, None, cfg)
        return
    up, down, _ = regulation_state(p, st, cfg)
    dd = np.array([fn(float(u), float(w)) for fn, u, w in zip(dd_fns, up, down)])
    set_duty(p, st, dd, cfg)


def tick_many(runners: list[LawRunner], mode: str, t: float, f: list[float], alpha: float, slots: list[int],
              cache: dict | None = None, key=None, dd_fns: list | None = None) -> np.ndarray:
    """One control tick of several agents' TCLs at once — the same call as :meth:`LawRunner.tick`.

    A worker hosting many agents gathers the states of those due at the same fleet time ``t``
    with the same mode, α and law configuration into one population, calls
    :func:`edge_agent.law.da_tick` (or ``hysteresis_tick``) **once**, and scatters the result
    back. The law is elementwise over TCLs, so each agent's switching sequence, temperature and
    phase are bit for bit those of ticking it alone (``tests/agent/test_golden.py`` checks both
    paths against the simulator's golden vectors); the cost of a tick is paid once per group
    instead of once per agent. ``cache`` (with ``key = tuple(map(id, runners))``) keeps the
    concatenated parameters between ticks. Returns switch samples, shape ``(m, N)``.
    """
    if len(runners) == 1:
        return runners[0].tick(mode, t, f[0], alpha, slots[0], None if dd_fns is None else dd_fns[0])[:, None]
    ent = cache.get(key) if cache is not None and key is not None else None
    ver = tuple(getattr(r, "version", 0) for r in runners)
    if ent is not None and ent[3] != ver:
        ent = None          # a runner's parameters changed (the weather moved its ambient)
    if ent is None:
        cat = lambda name: np.concatenate([getattr(r.p, name) for r in runners])  # noqa: E731
        p = TCLParams(P=cat("P"), R=cat("R"), C=cat("C"), Ta=cat("Ta"), Ts=cat("Ts"), delta=cat("delta"), d=cat("d"),
                      f_nat=cat("f_nat"))
        # the runners are kept in the entry so that their ids (the key) cannot be reused meanwhile
        ent = (p, np.concatenate([r.decay for r in runners]), list(runners), ver)
        if cache is not None and key is not None:
            if len(cache) > 256:
                cache.clear()
            cache[key] = ent
    p, decay = ent[0], ent[1]
    sts = [r.st for r in runners]
    regulated = any(x.duty is not None for x in sts)
    st = TCLState(T=np.array([x.T[0] for x in sts]), s=np.array([x.s[0] for x in sts], dtype=np.int8),
                  theta=np.array([x.theta[0] for x in sts]), f=np.array([x.f[0] for x in sts]),
                  guard=np.array([x.guard[0] for x in sts], dtype=np.int8),
                  overrides=np.array([x.overrides[0] for x in sts], dtype=np.int64),
                  duty=np.array([p.d[i] if x.duty is None else x.duty[0] for i, x in enumerate(sts)])
                  if regulated else None,
                  arc=np.array([x.arc[0] for x in sts]), held=np.array([x.held[0] for x in sts], dtype=np.int64),
                  lockouts=np.array([x.lockouts[0] for x in sts], dtype=np.int64))
    r0 = runners[0]
    if r0.cfg.phase_clock == "integrated" and mode != "thermostat":
        # the integrated slot-phase clock (law.tick.phase_clock) is state: carried in and out; a
        # runner at its first integrated tick is anchored by the law's own rule first
        fc = (p.f_nat if mode == "free" else np.asarray(f, dtype=float)) * r0.cfg.cycle_factor
        for i, x in enumerate(sts):
            if x.clock is None:
                phase_clock(x, fc[i:i + 1], t, r0.cfg)
        st.clock = np.array([x.clock[0] for x in sts])
    if mode == "thermostat":
        out = hysteresis_tick(p, st, r0.cfg, decay)
    else:
        k = np.asarray(slots, dtype=np.int64)
        if mode == "free":
            st.f[:] = p.f_nat
            _duty(p, st, r0.cfg, mode, None)
            out = da_tick(p, st, t, k, 0.0, r0.cfg_free, decay)
        else:
            st.f[:] = f
            _duty(p, st, r0.cfg, mode, dd_fns)
            out = da_tick(p, st, t, k, alpha if mode in ("desync", "regulate") else 0.0, r0.cfg, decay)
    T, s_, th, fr, g, ov = st.T, st.s, st.theta, st.f, st.guard, st.overrides
    for i, x in enumerate(sts):
        x.T[0], x.s[0], x.theta[0], x.f[0], x.guard[0], x.overrides[0] = T[i], s_[i], th[i], fr[i], g[i], ov[i]
        x.arc[0], x.held[0], x.lockouts[0] = st.arc[i], st.held[i], st.lockouts[i]
        if st.clock is not None:
            x.clock = st.clock[i:i + 1].copy()
        if st.duty is not None:
            x.duty = st.duty[i:i + 1].copy()
    on = out.sum(axis=0)
    for i, r in enumerate(runners):
        r.energy += float(p.P[i]) * float(on[i]) * r0.cfg.dt / 3600.0
    return out


class FleetClock:
    """Fleet clock of eq. (11): ``t = (local − epoch) · speedup`` seconds.

    ``local`` is the wall clock as this agent reads it — with the injected offset and skew
    (``local = wall + offset + skew · (wall − installed)``), so clock faults shift the agent's
    slot phase exactly as a wrong real clock would."""

    def __init__(self, epoch: float, speedup: float) -> None:
        self.set(epoch, speedup)
        self.offset = 0.0
        self.skew = 0.0
        self.installed = 0.0

    def set(self, epoch: float, speedup: float) -> None:
        if not (np.isfinite(epoch) and np.isfinite(speedup) and speedup > 0):
            raise ValueError("epoch must be finite and speedup positive")
        self.epoch, self.speedup = float(epoch), float(speedup)

    def fault(self, offset_s: float, skew_ppm: float, installed: float) -> None:
        self.offset, self.skew, self.installed = offset_s, skew_ppm * 1e-6, installed

    def local(self, wall: float) -> float:
        return wall + self.offset + self.skew * (wall - self.installed)

    def fleet(self, wall: float) -> float:
        return (self.local(wall) - self.epoch) * self.speedup

    def wall_at(self, t_fleet: float) -> float:
        """Wall time at which this agent's fleet clock reads ``t_fleet``."""
        local = self.epoch + t_fleet / self.speedup
        return (local - self.offset + self.skew * self.installed) / (1.0 + self.skew)
