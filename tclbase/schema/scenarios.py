"""The population simulator's scenario file (``tclfleet simulate``, :class:`SimScenarioFile`),
declared once, with the types and rules it shares with the fleet harness's file
(:mod:`.fleet`, :class:`~.fleet.FleetScenarioFile`). ``tclfleet/scenarios/*.toml`` are examples of both.

Every table, key, type, range, default and array limit is stated here and nowhere else;
``tclfleet.sim.scenario`` and ``tclfleet.fleet.scenario`` decode a file against these
declarations (:func:`tclbase.schema.core.convert`) and build their runtime objects from the
typed result. Rules that tie several keys together (a range's ends, ``lock_gain · control_step``,
an angle ``"2pi/N"`` that needs ``fleet.n``) are in the Structs' ``__post_init__`` and raise
through :func:`~tclbase.schema.core.invalid`, so they name their field too. A key given
``absent`` as its default is optional with no fixed default: the reader (or ``__post_init__``)
says what its absence means.

A *distribution* (``P``, ``f``, ``d``, …) is a number or a uniform range ``[lo, hi]``.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

from msgspec import UNSET, Meta, Struct, UnsetType, field

from .core import invalid
from .law import LawSettings, cross_field_error
from .types import (
    MAX_FINITE,
    MAX_NEIGHBOURS,
    MAX_POWER,
    Celsius,
    NonNegative,
    Positive,
    PositiveHz,
    PositiveSeconds,
    Probability,
    Rad,
    Seconds,
)
from .weather import WeatherTable

# --------------------------------------------------------------------------------- shared types
MAX_SIM_TCLS = 10_000_000    # TCLs in one simulation
MAX_FLEET = 20_000           # agents in one fleet run
MAX_SCHEDULE = 100_000       # control.schedule entries (load following appends one per window)
MAX_PHASES = 1000
MAX_NEMESIS = 10_000
MAX_SAMPLES = 5e8            # time.duration / time.dt
MAX_TEXT = 4096              # descriptions, signal names

Seed = Annotated[int, Meta(ge=0, le=2**63 - 1, description="random seed")]
OpenFraction = Annotated[float, Meta(gt=0.0, lt=1.0)]
Capacity = Annotated[float, Meta(gt=0.0, le=1.0, description="fraction of the fleet's Σ P d")]
CapacityKW = Annotated[float, Meta(gt=0.0, le=MAX_FINITE, description="kW")]
Text = Annotated[str, Meta(max_length=MAX_TEXT)]
# an angle, rad: a number or an expression "2pi/N", "pi/2", "0.25pi/N", "0" (see :func:`angle`)
Angle = Rad | Annotated[str, Meta(max_length=32)]
Degree = Annotated[int, Meta(ge=2, le=MAX_NEIGHBOURS)]
Chords = Annotated[int, Meta(ge=0, le=MAX_NEIGHBOURS)]
Law = Literal["da", "hysteresis", "kuramoto"]
Topology = Literal["complete", "ring", "ring_chords", "random_regular", "small_world"]
RunName = Annotated[str, Meta(min_length=1, max_length=255, description="run folder name")]


def _dist(item: Any) -> Any:
    """A distribution of ``item`` values: one number, or a uniform range ``[lo, hi]``.
    (Not ``tuple[item, item]``: msgspec 0.23 mixes up a union of a bounded number and a fixed
    tuple — it reports garbage bounds.)"""
    return item | Annotated[list[item], Meta(min_length=2, max_length=2)]


PowerDist = _dist(Annotated[float, Meta(gt=0.0, le=MAX_POWER, description="kW")])
CelsiusDist = _dist(Celsius)
DeadbandDist = _dist(Annotated[float, Meta(gt=0.0, le=100.0, description="°C")])
FreqDist = _dist(PositiveHz)
DutyDist = _dist(OpenFraction)
ThermalDist = _dist(Positive)                 # R, °C/kW; C, kWh/°C
OmegaDist = _dist(Annotated[float, Meta(gt=0.0, le=1e4, description="rad/s")])


def bounds(v: float | list[float]) -> tuple[float, float]:
    """A distribution as ``(lo, hi)`` (a number is ``(v, v)``)."""
    return (v[0], v[1]) if isinstance(v, list) else (v, v)


def _ranges(obj: Struct, names: tuple[str, ...]) -> None:
    for name in names:
        v = getattr(obj, name)
        if isinstance(v, list) and v[0] > v[1]:
            raise invalid("range", name, "inverted range: lo > hi")


def angle(v: float | str, n: int) -> float:
    """An angle in rad: a number, or ``"2pi/N"``, ``"pi/2"``, ``"pi/500"``, ``"0.25pi/N"``, ``"0"``
    (``N`` is the fleet size). Raises ``ValueError`` saying what is wrong."""
    if not isinstance(v, str):
        x = float(v)
    else:
        num, _, den = v.replace(" ", "").lower().partition("/")
        try:
            x = math.pi * float(num[:-2] or 1.0) if num.endswith("pi") else float(num)
        except ValueError:
            raise ValueError("expected an angle like '2pi/N' or 'pi/2'") from None
        if den:
            try:
                div = float(n) if den == "n" else float(den)
            except ValueError:
                raise ValueError("denominator must be a number or N") from None
            if div == 0:
                raise ValueError("division by zero")
            x /= div
    if not math.isfinite(x):
        raise ValueError("must be finite")
    return x


def _angle(v: float | str, n: int, name: str) -> float:
    try:
        return angle(v, n)
    except ValueError as e:
        raise invalid("range", name, str(e)) from None


class _Table(Struct, forbid_unknown_fields=True):
    """A TOML table: an unknown key is an error."""


# ============================================================================ simulator scenarios
class SimFleet(_Table, kw_only=True):
    """``[fleet]``: the population. Give (``f``, ``d``) — (R, C) are derived — or (``R``, ``C``)."""

    n: Annotated[int, Meta(ge=1, le=MAX_SIM_TCLS, description="number of TCLs")]
    law: Annotated[Law, Meta(description="the switching law: da (eq. 10-11), hysteresis (eq. 1) or kuramoto (eq. 4-6)")] = "da"
    P: Annotated[PowerDist, Meta(description="rated power, kW: a number, or [lo, hi] drawn uniformly per TCL")]
    Ts: Annotated[CelsiusDist, Meta(description="set point, °C")]
    delta: Annotated[DeadbandDist, Meta(description="deadband width, °C")]
    Ta: Annotated[CelsiusDist, Meta(description="ambient temperature, °C (above Ts + delta/2 for the TCL to cycle)")]
    f: Annotated[FreqDist | UnsetType, Meta(description="natural switching frequency, Hz (give f and d, or R and C)")] = UNSET
    d: Annotated[DutyDist | UnsetType, Meta(description="natural duty cycle")] = UNSET
    R: Annotated[ThermalDist | UnsetType, Meta(description="thermal resistance, °C/kW (with C, instead of f and d)")] = UNSET
    C: Annotated[ThermalDist | UnsetType, Meta(description="thermal capacitance, kWh/°C")] = UNSET
    T0: Annotated[Literal["band"] | Celsius, Meta(description="initial temperature, °C, or band: uniform in the deadband")] = "band"
    phase0: Annotated[Literal["random", "zero"], Meta(description="initial phase: random or zero")] = "random"

    def __post_init__(self) -> None:
        _ranges(self, ("P", "Ts", "delta", "Ta", "f", "d", "R", "C"))
        has_rc = self.R is not UNSET or self.C is not UNSET
        if has_rc and (self.f is not UNSET or self.d is not UNSET):
            raise invalid("schema", "R", "give either (f, d) or (R, C), not both")
        for name in ("R", "C") if has_rc else ("f", "d"):
            if getattr(self, name) is UNSET:
                raise invalid("schema", name, "required field is missing")
        if not has_rc:
            _cycles(self, "must exceed Ts + delta/2 = {:g} for the TCL to cycle")


def _cycles(tcl: Any, why: str) -> None:   # a SimFleet or a fleet.FleetTcl
    tmax = bounds(tcl.Ts)[1] + bounds(tcl.delta)[1] / 2
    if bounds(tcl.Ta)[0] <= tmax:
        raise invalid("range", "Ta", why.format(tmax))


class SimPhase(_Table):
    """A ``control.schedule`` entry: from ``t`` s on, this α (default ``control.alpha``), with or
    without consensus and phase lock."""

    t: Annotated[Seconds, Meta(description="from this time on, s (increasing)")]
    alpha: Annotated[Angle | UnsetType, Meta(description="α, rad (absent: control.alpha)")] = UNSET
    consensus: Annotated[bool, Meta(description="frequency consensus on")] = True
    lock: Annotated[bool, Meta(description="phase lock on")] = True


class SimControl(LawSettings, forbid_unknown_fields=True):
    """``[control]``: the DA law's settings (law = "da"): every setting of the law
    (:class:`~.law.LawSettings`; its clock is ``[time]``: ``dt`` and ``control_step``), and how the
    simulator lays out the fleet around it (gossip graph, α, slots, schedule)."""

    W: Annotated[NonNegative, Meta(description="gossip weight per edge, 1/s, eq. (10)")] = 0.0
    topology: Annotated[Topology, Meta(description="the gossip graph")] = "complete"
    degree: Annotated[Degree, Meta(description="random_regular / small_world degree")] = 4
    chords: Annotated[Chords, Meta(description="ring_chords: chords per node")] = 1
    rewire: Annotated[Probability, Meta(description="small_world: rewiring probability")] = 0.1
    alpha: Annotated[Angle, Meta(description="desynchronisation angle α, rad: a number or '2pi/N', 'pi/2', '0.25pi/N'")] = "2pi/N"
    slots: Annotated[Literal["random", "index", "balanced"], Meta(description="phase slots k_i: a random permutation, the index, or balanced (long ON arcs paired with short)")] = "random"
    schedule: Annotated[list[SimPhase], Meta(max_length=MAX_SCHEDULE, description="from time t on: alpha, consensus, lock (an entry at t = 0 with the defaults is added if missing)")] = []

    def __post_init__(self) -> None:
        for i in range(1, len(self.schedule)):
            if self.schedule[i].t <= self.schedule[i - 1].t:
                raise invalid("range", f"schedule[{i}].t", "schedule times must increase")


class SimKuramoto(_Table):
    """``[kuramoto]``: the baseline's settings (law = "kuramoto"; ``omega`` required then)."""

    omega: Annotated[OmegaDist | UnsetType, Meta(description="natural rates, rad/s (required for law = kuramoto)")] = UNSET
    K: Annotated[NonNegative, Meta(description="coupling, rad/s")] = 0.267
    alpha: Annotated[Angle | UnsetType, Meta(description="α, rad: replaces the control schedule")] = UNSET

    def __post_init__(self) -> None:
        _ranges(self, ("omega",))


