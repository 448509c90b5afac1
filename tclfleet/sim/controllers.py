"""The controllers :func:`tclfleet.sim.regulate.regulate` plays a regulation signal through: called
by :func:`tclfleet.sim.population.simulate` at every control tick (``controller(t, p, st, cfg,
alpha) -> alpha``), each tallies comfort, switchings and lock-out at every tick of the signal.

* :class:`DutyController` — tclfleet: a duty offset where flexibility allows (exact fleet totals);
* :class:`AlphaController` — the paper's α load following through the delay calculator;
* :class:`SetpointController` — a set-point offset broadcast to plain thermostats;
* :class:`NullController` — no regulation at all: the counterfactual the score is taken against.

Each records, per tick of the signal, the fleet's own estimate of its baseline (``Σ P d`` from
every TCL's model at the ambient it sees now) and, at each hour's start, the capacity it offers
(``Σ P up`` and ``Σ P down`` held for ``reg_hold``) and commits (never more than offered).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from coordinator.regsignal import Signal
from edge_agent.law import allocate, regulation_state, set_duty
from edge_agent.law.comfort import excursion
from edge_agent.law.regulation import signed_fill_level

SCORE_TAIL = 300.0     # response kept past the hour so that every window can search every shift
HOUR = 3600.0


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


@dataclass
class Commitment:
    """How much regulation capacity the fleet commits, hour by hour: ``frac`` of its estimated
    baseline (or ``kW``), never more than it offers at the hour's start (``honest``; off, the
    commitment is the scenario's whatever the fleet can hold — the pre-weather behaviour)."""

    frac: float
    kW: float | None = None
    honest: bool = True

    def commit(self, est_base: float, offer_up: float, offer_down: float) -> float:
        want = self.kW if self.kW is not None else self.frac * est_base
        return max(0.0, min(want, offer_up, offer_down)) if self.honest else want


