"""The scenario files, declared once: the population simulator's (``tclfleet simulate``,
:class:`SimScenarioFile`) and the fleet harness's (``tclfleet fleet run``,
:class:`FleetScenarioFile`). ``tclfleet/scenarios/*.toml`` are examples of both.

Every table, key, type, range, default and array limit is stated here and nowhere else;
``tclfleet.sim.scenario`` and ``tclfleet.fleet.scenario`` decode a file against these
declarations (:func:`tclfleet.schema.core.convert`) and build their runtime objects from the
typed result. Rules that tie several keys together (a range's ends, ``lock_gain · control_step``,
an angle ``"2pi/N"`` that needs ``fleet.n``) are in the Structs' ``__post_init__`` and raise
through :func:`~tclfleet.schema.core.invalid`, so they name their field too. A key given
``absent`` as its default is optional with no fixed default: the reader (or ``__post_init__``)
says what its absence means.

A *distribution* (``P``, ``f``, ``d``, …) is a number or a uniform range ``[lo, hi]``.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

from msgspec import UNSET, Meta, Struct, UnsetType, field

from .core import invalid
from .faults import Ms, SkewPpm
from .frames import Mode
from .types import MAX_NEIGHBOURS, MAX_POWER, Celsius, Name, PositiveHz, PositiveSeconds, Probability, Rad, Seconds

# --------------------------------------------------------------------------------- shared types
MAX_FINITE = 1e12            # the bound of a quantity with no physical one: it keeps inf out
MAX_SIM_TCLS = 10_000_000    # TCLs in one simulation
MAX_FLEET = 20_000           # agents in one fleet run
MAX_SCHEDULE = 100_000       # control.schedule entries (load following appends one per window)
MAX_PHASES = 1000
MAX_NEMESIS = 10_000
MAX_SAMPLES = 5e8            # time.duration / time.dt
MAX_TEXT = 4096              # descriptions, signal names

Seed = Annotated[int, Meta(ge=0, le=2**63 - 1, description="random seed")]
NonNegative = Annotated[float, Meta(ge=0.0, le=MAX_FINITE)]
Positive = Annotated[float, Meta(gt=0.0, le=MAX_FINITE)]
OpenFraction = Annotated[float, Meta(gt=0.0, lt=1.0)]
RateDev = Annotated[float, Meta(ge=0.0, lt=1.0, description="fraction of 2πf")]
CycleFactor = Annotated[float, Meta(ge=1.0, le=3.0)]
Capacity = Annotated[float, Meta(gt=0.0, le=1.0, description="fraction of the fleet's Σ P d")]
CapacityKW = Annotated[float, Meta(gt=0.0, le=MAX_FINITE, description="kW")]
Text = Annotated[str, Meta(max_length=MAX_TEXT)]
# an angle, rad: a number or an expression "2pi/N", "pi/2", "0.25pi/N", "0" (see :func:`angle`)
Angle = Rad | Annotated[str, Meta(max_length=32)]
Degree = Annotated[int, Meta(ge=2, le=MAX_NEIGHBOURS)]
Chords = Annotated[int, Meta(ge=0, le=MAX_NEIGHBOURS)]
Lockout = Literal["auto"] | Seconds           # compressor lock-out, s ("auto": from the cycle)
Law = Literal["da", "hysteresis", "kuramoto"]
Topology = Literal["complete", "ring", "ring_chords", "random_regular", "small_world"]
PhaseMode = Literal["locked", "absolute"]
ArcEdges = Literal["retreat", "centred"]
ArcAnchor = Literal["centre", "start"]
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
    law: Law = "da"
    P: PowerDist
    Ts: CelsiusDist                        # set point
    delta: DeadbandDist                    # deadband
    Ta: CelsiusDist                        # ambient; must exceed Ts + delta/2 (with f, d)
    f: FreqDist | UnsetType = UNSET        # natural switching frequency
    d: DutyDist | UnsetType = UNSET        # duty cycle
    R: ThermalDist | UnsetType = UNSET     # °C/kW
    C: ThermalDist | UnsetType = UNSET     # kWh/°C
    T0: Literal["band"] | Celsius = "band"   # initial temperature: uniform in the deadband, or a number
    phase0: Literal["random", "zero"] = "random"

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

    t: Seconds
    alpha: Angle | UnsetType = UNSET
    consensus: bool = True
    lock: bool = True


class SimControl(_Table):
    """``[control]``: the DA law's settings (law = "da")."""

    W: NonNegative = 0.0                   # 1/s per edge, eq. (10)
    topology: Topology = "complete"
    degree: Degree = 4                     # random_regular / small_world degree
    chords: Chords = 1
    rewire: Probability = 0.1
    alpha: Angle = "2pi/N"
    slots: Literal["random", "index", "balanced"] = "random"
    phase_mode: PhaseMode = "locked"
    lock_gain: NonNegative = 0.01          # 1/s; lock_gain * time.control_step <= 1
    max_rate_dev: RateDev = 0.2
    guard: bool = True
    guard_margin: NonNegative = 0.5        # °C
    schedule: Annotated[list[SimPhase], Meta(max_length=MAX_SCHEDULE)] = []
    min_on: Lockout = "auto"
    min_off: Lockout = "auto"
    arc_edges: ArcEdges = "retreat"
    arc_anchor: ArcAnchor = "centre"       # where an ON arc sits on its phase: "centre" (eq. 11) or "start"

    def __post_init__(self) -> None:
        for i in range(1, len(self.schedule)):
            if self.schedule[i].t <= self.schedule[i - 1].t:
                raise invalid("range", f"schedule[{i}].t", "schedule times must increase")


