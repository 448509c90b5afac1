"""The scenario files, declared once: the population simulator's (``tclfleet simulate``,
:class:`SimScenarioFile`) and the fleet harness's (``tclfleet fleet run``,
:class:`FleetScenarioFile`). ``tclfleet/scenarios/*.toml`` are examples of both.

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
from typing import Annotated, Any, Literal, NamedTuple, Union

from msgspec import UNSET, Meta, Struct, UnsetType, defstruct, field
from msgspec.structs import fields

from .configs import DefencesTable
from .core import invalid
from .faults import Ms, SkewPpm
from .frames import BYZ_ATTACKS, Mode
from .law import LawTable, cross_field_error
from .types import (
    MAX_FINITE,
    MAX_NEIGHBOURS,
    MAX_POWER,
    Celsius,
    Name,
    NonNegative,
    Positive,
    PositiveHz,
    PositiveSeconds,
    Probability,
    Rad,
    Seconds,
)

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
# The law's settings (the simulator's [control], the fleet's [law], the regulation settings) have
# the types and limits of the agent's [law] table: the same law runs in all three.
_LAW = {f.name: f.type for f in fields(LawTable)}
Step, Ticks, PhaseMode, LockGain, RateDev, Guard, GuardMargin = (
    _LAW[k] for k in ("dt", "samples_per_tick", "phase_mode", "lock_gain", "max_rate_dev", "guard", "guard_margin"))
LockOut, ArcEdges, ArcAnchor, CycleFactor, RegHold, RegReserve = (
    _LAW[k] for k in ("min_on", "arc_edges", "arc_anchor", "cycle_factor", "reg_hold", "reg_reserve"))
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


def _cycles(tcl: SimFleet | FleetTcl, why: str) -> None:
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


class SimControl(_Table):
    """``[control]``: the DA law's settings (law = "da")."""

    W: Annotated[NonNegative, Meta(description="gossip weight per edge, 1/s, eq. (10)")] = 0.0
    topology: Annotated[Topology, Meta(description="the gossip graph")] = "complete"
    degree: Annotated[Degree, Meta(description="random_regular / small_world degree")] = 4
    chords: Annotated[Chords, Meta(description="ring_chords: chords per node")] = 1
    rewire: Annotated[Probability, Meta(description="small_world: rewiring probability")] = 0.1
    alpha: Annotated[Angle, Meta(description="desynchronisation angle α, rad: a number or '2pi/N', 'pi/2', '0.25pi/N'")] = "2pi/N"
    slots: Annotated[Literal["random", "index", "balanced"], Meta(description="phase slots k_i: a random permutation, the index, or balanced (long ON arcs paired with short)")] = "random"
    phase_mode: Annotated[PhaseMode, Meta(description="locked (continuous phase) or absolute (eq. 11 as written)")] = "locked"
    lock_gain: LockGain = 0.01             # lock_gain * time.control_step <= 1
    max_rate_dev: RateDev = 0.2
    guard: Guard = True
    guard_margin: GuardMargin = 0.5
    schedule: Annotated[list[SimPhase], Meta(max_length=MAX_SCHEDULE, description="from time t on: alpha, consensus, lock (an entry at t = 0 with the defaults is added if missing)")] = []
    min_on: LockOut = "auto"
    min_off: LockOut = "auto"
    arc_edges: Annotated[ArcEdges, Meta(description="how ON arcs move under regulation: retreat or centred")] = "retreat"
    arc_anchor: Annotated[ArcAnchor, Meta(description="where an ON arc sits on its phase: centre (eq. 11) or start")] = "centre"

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
    ``start`` s and lasts ``duration`` s; ``hold_s`` and ``reserve`` (<= control.guard_margin) are
    the law's flexibility settings; ``alpha_window`` is how often the α baseline re-solves."""

    capacity: Capacity = 0.1
    capacity_kW: Annotated[CapacityKW | UnsetType, Meta(description="capacity in kW (instead of capacity)")] = UNSET
    start: Annotated[Seconds, Meta(description="signal start, s (the fleet converges and desynchronises before)")] = 7200.0
    duration: Annotated[PositiveSeconds, Meta(description="signal length, s")] = 3600.0
    hold_s: Annotated[RegHold, Meta(description="the law's hold time, s")] = 600.0
    reserve: Annotated[RegReserve, Meta(description="the law's reserve, °C (at most control.guard_margin)")] = 0.1
    alpha_window: Annotated[PositiveSeconds, Meta(description="how often the α baseline re-solves the delay calculator, s")] = 60.0
    cycle_factor: CycleFactor = 1.0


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
        bad = cross_field_error(ct.lock_gain, self.time.control_step)
        if bad is not None:
            raise invalid("range", f"control.{bad[0]}", bad[1])


