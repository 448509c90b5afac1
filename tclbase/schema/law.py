"""How the switching law runs, declared once.

:class:`LawSettings` holds every setting of the law but its clock; :class:`LawConfig` adds the clock
(``dt``, ``samples_per_tick``) and is the one configuration type of the law on every host: the
``[law]`` table of an agent file and of a fleet scenario is decoded straight into it, the
simulator's ``[control]`` table inherits its fields (the simulator's clock is its ``[time]``
table), and the ticks of :mod:`edge_agent.law` read it as it is. A new law setting is one field
here; every file format, the agent, the fleet harness and the simulator pick it up.

Derived values are resolved in one place, :meth:`LawConfig.resolved` (``"auto"`` lock-outs from the
TCLs' natural cycle), and the rules that tie fields together are written once,
:func:`cross_field_error`.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

import numpy as np
from msgspec import Meta, Struct
from msgspec.structs import asdict, replace

PHASE_MODES = ("locked", "absolute")
ARC_EDGES = ("retreat", "centred")
ARC_ANCHORS = ("centre", "start")
LOCKOUT_DEFAULT_S = 60.0    # a real compressor's minimum ON/OFF time
LOCKOUT_FRACTION = 0.5      # ... but never more than half the shortest natural run

#: The law's settings regulation runs best with, filled in where a regulating scenario leaves them
#: unset, by the simulator (``tclfleet.sim.regulate.REGULATION_DEFAULTS``) and the fleet harness
#: (``tclfleet.fleet.cli.REGULATION_LAW``), each adding what only it lays out: ON arcs anchored at
#: their slot's start, the switch cycling 1.25× the consensus frequency (a smaller swing leaves room
#: inside the deadband).
REGULATION_SETTINGS: dict[str, Any] = {"arc_anchor": "start", "cycle_factor": 1.25}

Step = Annotated[float, Meta(gt=0.0, le=3600.0, description="sampling step, s")]
Ticks = Annotated[int, Meta(ge=1, le=1_000_000, description="m; the control tick is h = m dt")]
PhaseMode = Literal[PHASE_MODES]  # type: ignore[valid-type]
LockGain = Annotated[float, Meta(ge=0.0, le=1e6, description="κ, 1/s (κ h ≤ 1)")]
RateDev = Annotated[float, Meta(ge=0.0, lt=1.0, description="ρ")]
Guard = Annotated[bool, Meta(description="comfort guard on/off")]
GuardMargin = Annotated[float, Meta(ge=0.0, le=100.0, description="°C")]
LockOut = Annotated[float, Meta(ge=0.0, le=1e9, description="s")] | Literal["auto"]
CycleFactor = Annotated[float, Meta(ge=1.0, le=3.0, description="switch cycles at this × the consensus frequency")]
RegHold = Annotated[float, Meta(gt=0.0, le=1e9, description="s")]
RegReserve = Annotated[float, Meta(ge=0.0, le=100.0, description="°C (at most guard_margin)")]


def cross_field_error(lock_gain: float | None = None, h: float | None = None, guard_margin: float | None = None,
                      reg_reserve: float | None = None, max_cycles_per_hour: float | None = None,
                      dt: float | None = None) -> tuple[str, str] | None:
    """The rules that tie law settings together, written once for every table that carries them
    (:class:`LawConfig`, a simulator scenario's ``[control]`` with its ``[time]``):
    ``(field, message)`` of the first one broken, or ``None``.

    * ``lock_gain · h ≤ 1``: the phase lock's correction per control tick ``h = dt · samples_per_tick``
      (the simulator's ``control_step``) never overshoots the phase error;
    * ``0 ≤ reg_reserve ≤ guard_margin``: regulation keeps back part of the guard's margin;
    * ``max_cycles_per_hour ≤ 3600 / dt``: at most one switch-ON per sample.

    A rule whose settings are not given (``None``) is not checked."""
    if lock_gain is not None and h is not None and not lock_gain * h <= 1:
        return "lock_gain", f"lock_gain * h (the control tick, dt * samples_per_tick) must be <= 1 (is {lock_gain * h:g})"
    if reg_reserve is not None and guard_margin is not None and not 0 <= reg_reserve <= guard_margin:
        return "reg_reserve", f"must lie in [0, guard_margin = {guard_margin:g}] (is {reg_reserve:g})"
    if max_cycles_per_hour is not None and dt is not None and not max_cycles_per_hour <= 3600 / dt:
        return "max_cycles_per_hour", f"must lie in [0, 3600/dt = {3600 / dt:g}] (0: no limit; is {max_cycles_per_hour:g})"
    return None


def auto_lockout_s(d: Any, f: Any, dt: float) -> float:
    """The lock-out ``min_on = min_off = "auto"`` stands for, s: 60 s, or half the shortest
    natural ON or OFF run ``min(d, 1 − d) / f`` of the TCLs given if that is shorter (LED "TCLs"
    cycling at 1 Hz get ~0.25 s), in whole samples ``dt``. One rule for the population simulator
    (the fleet's shortest run), the agent (its own) and the serial bridge (its board's).

    Parameters
    ----------
    d : array_like
        Natural duty cycles.
    f : array_like
        Natural switching frequencies, Hz.
    dt : float
        Sample period, s.
    """
    shortest = float(np.min(np.minimum(d, np.subtract(1.0, d)) / np.asarray(f, dtype=float)))
    return max(float(np.floor(min(LOCKOUT_DEFAULT_S, LOCKOUT_FRACTION * shortest) / dt + 1e-9)) * dt, 0.0)


class LawSettings(Struct, forbid_unknown_fields=True):
    """Every setting of the switching law but its clock (the agent's and the fleet's ``[law]``, the
    simulator's ``[control]``)."""

    phase_mode: Annotated[PhaseMode, Meta(description="locked (continuous phase, rate-limited lock onto the eq. 11 slot) or absolute (eq. 11 as written, phase jumps included)")] = "locked"
    lock_gain: LockGain = 0.01
    max_rate_dev: Annotated[RateDev, Meta(description="ρ: largest relative deviation of the phase rate from 2π f")] = 0.2
    guard: Guard = True
    guard_margin: Annotated[GuardMargin, Meta(description="°C beyond the deadband before the guard acts")] = 0.5
    min_on: Annotated[LockOut, Meta(description="compressor lock-out, s: the switch never leaves ON sooner (0: off); auto: 60 s or half the shorter natural run")] = "auto"
    min_off: Annotated[LockOut, Meta(description="compressor lock-out, s; auto: as min_on")] = "auto"
    max_cycles_per_hour: Annotated[float, Meta(ge=0.0, le=3.6e6, description="0: no limit; lengthens the OFF lock-out to 3600/max − min_on")] = 0.0
    arc_edges: Annotated[Literal[ARC_EDGES], Meta(description="how a duty change moves the ON arc: retreat (the edge ahead moves) or centred (both edges, by half)")] = "retreat"  # type: ignore[valid-type]
    arc_anchor: Annotated[Literal[ARC_ANCHORS], Meta(description="where an ON arc sits on its phase when regulation starts: centre (eq. 11) or start (arc = π d − π/2)")] = "centre"  # type: ignore[valid-type]
    cycle_factor: CycleFactor = 1.0
    phase_clock: Annotated[Literal["time", "integrated"], Meta(description="the slot phase's clock: time (2π f t, eq. 11 as written: exact while f is constant) or integrated (2π ∫ f dt from the first tick that uses it: a frequency that follows the weather moves no phase)")] = "time"
    reg_hold: Annotated[RegHold, Meta(description="how long a TCL promises the flexibility it reports, s")] = 600.0
    reg_reserve: Annotated[RegReserve, Meta(description="part of the guard margin regulation never uses, °C (≤ guard_margin)")] = 0.1


class LawConfig(LawSettings, forbid_unknown_fields=True):
    """How the law is run: :class:`LawSettings` and its clock. Decoded from a ``[law]`` table or built
    directly (:meth:`validate` then checks the fields against their declarations); the cross-field
    rules hold from construction on.

    ``min_on``/``min_off`` may be ``"auto"`` in a file; a tick needs numbers: :meth:`resolved`
    replaces ``"auto"`` from the TCLs' natural cycle (:func:`auto_lockout_s`)."""

    dt: Step = 1.0
    samples_per_tick: Ticks = 10

    def __post_init__(self) -> None:
        from .core import invalid

        bad = cross_field_error(self.lock_gain, self.h, self.guard_margin, self.reg_reserve,
                                self.max_cycles_per_hour, self.dt)
        if bad is not None:
            raise invalid("range", bad[0], bad[1])

    @property
    def h(self) -> float:
        """The control tick, s."""
        return self.dt * self.samples_per_tick

    @property
    def auto(self) -> bool:
        """Whether a lock-out is still ``"auto"`` (see :meth:`resolved`)."""
        return self.min_on == "auto" or self.min_off == "auto"

    @property
    def lockout(self) -> bool:
        """Whether the compressor protection is on."""
        on, off = self._lockouts()
        return on > 0 or off > 0 or self.max_cycles_per_hour > 0

    def resolved(self, d: Any, f: Any) -> LawConfig:
        """This config with ``"auto"`` lock-outs replaced by :func:`auto_lockout_s` of the TCLs with
        natural duties ``d`` and frequencies ``f`` (Hz); itself when nothing is ``"auto"``."""
        if not self.auto:
            return self
        lock = auto_lockout_s(d, f, self.dt)
        return replace(self, min_on=lock if self.min_on == "auto" else self.min_on,
                       min_off=lock if self.min_off == "auto" else self.min_off)

    def _lockouts(self) -> tuple[float, float]:
        if self.auto:
            raise ValueError("min_on/min_off are 'auto': resolve them from the TCLs' cycle first (LawConfig.resolved)")
        return float(self.min_on), float(self.min_off)

    def lockout_samples(self) -> tuple[int, int]:
        """``(min_on, min_off)`` in whole samples (integers keep every host's count exact); the
        OFF lock-out includes what ``max_cycles_per_hour`` needs (a cycle is one ON and one OFF
        run, each at least its lock-out long)."""
        min_on, min_off = self._lockouts()
        on = math.ceil(min_on / self.dt - 1e-9)
        off = math.ceil(min_off / self.dt - 1e-9)
        if self.max_cycles_per_hour > 0:
            off = max(off, math.ceil(3600.0 / self.max_cycles_per_hour / self.dt - 1e-9) - on)
        return on, off

    def lockout_seconds(self) -> tuple[float, float]:
        """The lock-outs in force, s: :meth:`lockout_samples` × ``dt``."""
        on, off = self.lockout_samples()
        return on * self.dt, off * self.dt

    def validate(self) -> LawConfig:
        """Check every field against its declaration (a directly built config skips that); raises
        ``ValueError`` naming the field. Returns itself."""
        from .core import SchemaError, convert, to_python

        try:
            convert(to_python(asdict(self)), LawConfig, "law")
        except SchemaError as e:
            raise ValueError(f"{e.path}: {e.message}") from None
        return self

    def as_table(self) -> dict[str, Any]:
        """The ``[law]`` table of this config (what an agent file or a worker's spec carries)."""
        return asdict(self)


def law_table_names() -> tuple[str, ...]:
    """Every key of a ``[law]`` table, in declaration order."""
    return LawConfig.__struct_fields__