class SimKuramoto(_Table):
    """``[kuramoto]``: the baseline's settings (law = "kuramoto"; ``omega`` required then)."""

    omega: OmegaDist | UnsetType = UNSET   # natural rates
    K: NonNegative = 0.267                 # rad/s coupling
    alpha: Angle | UnsetType = UNSET       # replaces the control schedule

    def __post_init__(self) -> None:
        _ranges(self, ("omega",))


class SimTime(_Table):
    """``[time]``. Absent: ``control_step`` is 10 ``dt``, ``output_every`` one control step,
    ``steady_after`` half the duration (``__post_init__`` fills them in)."""

    duration: PositiveSeconds
    dt: PositiveSeconds = 1.0
    control_step: PositiveSeconds | UnsetType = UNSET     # a whole multiple of dt
    output_every: PositiveSeconds | UnsetType = UNSET     # a whole multiple of control_step
    steady_after: Seconds | UnsetType = UNSET             # < duration
    engine: Literal["events", "stepped"] = "events"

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
    sample_tcls: Annotated[int, Meta(ge=0, le=MAX_SIM_TCLS)] = 20   # TCLs whose series are recorded


class SimRegulation(_Table):
    """``[regulation]`` (law = "da"): a regulation run (``tclfleet regulate``). ``capacity`` is a
    fraction of the fleet's baseline Σ P d (or ``capacity_kW`` absolute); the signal starts at
    ``start`` s and lasts ``duration`` s; ``hold_s`` and ``reserve`` (<= control.guard_margin) are
    the law's flexibility settings; ``alpha_window`` is how often the α baseline re-solves."""

    capacity: Capacity = 0.1
    capacity_kW: CapacityKW | UnsetType = UNSET
    start: Seconds = 7200.0
    duration: PositiveSeconds = 3600.0
    hold_s: PositiveSeconds = 600.0
    reserve: NonNegative = 0.1
    alpha_window: PositiveSeconds = 60.0
    cycle_factor: CycleFactor = 1.0