# ================================================================================ fleet scenarios
HOSTING = ("shared", "sessions", "processes")
CHECKERS = ("consensus", "desync", "comfort", "command_safety", "liveness", "accounting", "regulation", "byzantine")
DEFAULT_CHECKERS = CHECKERS[:-1]   # byzantine judges runs with hostile agents only: named where it applies
FleetSize = Annotated[int, Meta(ge=1, le=MAX_FLEET)]
MAX_HOSTS = 16
HostIndex = Annotated[int, Meta(ge=0, lt=MAX_HOSTS)]


class FleetTable(_Table):
    """``[fleet]``: the agents and their gossip graph (``complete`` for n <= 50 only)."""

    n: Annotated[int, Meta(ge=2, le=MAX_FLEET, description="number of agents")]
    id: Annotated[Name | UnsetType, Meta(description="the fleet's name in its key expressions (absent: the scenario's name)")] = UNSET
    hosting: Annotated[Literal[HOSTING], Meta(description="shared: agents share their worker's Zenoh session; sessions: a session per agent; processes: a process per agent")] = "shared"
    agents_per_worker: Annotated[FleetSize, Meta(description="agents per worker process (shared, sessions)")] = 100
    topology: Annotated[Topology, Meta(description="the gossip graph (complete: n <= 50)")] = "ring_chords"
    degree: Annotated[Degree, Meta(description="random_regular / small_world degree")] = 4
    chords: Annotated[Chords, Meta(description="ring_chords: chords per node")] = 1
    rewire: Annotated[Probability, Meta(description="small_world: rewiring probability")] = 0.1
    spawn_pace_s: Annotated[float, Meta(ge=0.0, le=10.0, description="pause between starting two workers, s")] = 0.01

    def __post_init__(self) -> None:
        if self.topology == "complete" and self.n > 50:
            raise invalid("range", "topology", "complete gossip graphs are for n <= 50")


class FleetTcl(_Table):
    """``[tcl]``: each agent's thermostat, drawn per agent index (as in the simulator)."""

    P: Annotated[PowerDist, Meta(description="rated power, kW: a number, or [lo, hi] drawn per agent (seeded by its index)")] = 1.66
    Ts: Annotated[CelsiusDist, Meta(description="set point, °C")] = 27.0
    delta: Annotated[DeadbandDist, Meta(description="deadband width, °C")] = 3.0
    Ta: Annotated[CelsiusDist, Meta(description="ambient temperature, °C (above Ts + delta/2)")] = 32.0
    f: Annotated[FreqDist, Meta(description="natural switching frequency, Hz")] = field(default_factory=lambda: [0.0029, 0.0033])
    d: Annotated[DutyDist, Meta(description="natural duty cycle")] = field(default_factory=lambda: [0.422, 0.482])

    def __post_init__(self) -> None:
        _ranges(self, ("P", "Ts", "delta", "Ta", "f", "d"))
        _cycles(self, "must exceed Ts + delta/2 = {:g}")