class SimTime(_Table):
    """``[time]``. Absent: ``control_step`` is 10 ``dt``, ``output_every`` one control step,
    ``steady_after`` half the duration (``__post_init__`` fills them in)."""

    duration: Annotated[PositiveSeconds, Meta(description="simulated time, s")]
    dt: Annotated[PositiveSeconds, Meta(description="sampling step of switch, temperature and P_agg, s")] = 1.0
    control_step: Annotated[PositiveSeconds | UnsetType, Meta(description="control tick, s: a whole multiple of dt (absent: 10 dt)")] = UNSET
    output_every: Annotated[PositiveSeconds | UnsetType, Meta(description="cadence of the sampled-TCL and frequency series, s (absent: one control step)")] = UNSET
    steady_after: Annotated[Seconds | UnsetType, Meta(description="start of the steady-state metrics window, s (absent: duration / 2)")] = UNSET
    engine: Annotated[Literal["events", "stepped"], Meta(description="events, or stepped (the sample-by-sample reference)")] = "events"

    def __post_init__(self) -> None:
        dt, dur = self.dt, self.duration
        if self.control_step is UNSET:
            self.control_step = 10.0 * dt
        step = self.control_step
        if not _multiple(step, dt):
            raise invalid("range", "control_step", f"must be a whole multiple of time.dt = {dt:g}")
        if dur < step:
            raise invalid("range", "duration", f"must be at least one control step ({step:g} s)")
        if dur / dt > MAX_SAMPLES:
            raise invalid("range", "duration", f"more than {MAX_SAMPLES:g} samples; raise time.dt")
        if self.output_every is UNSET:
            self.output_every = step
        if not _multiple(self.output_every, step):
            raise invalid("range", "output_every", f"must be a whole multiple of time.control_step = {step:g}")
        if self.steady_after is UNSET:
            self.steady_after = dur / 2
        if self.steady_after >= dur:
            raise invalid("range", "steady_after", f"must be < time.duration = {dur:g}")


