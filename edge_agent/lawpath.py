"""The agent's law path: one TCL stepped by the reference tick of ``edge_agent.law``.

An agent is a population of one: it holds ``TCLParams``/``TCLState`` of size 1 and calls
:func:`edge_agent.law.da_tick` (eq. (1) exact thermal step, eq. (11) switching, comfort guard)
or :func:`edge_agent.law.hysteresis_tick` (the local thermostat, eq. (1)) — the very functions
the population simulator uses, so the switching sequence is the simulator's bit for bit
(``tests/agent/test_golden.py``). Nothing here re-implements physics.
"""

from __future__ import annotations

import numpy as np

from edge_agent.law import LawConfig, TCLParams, TCLState, da_tick, hysteresis_tick, step_decay

MODES = ("free", "sync", "desync", "thermostat")


class LawRunner:
    """Thermal model, phase and comfort guard of one TCL.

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
        self.cfg_free = LawConfig(dt=cfg.dt, samples_per_tick=cfg.samples_per_tick, phase_mode="locked",
                                  lock_gain=0.0, max_rate_dev=cfg.max_rate_dev, guard=cfg.guard,
                                  guard_margin=cfg.guard_margin)
        self.p = TCLParams(P=np.array([P]), R=np.array([R]), C=np.array([C]), Ta=np.array([Ta]), Ts=np.array([Ts]),
                           delta=np.array([delta]), d=np.array([d]), f_nat=np.array([f_nat]))
        self.st = TCLState(T=np.array([T0]), s=np.zeros(1), theta=np.array([theta0]), f=np.array([f_nat]))
        self.decay = step_decay(cfg.dt, self.p.R, self.p.C)
        self._k = np.zeros(1, dtype=np.int64)

    def tick(self, mode: str, t: float, f: float, alpha: float, slot: int) -> np.ndarray:
        """Advance one control tick starting at fleet time ``t``; returns the ``m`` switch samples.

        ``mode``: ``"desync"`` eq. (11) with consensus ``f``, phase separation ``alpha`` and
        ``slot``; ``"sync"`` the same with α = 0; ``"free"`` the natural frequency, no lock;
        ``"thermostat"`` hysteresis, eq. (1)."""
        if mode == "thermostat":
            return hysteresis_tick(self.p, self.st, self.cfg, self.decay)[:, 0]
        self._k[0] = slot
        if mode == "free":
            self.st.f[0] = self.p.f_nat[0]
            return da_tick(self.p, self.st, t, self._k, 0.0, self.cfg_free, self.decay)[:, 0]
        self.st.f[0] = f
        return da_tick(self.p, self.st, t, self._k, alpha if mode == "desync" else 0.0, self.cfg, self.decay)[:, 0]

    @property
    def T(self) -> float:
        return float(self.st.T[0])

    @property
    def s(self) -> int:
        return int(self.st.s[0])

    @property
    def theta(self) -> float:
        return float(self.st.theta[0])

    @property
    def guard(self) -> int:
        return int(self.st.guard[0])

    @property
    def overrides(self) -> int:
        return int(self.st.overrides[0])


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