class FleetLaw(_Table):
    """``[law]``: the agents' switching law (the agent's [law] keys, :class:`~.law.LawTable`): the
    fleet's defaults where shown; absent keys are left to the agent's defaults."""

    dt: Step = 1.0
    samples_per_tick: Ticks = 10
    phase_mode: Annotated[PhaseMode, Meta(description="locked (continuous phase) or absolute (eq. 11 as written)")] = "locked"
    lock_gain: LockGain = 0.02                      # lock_gain * dt * samples_per_tick <= 1
    max_rate_dev: RateDev = 0.3
    guard: Guard = True
    guard_margin: GuardMargin = 0.5
    min_on: LockOut | UnsetType = UNSET
    min_off: LockOut | UnsetType = UNSET
    arc_edges: Annotated[ArcEdges | UnsetType, Meta(description="how ON arcs move under regulation: retreat or centred")] = UNSET
    arc_anchor: Annotated[ArcAnchor | UnsetType, Meta(description="where an ON arc sits on its phase: centre (eq. 11) or start")] = UNSET
    cycle_factor: CycleFactor | UnsetType = UNSET
    reg_hold: RegHold | UnsetType = UNSET
    reg_reserve: RegReserve | UnsetType = UNSET     # <= guard_margin

    def __post_init__(self) -> None:
        bad = cross_field_error(self.lock_gain, self.dt * self.samples_per_tick, self.guard_margin,
                                None if self.reg_reserve is UNSET else self.reg_reserve)
        if bad is not None:
            raise invalid("range", bad[0], bad[1])


class FleetConsensus(_Table):
    algorithm: Annotated[Literal["ratio", "laplace"], Meta(description="ratio (exact under loss) or laplace (eq. 10)")] = "ratio"
    gossip_period_s: Annotated[float, Meta(ge=0.005, le=3600.0, description="gossip period, s")] = 0.1
    defences: DefencesTable = field(default_factory=DefencesTable)   # the agents' [consensus.defences], as declared


class FleetClock(_Table):
    speedup: Annotated[float, Meta(gt=0.0, le=1e5, description="fleet s per wall s")] = 25.0


class FleetTelemetry(_Table):
    rate_hz: Annotated[float, Meta(gt=0.0, le=100.0, description="telemetry frames per second")] = 4.0


class FleetCoordinator(_Table):
    ttl_s: Annotated[PositiveSeconds, Meta(description="a command's lifetime, s")] = 10.0
    resign_every_s: Annotated[PositiveSeconds, Meta(description="the coordinator re-signs its command this often, s (< ttl_s)")] = 2.0

    def __post_init__(self) -> None:
        if self.resign_every_s >= self.ttl_s:
            raise invalid("range", "resign_every_s", "must be shorter than coordinator.ttl_s")


class FleetPhase(_Table):
    """A ``[[phases]]`` entry: from ``t_s`` on, the fleet runs in ``mode`` (α in [0, 2π] optional)."""

    t_s: Annotated[Seconds, Meta(description="from this time on, s (increasing)")]
    mode: Annotated[Mode, Meta(description="the fleet's operating mode")] = "desync"
    alpha: Annotated[Angle | UnsetType, Meta(description="α, rad, in [0, 2π] (optional)")] = UNSET


# ----------------------------------------------------------------------------- the nemesis faults
class _Fault(_Table, tag_field="fault", kw_only=True):
    """A ``[[nemesis]]`` entry: at ``t_s`` (< duration_s), the fault named by ``fault``, with its
    own keys (tclfleet/fleet/nemesis.py; absent: the nemesis's default). Counts are at most fleet.n."""

    t_s: Seconds


# every key a fault may take, with its type
def _key(t: Any, meaning: str) -> Any:
    return Annotated[t, Meta(description=meaning)]