def _multiple(x: float, unit: float) -> bool:
    m = x / unit
    return abs(m - round(m)) <= 1e-9 and round(m) >= 1


class SimOutput(_Table):
    sample_tcls: Annotated[int, Meta(ge=0, le=MAX_SIM_TCLS, description="TCLs whose temperature and phase are recorded")] = 20


class SimRegulation(_Table):
    """``[regulation]`` (law = "da"): a regulation run (``tclfleet regulate``). ``capacity`` is a
    fraction of the fleet's baseline Σ P d (or ``capacity_kW`` absolute); the signal starts at
    ``start`` s and lasts ``duration`` s; ``alpha_window`` is how often the α baseline re-solves. The
    law's own regulation settings (``reg_hold``, ``reg_reserve``, ``cycle_factor``) are in ``[control]``."""

    capacity: Capacity = 0.1
    capacity_kW: Annotated[CapacityKW | UnsetType, Meta(description="capacity in kW (instead of capacity)")] = UNSET
    start: Annotated[Seconds, Meta(description="signal start, s (the fleet converges and desynchronises before)")] = 7200.0
    duration: Annotated[PositiveSeconds, Meta(description="signal length, s")] = 3600.0
    alpha_window: Annotated[PositiveSeconds, Meta(description="how often the α baseline re-solves the delay calculator, s")] = 60.0
    honest_capacity: Annotated[bool, Meta(description="commit each hour at most the capacity the fleet offers at its start (false: always capacity / capacity_kW)")] = True