class SimScenarioFile(_Table, kw_only=True):
    """A simulator scenario (``tclfleet simulate``). ``[regulation]``, when the file has one, makes
    it a regulation scenario (its presence is read from the file: the default here documents it)."""

    name: RunName = "scenario"
    description: Text = ""
    seed: Seed = 0                         # everything random is drawn from this seed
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
        if ct.lock_gain * self.time.control_step > 1:
            raise invalid("range", "control.lock_gain",
                          f"lock_gain * control_step must be <= 1 (is {ct.lock_gain * self.time.control_step:g})")


# ================================================================================ fleet scenarios
HOSTING = ("shared", "sessions", "processes")
CHECKERS = ("consensus", "desync", "comfort", "command_safety", "liveness", "accounting", "regulation")
FleetSize = Annotated[int, Meta(ge=1, le=MAX_FLEET)]


class FleetTable(_Table):
    """``[fleet]``: the agents and their gossip graph (``complete`` for n <= 50 only)."""

    n: Annotated[int, Meta(ge=2, le=MAX_FLEET, description="number of agents")]
    id: Name | UnsetType = UNSET           # the fleet's name on the wire (default: the scenario's name)
    hosting: Literal[HOSTING] = "shared"   # type: ignore[valid-type]
    agents_per_worker: FleetSize = 100
    topology: Topology = "ring_chords"
    degree: Degree = 4
    chords: Chords = 1
    rewire: Probability = 0.1
    spawn_pace_s: Annotated[float, Meta(ge=0.0, le=10.0, description="s")] = 0.01

    def __post_init__(self) -> None:
        if self.topology == "complete" and self.n > 50:
            raise invalid("range", "topology", "complete gossip graphs are for n <= 50")


class FleetTcl(_Table):
    """``[tcl]``: each agent's thermostat, drawn per agent index (as in the simulator)."""

    P: PowerDist = 1.66
    Ts: CelsiusDist = 27.0
    delta: DeadbandDist = 3.0
    Ta: CelsiusDist = 32.0
    f: FreqDist = field(default_factory=lambda: [0.0029, 0.0033])
    d: DutyDist = field(default_factory=lambda: [0.422, 0.482])

    def __post_init__(self) -> None:
        _ranges(self, ("P", "Ts", "delta", "Ta", "f", "d"))
        _cycles(self, "must exceed Ts + delta/2 = {:g}")


class FleetLaw(_Table):
    """``[law]``: the agents' switching law. Absent optional keys are left to the agent's defaults."""

    dt: PositiveSeconds = 1.0
    samples_per_tick: Annotated[int, Meta(ge=1, le=1_000_000)] = 10
    phase_mode: PhaseMode = "locked"
    lock_gain: NonNegative = 0.02          # lock_gain * dt * samples_per_tick <= 1
    max_rate_dev: RateDev = 0.3
    guard: bool = True
    guard_margin: NonNegative = 0.5
    min_on: Lockout | UnsetType = UNSET
    min_off: Lockout | UnsetType = UNSET
    arc_edges: ArcEdges | UnsetType = UNSET
    arc_anchor: ArcAnchor | UnsetType = UNSET
    cycle_factor: CycleFactor | UnsetType = UNSET
    reg_hold: Positive | UnsetType = UNSET
    reg_reserve: NonNegative | UnsetType = UNSET   # <= guard_margin

    def __post_init__(self) -> None:
        if self.reg_reserve is not UNSET and self.reg_reserve > self.guard_margin:
            raise invalid("range", "reg_reserve", f"must be <= guard_margin = {self.guard_margin:g}")
        if self.lock_gain * self.dt * self.samples_per_tick > 1:
            raise invalid("range", "lock_gain", "lock_gain * dt * samples_per_tick must be <= 1")


class FleetConsensus(_Table):
    algorithm: Literal["ratio", "laplace"] = "ratio"
    gossip_period_s: Annotated[float, Meta(ge=0.005, le=3600.0, description="s")] = 0.1


class FleetClock(_Table):
    speedup: Annotated[float, Meta(gt=0.0, le=1e5, description="fleet s per wall s")] = 25.0