FAULT_KEYS: dict[str, Any] = {
    "duration_s": _key(Seconds, "how long the fault lasts, s"),
    "down_s": _key(Seconds, "how long the process stays down, s"),
    "restart_after_s": _key(Seconds, "restart the killed agents after, s"),
    "count": _key(FleetSize, "agents hit (at most fleet.n)"),
    "leave": _key(FleetSize, "agents leaving (at most fleet.n)"),
    "join": _key(FleetSize, "agents joining (at most fleet.n)"),
    "drop": _key(Probability, "probability a frame is dropped"),
    "dup": _key(Probability, "probability a frame is duplicated"),
    "reorder": _key(Probability, "probability a frame is held back"),
    "fraction": _key(Probability, "fraction of the agents cut off"),
    "delay_ms": _key(Ms, "added delay, ms"),
    "jitter_ms": _key(Ms, "delay jitter, ms"),
    "reorder_ms": _key(Ms, "how long a reordered frame is held back, ms"),
    "dist": _key(Literal["uniform", "normal"], "jitter distribution"),
    "offset_s": Annotated[float, Meta(ge=-3600.0, le=3600.0, description="clock offset, s")],
    "skew_ppm": _key(SkewPpm, "clock skew, ppm"),
    # packet-level faults of emulated hosts ([hosts]; tclfleet.fleet.netns)
    "host": _key(HostIndex, "the emulated host (0 … hosts.count − 1)"),
    "peer": _key(HostIndex, "only packets from this host"),
    "groups": _key(Annotated[list[Annotated[list[HostIndex], Meta(min_length=1, max_length=MAX_HOSTS)]],
                             Meta(min_length=2, max_length=MAX_HOSTS)],
                   "sets of hosts cut from each other (default: the first half against the rest)"),
    "percent": _key(Annotated[float, Meta(ge=0.0, le=100.0)], "packets dropped, %"),
    "proto": _key(Literal["udp", "tcp"], "only this protocol (default: every packet)"),
    "kbit": _key(Annotated[float, Meta(ge=8.0, le=1e7)], "bandwidth limit, kbit/s (tc tbf)"),
    "action": _key(Literal["drop", "reject"], "drop: silently (leases expire); reject: TCP reset / ICMP "
                                              "admin-prohibited (links close at once); default drop"),
    # hostile participants (tclfleet.fleet.nemesis, edge_agent.byzantine)
    "worker": _key(bool, "byzantine: every agent of one worker process turns hostile (a compromised host; "
                         "count is then ignored)"),
    "attacks": _key(Annotated[list[Literal[BYZ_ATTACKS]], Meta(min_length=1, max_length=16)],  # type: ignore[valid-type]
                    "what the hostile agents do, dealt out among them in turn (default: every attack)"),
}


class FaultKind(NamedTuple):
    """One nemesis fault: its keys, whether it needs emulated hosts (``[hosts]``), and whether it
    perturbs the frequency consensus (the consensus checker waits for the fleet to settle after
    it; clocks, commands, keys and the coordinator do not)."""

    keys: tuple[str, ...]
    needs_hosts: bool = False
    perturbs_consensus: bool = False