class SimScenarioFile(_Table, kw_only=True):
    """A simulator scenario (``tclfleet simulate``). ``[regulation]``, when the file has one, makes
    it a regulation scenario (its presence is read from the file: the default here documents it)."""

    name: Annotated[RunName, Meta(description="run folder name (no path separators)")] = "scenario"
    description: Annotated[Text, Meta(description="free text")] = ""
    seed: Annotated[Seed, Meta(description="everything random is drawn from this seed")] = 0
    fleet: SimFleet
    control: SimControl = field(default_factory=SimControl)
    kuramoto: SimKuramoto = field(default_factory=SimKuramoto)
    time: SimTime
    output: SimOutput = field(default_factory=SimOutput)
    regulation: SimRegulation = field(default_factory=SimRegulation)
    weather: Annotated[WeatherTable | UnsetType, Meta(description="outdoor temperature from a weather file (absent: the constant fleet.Ta)")] = UNSET

    def __post_init__(self) -> None:
        if any(c in self.name for c in "/\\\0") or self.name in (".", ".."):
            raise invalid("schema", "name", "a run folder name: no path separators, not '.' or '..'")
        n, ct = self.fleet.n, self.control
        _angle(ct.alpha, n, "control.alpha")
        for i, e in enumerate(ct.schedule):
            if e.alpha is not UNSET:
                _angle(e.alpha, n, f"control.schedule[{i}].alpha")
        if self.fleet.law == "kuramoto":
            if self.kuramoto.omega is UNSET:
                raise invalid("schema", "kuramoto.omega", "required for law = 'kuramoto'")
            if self.kuramoto.alpha is not UNSET:
                _angle(self.kuramoto.alpha, n, "kuramoto.alpha")
        bad = cross_field_error(ct.lock_gain, self.time.control_step, ct.guard_margin, ct.reg_reserve,
                                ct.max_cycles_per_hour, self.time.dt)
        if bad is not None:
            raise invalid("range", f"control.{bad[0]}", bad[1])