class FleetTelemetry(_Table):
    rate_hz: Annotated[float, Meta(gt=0.0, le=100.0, description="Hz")] = 4.0


class FleetCoordinator(_Table):
    ttl_s: PositiveSeconds = 10.0
    resign_every_s: PositiveSeconds = 2.0   # < ttl_s

    def __post_init__(self) -> None:
        if self.resign_every_s >= self.ttl_s:
            raise invalid("range", "resign_every_s", "must be shorter than coordinator.ttl_s")


class FleetPhase(_Table):
    """A ``[[phases]]`` entry: from ``t_s`` on, the fleet runs in ``mode`` (α in [0, 2π] optional)."""

    t_s: Seconds
    mode: Mode = "desync"
    alpha: Angle | UnsetType = UNSET


# ----------------------------------------------------------------------------- the nemesis faults
class _Fault(_Table, tag_field="fault", kw_only=True):
    """A ``[[nemesis]]`` entry: at ``t_s`` (< duration_s), the fault named by ``fault``, with its
    own keys (tclfleet/fleet/nemesis.py). Counts are at most fleet.n."""

    t_s: Seconds


class LinksFault(_Fault, tag="links"):
    duration_s: Seconds | UnsetType = UNSET
    drop: Probability | UnsetType = UNSET
    delay_ms: Ms | UnsetType = UNSET
    jitter_ms: Ms | UnsetType = UNSET
    dist: Literal["uniform", "normal"] | UnsetType = UNSET
    dup: Probability | UnsetType = UNSET
    reorder: Probability | UnsetType = UNSET
    reorder_ms: Ms | UnsetType = UNSET


class PartitionFault(_Fault, tag="partition"):
    duration_s: Seconds | UnsetType = UNSET
    fraction: Probability | UnsetType = UNSET


class KillFault(_Fault, tag="kill"):
    count: FleetSize | UnsetType = UNSET
    restart_after_s: Seconds | UnsetType = UNSET


class KillWorkerFault(_Fault, tag="kill_worker"):
    count: FleetSize | UnsetType = UNSET


class StopFault(_Fault, tag="stop"):
    count: FleetSize | UnsetType = UNSET
    duration_s: Seconds | UnsetType = UNSET


class RouterRestartFault(_Fault, tag="router_restart"):
    down_s: Seconds | UnsetType = UNSET


class CoordinatorRestartFault(_Fault, tag="coordinator_restart"):
    down_s: Seconds | UnsetType = UNSET


class SkewFault(_Fault, tag="skew"):
    count: FleetSize | UnsetType = UNSET
    duration_s: Seconds | UnsetType = UNSET
    offset_s: Annotated[float, Meta(ge=-3600.0, le=3600.0, description="s")] | UnsetType = UNSET
    skew_ppm: SkewPpm | UnsetType = UNSET


class ChurnFault(_Fault, tag="churn"):
    leave: FleetSize | UnsetType = UNSET
    join: FleetSize | UnsetType = UNSET


class ForgeFault(_Fault, tag="forge"):
    count: FleetSize | UnsetType = UNSET


NEMESIS_FAULTS = (LinksFault, PartitionFault, KillFault, KillWorkerFault, StopFault, RouterRestartFault,
                  CoordinatorRestartFault, SkewFault, ChurnFault, ForgeFault)
NemesisFault = (LinksFault | PartitionFault | KillFault | KillWorkerFault | StopFault | RouterRestartFault
                | CoordinatorRestartFault | SkewFault | ChurnFault | ForgeFault)


def fault_kind(e: Struct) -> str:
    """The ``fault`` name of a nemesis entry."""
    return e.__struct_config__.tag


def fault_params(e: Struct) -> dict[str, Any]:
    """The keys a nemesis entry gives, besides ``t_s`` and ``fault``."""
    return {k: getattr(e, k) for k in e.__struct_fields__ if k != "t_s" and getattr(e, k) is not UNSET}