# every fault kind, once: the schema, the nemesis and the checkers read this table
FAULTS: dict[str, FaultKind] = {
    "links": FaultKind(("duration_s", "drop", "delay_ms", "jitter_ms", "dist", "dup", "reorder", "reorder_ms"),
                       perturbs_consensus=True),
    "partition": FaultKind(("duration_s", "fraction"), perturbs_consensus=True),
    "kill": FaultKind(("count", "restart_after_s"), perturbs_consensus=True),
    "kill_worker": FaultKind(("count",), perturbs_consensus=True),
    "stop": FaultKind(("count", "duration_s"), perturbs_consensus=True),
    "router_restart": FaultKind(("down_s", "host"), perturbs_consensus=True),
    "coordinator_restart": FaultKind(("down_s",)),
    "skew": FaultKind(("count", "duration_s", "offset_s", "skew_ppm")),
    "churn": FaultKind(("leave", "join"), perturbs_consensus=True),
    "forge": FaultKind(("count",)),
    "net_partition": FaultKind(("duration_s", "groups", "action"), needs_hosts=True, perturbs_consensus=True),
    "net_loss": FaultKind(("duration_s", "host", "percent", "peer", "proto"), needs_hosts=True, perturbs_consensus=True),
    "net_rate": FaultKind(("duration_s", "host", "kbit"), needs_hosts=True, perturbs_consensus=True),
    "link_down": FaultKind(("duration_s", "host"), needs_hosts=True, perturbs_consensus=True),
    "host_kill": FaultKind(("host", "restart_after_s"), needs_hosts=True, perturbs_consensus=True),
    "byzantine": FaultKind(("count", "attacks", "duration_s", "worker")),
    "leaked_key": FaultKind(("count",)),
    "rotate_key": FaultKind(()),
}
FAULT_KINDS = {k: f.keys for k, f in FAULTS.items()}                           # each fault and its keys
NET_FAULTS = tuple(k for k, f in FAULTS.items() if f.needs_hosts)               # need [hosts]
CONSENSUS_FAULTS = frozenset(k for k, f in FAULTS.items() if f.perturbs_consensus)
# one Struct per fault (LinksFault, KillWorkerFault, ...), tagged by its ``fault`` name
NEMESIS_FAULTS: tuple[type[_Fault], ...] = tuple(
    defstruct(f"{kind.title().replace('_', '')}Fault", [(k, FAULT_KEYS[k] | UnsetType, UNSET) for k in keys],
              bases=(_Fault,), tag=kind, forbid_unknown_fields=True, kw_only=True, module=__name__)
    for kind, keys in FAULT_KINDS.items())
globals().update({c.__name__: c for c in NEMESIS_FAULTS})   # importable by name (docs blocks, pickle)
NemesisFault = Union[NEMESIS_FAULTS]  # noqa: UP007 - a union of a tuple of classes


def fault_kind(e: Struct) -> str:
    """The ``fault`` name of a nemesis entry."""
    return e.__struct_config__.tag


def fault_params(e: Struct) -> dict[str, Any]:
    """The keys a nemesis entry gives, besides ``t_s`` and ``fault``."""
    return {k: getattr(e, k) for k in e.__struct_fields__ if k != "t_s" and getattr(e, k) is not UNSET}


class FleetCheckers(_Table):
    """``[checkers]``: which checkers judge the run, and their thresholds."""

    enabled: Annotated[list[Literal[CHECKERS]], Meta(max_length=len(CHECKERS), description="the checkers that judge the run")] = field(
        default_factory=lambda: list(DEFAULT_CHECKERS))
    consensus_eps: Annotated[Positive, Meta(description="consensus: largest relative error of the agents' frequency against the mean")] = 1e-6
    converge_within_s: Annotated[PositiveSeconds, Meta(description="consensus: time allowed to converge, s")] = 20.0
    settle_s: Annotated[Seconds, Meta(description="desync: settling time after a phase change, s")] = 20.0
    desync_margin_pct: Annotated[NonNegative, Meta(description="desync: allowed excess fluctuation, %")] = 8.0
    comfort_dm_per_h_max: Annotated[NonNegative, Meta(description="comfort: largest excursion beyond the deadband, degree-minutes per hour")] = 30.0
    liveness_gap_s: Annotated[PositiveSeconds, Meta(description="liveness: longest telemetry gap, s")] = 5.0
    accounting_slack: Annotated[NonNegative, Meta(description="accounting: extra frames the balance may be off by")] = 0.0
    regulation_min_composite: Annotated[Probability, Meta(description="regulation: lowest PJM composite score")] = 0.9
    regulation_settle_s: Annotated[Seconds, Meta(description="regulation: settling time, s")] = 5.0
    byzantine_consensus_tol: Annotated[Positive, Meta(description="byzantine: honest agents' largest relative error against the honest mean")] = 0.01
    byzantine_window_s: Annotated[PositiveSeconds, Meta(description="byzantine: the closing window the consensus is judged over, s")] = 20.0
    byzantine_excursion: Annotated[Positive, Meta(description="byzantine: largest |P_agg − base| in committed capacities")] = 1.5
    byzantine_obey_s: Annotated[PositiveSeconds, Meta(description="byzantine: every honest agent obeys a valid command this soon after a leaked key's, s")] = 10.0
    byzantine_settle_s: Annotated[Seconds, Meta(description="byzantine: time after the first attack before judging, s")] = 20.0
    byzantine_leave_slack_s: Annotated[Seconds, Meta(description="byzantine: a dead worker's agents have left every honest neighbour this long after one lease, s")] = 3.0