class _Controller:
    """Called by :func:`simulate` at each tick; acts during ``[start, start + duration)``.

    Records per tick of the signal (and its scoring tail) the fleet's baseline estimate ``Σ P d``
    (each TCL's natural duty at its ambient now) and ``Σ f_nat`` (the free thermostat's switching
    rate is twice it); at each hour's start the offer ``(Σ P up, Σ P down)`` and the commitment."""

    def __init__(self, sig: Signal, start: float, commitment: Commitment, n: int, h: float,
                 margin: float, sample: np.ndarray) -> None:
        self.sig, self.start, self.commitment = sig, start, commitment
        self.end = start + sig.duration + SCORE_TAIL
        self.n_hours = max(1, int(np.ceil(sig.duration / HOUR - 1e-9)))
        self.tally = Tally(n, h, margin)
        self.sample, self.h = sample, h
        self.Tmin0 = self.Tmax0 = None
        self.caps: list[float] = []            # committed capacity per hour, kW
        self.offers: list[tuple[float, float]] = []   # (up, down) offered at each hour's start, kW
        self.est_t: list[float] = []
        self.est: list[float] = []             # Σ P d per tick, kW
        self.ambient: list[float] = []         # mean building ambient per tick, °C
        self.f_sum = 0.0                       # ∫ Σ f_nat dt over the signal (switch cycles)
        self.cap = 0.0

    def r(self, t: float) -> float:
        return float(self.sig.at(t - self.start)) if self.start <= t < self.start + self.sig.duration else 0.0

    def hour(self, t: float) -> int:
        return min(int((t - self.start + 1e-9) // HOUR), self.n_hours - 1)

    def observe(self, t: float, p, st, cfg=None) -> None:
        if self.start - 1e-9 <= t < self.end:
            self.est_t.append(t)
            self.est.append(float(p.P @ p.d))
            self.ambient.append(float(p.Ta.mean()))
            k = self.hour(t)
            if k == len(self.caps) and t < self.start + self.sig.duration:
                self._commit(p, st, cfg)
        if self.start <= t < self.start + self.sig.duration:
            if self.Tmin0 is None:
                self.Tmin0, self.Tmax0 = p.Tmin.copy(), p.Tmax.copy()
            self.f_sum += float(p.f_nat.sum()) * self.h
            if cfg is not None and cfg.lockout:
                self.tally.runs(st.s, st.held, cfg.samples_per_tick, cfg.lockout_samples())
                total = int(st.lockouts.sum())
                if self.tally.lockouts0 is None:
                    self.tally.lockouts0 = total
                self.tally.lockouts = total - self.tally.lockouts0
            self.tally.add(st.T, st.s, self.Tmin0, self.Tmax0, self.sample)

    def _commit(self, p, st, cfg) -> None:
        """The hour's offer (what every TCL can add / shed and hold, from its own state) and the
        commitment made against it."""
        if cfg is not None:
            up, down, _ = regulation_state(p, st, cfg)
            offer = (float(p.P @ up), float(p.P @ down))
        else:
            offer = (float("inf"), float("inf"))
        self.offers.append(offer)
        self.cap = self.commitment.commit(float(p.P @ p.d), *offer)
        self.caps.append(self.cap)


class NullController(_Controller):
    """No regulation: each TCL keeps its own duty. Run beside a regulated one on the same fleet,
    weather and seed, it is the counterfactual baseline the score is taken against."""

    def __call__(self, t: float, p, st, cfg, alpha: float) -> float:
        self.observe(t, p, st, cfg)
        set_duty(p, st, None, cfg)
        return alpha


class DutyController(_Controller):
    """tclfleet regulation: a common duty offset where flexibility allows (exact fleet totals)."""

    fill = True

    def __call__(self, t: float, p, st, cfg, alpha: float) -> float:
        self.observe(t, p, st, cfg)
        if not self.start <= t < self.end:
            set_duty(p, st, None, cfg)
            return alpha
        up, down, _ = regulation_state(p, st, cfg)   # offsets in [−down, up]: the lock-out's clip included
        req = self.r(t) * self.cap
        s_lo, s_hi = -float(p.P @ down), float(p.P @ up)   # what the fleet can shed / add, kW
        if self.fill:
            # one signed level for all (the same law as the agents' gossiped grid): at r = 0 too,
            # the TCLs inside their limits make up for those the clip holds off their own duty
            dd = np.clip(signed_fill_level(req, p.P, -down, up), -down, up)
            rho = 1.0 if not s_lo < req < s_hi else 0.0
        else:
            dd, rho = allocate(req, max(s_hi, 0.0), max(-s_lo, 0.0), np.maximum(up, 0.0), np.maximum(down, 0.0))
            dd = np.clip(dd, -down, up)
        if t < self.start + self.sig.duration:
            self.tally.rho_max = max(self.tally.rho_max, rho)
            self.tally.short_ticks += int(not s_lo <= req <= s_hi)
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
            req = float(p.P @ p.d) + self.cap * float(np.mean(self.sig.at(ts)))
            pn = float(np.clip((self.calc.rms0 - req) / self.calc.rms0 * 100.0, self.lo, self.hi))
            self.alpha = self.calc.alpha_for(pn, tol=1e-8, clip=True)
            self.next = t + self.window
        return self.alpha


class SetpointController(_Controller):
    """Broadcast set-point offset to plain thermostats: ``ΔTs = −r · capacity / Σ (1/R)``."""

    def __call__(self, t: float, p, st, cfg, alpha: float) -> float:
        self.observe(t, p, st, cfg)
        if self.Tmin0 is None:
            self.Tmin0, self.Tmax0 = p.Tmin.copy(), p.Tmax.copy()
        shift = 0.0
        if self.start <= t < self.end:
            shift = -self.r(t) * self.cap / float(np.sum(1.0 / p.R))
        p.Tmin = self.Tmin0 + shift
        p.Tmax = self.Tmax0 + shift
        return alpha