class FleetCheckers(_Table):
    """``[checkers]``: which checkers judge the run, and their thresholds."""

    enabled: Annotated[list[Literal[CHECKERS]], Meta(max_length=len(CHECKERS))] = field(  # type: ignore[valid-type]
        default_factory=lambda: list(CHECKERS))
    consensus_eps: Positive = 1e-6
    converge_within_s: PositiveSeconds = 20.0
    settle_s: Seconds = 20.0
    desync_margin_pct: NonNegative = 8.0
    comfort_dm_per_h_max: NonNegative = 30.0
    liveness_gap_s: PositiveSeconds = 5.0
    accounting_slack: NonNegative = 0.0
    regulation_min_composite: Probability = 0.9
    regulation_settle_s: Seconds = 5.0


class FleetRouter(_Table):
    """``[router]``: ``count`` routers started for the run, or an existing one's ``endpoint``."""

    endpoint: Annotated[str, Meta(max_length=256)] | None = None   # a Zenoh endpoint "tcp/127.0.0.1:7447"
    count: Annotated[int, Meta(ge=1, le=16)] = 1

    def __post_init__(self) -> None:
        if self.endpoint is not None and "/" not in self.endpoint:
            raise invalid("schema", "endpoint", "expected a Zenoh endpoint like 'tcp/127.0.0.1:7447'")
        if self.endpoint is not None and self.count != 1:
            raise invalid("range", "count", "an existing router.endpoint means count = 1")


class FleetZenoh(_Table):
    """``[zenoh]``. The lease is how long a silent session stays declared: long leases spare 2,000
    processes on 2 cores their keep-alives, but a SIGSTOPped agent is noticed only when its lease
    runs out. ``aggregate``: one wildcard declaration per session (DESIGN.md §7)."""

    lease_s: Annotated[float, Meta(ge=1.0, le=3600.0, description="s")] = 10.0
    lean_runtime: bool = False
    aggregate: bool = False


class FleetRegulation(_Table):
    """``[regulation]``: the signal the fleet follows in its ``mode = "regulate"`` phases (only then:
    the reader refuses the table otherwise). ``signal``: "pjm", "pjm:YYYY-MM-DD:HH" or a CSV path."""

    signal: Text = "pjm"
    capacity: Capacity = 0.1
    capacity_kW: CapacityKW | UnsetType = UNSET
    period_s: PositiveSeconds = 2.0


class FleetScenarioFile(_Table, kw_only=True):
    """A fleet-harness scenario (``tclfleet fleet run``): the workload, the phase schedule and
    the nemesis schedule."""

    name: Name = "fleet"                     # run folder name
    description: Text = ""
    seed: Seed = 0
    duration_s: PositiveSeconds              # wall seconds after every agent is live
    fleet: FleetTable
    tcl: FleetTcl = field(default_factory=FleetTcl)
    law: FleetLaw = field(default_factory=FleetLaw)
    consensus: FleetConsensus = field(default_factory=FleetConsensus)
    clock: FleetClock = field(default_factory=FleetClock)
    telemetry: FleetTelemetry = field(default_factory=FleetTelemetry)
    coordinator: FleetCoordinator = field(default_factory=FleetCoordinator)
    phases: Annotated[list[FleetPhase], Meta(min_length=1, max_length=MAX_PHASES)] = field(
        default_factory=lambda: [FleetPhase(t_s=0.0)])
    nemesis: Annotated[list[NemesisFault], Meta(max_length=MAX_NEMESIS)] = []
    checkers: FleetCheckers = field(default_factory=FleetCheckers)
    router: FleetRouter = field(default_factory=FleetRouter)
    zenoh: FleetZenoh = field(default_factory=FleetZenoh)
    regulation: FleetRegulation = field(default_factory=FleetRegulation)

    def __post_init__(self) -> None:
        n = self.fleet.n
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