class FleetRouter(_Table):
    """``[router]``: ``count`` routers started for the run, or an existing one's ``endpoint``."""

    endpoint: Annotated[Annotated[str, Meta(max_length=256)] | None, Meta(description="an existing router's Zenoh endpoint, e.g. tcp/127.0.0.1:7447")] = None
    count: Annotated[int, Meta(ge=1, le=16, description="routers started for the run")] = 1

    def __post_init__(self) -> None:
        if self.endpoint is not None and "/" not in self.endpoint:
            raise invalid("schema", "endpoint", "expected a Zenoh endpoint like 'tcp/127.0.0.1:7447'")
        if self.endpoint is not None and self.count != 1:
            raise invalid("range", "count", "an existing router.endpoint means count = 1")


class FleetZenoh(_Table):
    """``[zenoh]``. The lease is how long a silent session stays declared: long leases spare 2,000
    processes on 2 cores their keep-alives, but a SIGSTOPped agent is noticed only when its lease
    runs out. ``aggregate``: one wildcard declaration per session (Zenoh's
    ``aggregation/subscribers``/``publishers`` settings). ``transport``: how the agents of a
    shared-session worker gossip and learn membership — each on its own keys (``agent``), or per
    worker (``host``: batched gossip, a host token and roster, a few declarations per worker
    instead of thousands; ``edge_agent.hostlink``). Only with ``hosting = "shared"``."""

    lease_s: Annotated[float, Meta(ge=1.0, le=3600.0, description="Zenoh lease, s")] = 10.0
    lean_runtime: Annotated[bool, Meta(description="lean Zenoh runtime pools per process (ZENOH_RUNTIME)")] = False
    aggregate: Annotated[bool, Meta(description="one wildcard declaration per worker session")] = False
    transport: Annotated[Literal["agent", "host"], Meta(description=(
        "shared hosting: agent (per-agent keys) or host (per-worker batches and membership)"))] = "agent"


class FleetRegulation(_Table):
    """``[regulation]``: the signal the fleet follows in its ``mode = "regulate"`` phases (only then:
    the reader refuses the table otherwise). ``signal``: "pjm", "pjm:YYYY-MM-DD:HH" or a CSV path."""

    signal: Annotated[Text, Meta(description="pjm, pjm:YYYY-MM-DD:HH or a CSV path")] = "pjm"
    capacity: Capacity = 0.1
    capacity_kW: Annotated[CapacityKW | UnsetType, Meta(description="capacity in kW (instead of capacity)")] = UNSET
    period_s: Annotated[PositiveSeconds, Meta(description="signal period, s")] = 2.0


class FleetHosts(_Table):
    """``[hosts]``: emulated hosts — one network namespace each, joined by a bridge, with its own
    Zenoh router (tclfleet.fleet.netns): the packet-level nemesis faults act on them."""

    count: Annotated[int, Meta(ge=1, le=MAX_HOSTS, description="emulated hosts")] = 2
    spread: Annotated[Literal["round_robin", "block"], Meta(
        description="agent i on host i mod count (round_robin) or in contiguous blocks")] = "round_robin"
    transport: Annotated[Literal["tcp", "udp"], Meta(
        description="gossip on TCP, or best effort on a UDP link beside the session's TCP one")] = "tcp"


class FleetScenarioFile(_Table, kw_only=True):
    """A fleet-harness scenario (``tclfleet fleet run``): the workload, the phase schedule and
    the nemesis schedule."""

    name: Annotated[Name, Meta(description="run folder name; the fleet's id by default")] = "fleet"
    description: Annotated[Text, Meta(description="free text")] = ""
    seed: Annotated[Seed, Meta(description="seeds each agent's thermostat draw (with its index)")] = 0
    duration_s: Annotated[PositiveSeconds, Meta(description="wall seconds after every agent is live")]
    fleet: FleetTable
    tcl: FleetTcl = field(default_factory=FleetTcl)
    law: FleetLaw = field(default_factory=FleetLaw)
    consensus: FleetConsensus = field(default_factory=FleetConsensus)
    clock: FleetClock = field(default_factory=FleetClock)
    telemetry: FleetTelemetry = field(default_factory=FleetTelemetry)
    coordinator: FleetCoordinator = field(default_factory=FleetCoordinator)
    phases: Annotated[list[FleetPhase], Meta(min_length=1, max_length=MAX_PHASES, description="the phase schedule")] = field(
        default_factory=lambda: [FleetPhase(t_s=0.0)])
    nemesis: Annotated[list[NemesisFault], Meta(max_length=MAX_NEMESIS, description="the fault schedule (the fault tables list each fault's keys)")] = []
    checkers: FleetCheckers = field(default_factory=FleetCheckers)
    router: FleetRouter = field(default_factory=FleetRouter)
    zenoh: FleetZenoh = field(default_factory=FleetZenoh)
    regulation: FleetRegulation = field(default_factory=FleetRegulation)
    hosts: Annotated[FleetHosts | None, Meta(description="emulated hosts (absent: one, the machine)")] = None

    def __post_init__(self) -> None:
        n = self.fleet.n
        k = self.hosts.count if self.hosts is not None else 0
        if self.hosts is not None and (self.router.endpoint is not None or self.router.count != 1):
            raise invalid("schema", "router", "with [hosts], each host runs its own router")
        for i, e in enumerate(self.nemesis):
            kind = e.__struct_config__.tag
            if kind in NET_FAULTS and self.hosts is None:
                raise invalid("schema", f"nemesis[{i}].fault", f"{kind} needs a [hosts] table")
            for key in {"net_loss": ("host",), "net_rate": ("host", "kbit"), "link_down": ("host",),
                        "host_kill": ("host",)}.get(kind, ()):
                if getattr(e, key) is UNSET:
                    raise invalid("schema", f"nemesis[{i}].{key}", f"{kind} needs {key}")
            for key in ("host", "peer"):
                v = getattr(e, key, UNSET)
                if v is not UNSET and v >= k:
                    raise invalid("range", f"nemesis[{i}].{key}", f"must be < hosts.count = {k}")
            groups = getattr(e, "groups", UNSET)
            if groups is not UNSET:
                flat = [h for g in groups for h in g]
                if len(set(flat)) != len(flat) or any(h >= k for h in flat):
                    raise invalid("range", f"nemesis[{i}].groups", f"distinct hosts < hosts.count = {k}")
        for i, p in enumerate(self.phases):
            if i and p.t_s <= self.phases[i - 1].t_s:
                raise invalid("range", f"phases[{i}].t_s", "phase times must increase")
            if p.alpha is not UNSET and not 0 <= _angle(p.alpha, n, f"phases[{i}].alpha") <= 2 * math.pi:
                raise invalid("range", f"phases[{i}].alpha", "must lie in [0, 2π]")
        for i, e in enumerate(self.nemesis):
            if e.t_s >= self.duration_s:
                raise invalid("range", f"nemesis[{i}].t_s", f"must be < duration_s = {self.duration_s:g}")
            for k in ("count", "leave", "join"):
                v = getattr(e, k, UNSET)
                if v is not UNSET and v > n:
                    raise invalid("range", f"nemesis[{i}].{k}", f"must be <= fleet.n = {n}")
        if any(p.mode == "regulate" for p in self.phases) and self.consensus.algorithm != "ratio":
            raise invalid("schema", "consensus.algorithm", "regulation gossips its totals by ratio consensus")
