"""The fleet harness's scenario file (``tclfleet fleet run``, :class:`FleetScenarioFile`), declared
once: the workload (``[fleet]``, ``[tcl]``, the agents' ``[law]``, ``[consensus]``, clock, telemetry,
coordinator), the phase schedule, the nemesis schedule (one class per fault kind, in :mod:`.nemesis`), the checkers' limits, the router, Zenoh and
emulated hosts. The simulator's file and the types both share are in :mod:`.scenarios`; rules that tie
keys together are in ``__post_init__`` (:func:`~tclbase.schema.core.invalid` names their field).
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

from msgspec import UNSET, Meta, UnsetType, field

from .configs import DefencesTable
from .coordinator import CommandsTable, SlotHold
from .core import invalid
from .frames import Mode
from .io import SafetyTable
from .law import LawConfig
from .nemesis import MAX_HOSTS, NET_FAULTS, FleetSize, NemesisFault
from .scenarios import (
    MAX_FLEET,
    MAX_NEMESIS,
    MAX_PHASES,
    Angle,
    Capacity,
    CapacityKW,
    CelsiusDist,
    Chords,
    DeadbandDist,
    Degree,
    DutyDist,
    FreqDist,
    PowerDist,
    Seed,
    Text,
    Topology,
    _angle,
    _cycles,
    _ranges,
    _Table,
)
from .types import Name, NonNegative, Positive, PositiveSeconds, Probability, Seconds
from .weather import WeatherTable

HOSTING = ("shared", "sessions", "processes")
# what the agents switch and measure: their thermal models (emulated), or device agents on mock pins
# wired to emulated rooms in their worker processes (tclfleet.fleet.devices)
FLEET_IO = ("emulated", "mock_devices")
MAX_DEVICES_PER_WORKER = 26    # a Raspberry Pi's header: BCM 2..27, one relay pin per agent
CHECKERS = ("consensus", "desync", "comfort", "command_safety", "liveness", "accounting", "regulation", "byzantine",
            "lockout")
# byzantine judges runs with hostile agents only, lockout device fleets only: each named where it applies
DEFAULT_CHECKERS = tuple(c for c in CHECKERS if c not in ("byzantine", "lockout"))


class FleetTable(_Table):
    """``[fleet]``: the agents and their gossip graph (``complete`` for n <= 50 only)."""

    n: Annotated[int, Meta(ge=2, le=MAX_FLEET, description="number of agents")]
    id: Annotated[Name | UnsetType, Meta(description="the fleet's name in its key expressions (absent: the scenario's name)")] = UNSET
    hosting: Annotated[Literal[HOSTING], Meta(description="shared: agents share their worker's Zenoh session; sessions: a session per agent; processes: a process per agent")] = "shared"
    io: Annotated[Literal[FLEET_IO], Meta(description=(
        "emulated: each agent's thermal model is its TCL; mock_devices: device agents ([io] backend = device: a relay "
        "on gpiozero's mock pins, a DS18B20 read through w1thermsensor), each wired to an emulated room in its worker "
        "process ([devices]; at most 26 agents per worker)"))] = "emulated"
    agents_per_worker: Annotated[FleetSize, Meta(description="agents per worker process (shared, sessions)")] = 100
    topology: Annotated[Topology, Meta(description="the gossip graph (complete: n <= 50)")] = "ring_chords"
    degree: Annotated[Degree, Meta(description="random_regular / small_world degree")] = 4
    chords: Annotated[Chords, Meta(description="ring_chords: chords per node")] = 1
    rewire: Annotated[Probability, Meta(description="small_world: rewiring probability")] = 0.1
    spawn_pace_s: Annotated[float, Meta(ge=0.0, le=10.0, description="pause between starting two workers, s")] = 0.01

    def __post_init__(self) -> None:
        if self.topology == "complete" and self.n > 50:
            raise invalid("range", "topology", "complete gossip graphs are for n <= 50")
        if self.io == "mock_devices" and self.hosting != "processes" and self.agents_per_worker > MAX_DEVICES_PER_WORKER:
            raise invalid("range", "agents_per_worker", f"io = 'mock_devices' hosts at most {MAX_DEVICES_PER_WORKER} "
                          "agents per worker (one relay pin each on a Pi's header, BCM 2..27)")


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
    # the coordinator's own [commands] slot_hold_s: rule, unit and default declared there once
    slot_hold_s: SlotHold = CommandsTable().slot_hold_s

    def __post_init__(self) -> None:
        if self.resign_every_s >= self.ttl_s:
            raise invalid("range", "resign_every_s", "must be shorter than coordinator.ttl_s")


class FleetPhase(_Table):
    """A ``[[phases]]`` entry: from ``t_s`` on, the fleet runs in ``mode`` (α in [0, 2π] optional)."""

    t_s: Annotated[Seconds, Meta(description="from this time on, s (increasing)")]
    mode: Annotated[Mode, Meta(description="the fleet's operating mode")] = "desync"
    alpha: Annotated[Angle | UnsetType, Meta(description="α, rad, in [0, 2π] (optional)")] = UNSET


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
    instead of thousands; ``edge_agent.host_transport``). Only with ``hosting = "shared"``."""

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


class FleetDevices(_Table):
    """``[devices]`` (only with ``fleet.io = "mock_devices"``): the mock devices of a device fleet.
    Each agent of a worker gets the relay pin BCM 2 + its place in the worker on gpiozero's
    MockFactory and a DS18B20 in the worker's fake ``/sys/bus/w1/devices`` (the run folder's
    ``w1/<worker>``); the worker keeps the agents' rooms (``edge_agent.io.bench``: eq. (1) exact
    between the pin's recorded switches): the pin drives the room, the room rewrites the sensor's
    file every ``write_s``. ``safety``:
    overrides of the agents' ``[io.safety]`` (declared there; device s = wall s x clock.speedup)
    over the harness's own: poll_s 0.2, max_age_s 60, stuck_s 300, fault_timeout_s 600, stall_s 60
    (what a 20x fleet on a loaded 2-core machine holds), the other keys at [io.safety]'s defaults."""

    write_s: Annotated[float, Meta(ge=0.001, le=10.0, description="each room rewrites its sensor file this often, wall s")] = 0.1
    safety: Annotated[SafetyTable | UnsetType, Meta(description=(
        "overrides of the agents' [io.safety]; a key absent: the harness's (poll_s 0.2, max_age_s 60, stuck_s 300, "
        "fault_timeout_s 600, stall_s 60), else [io.safety]'s default"))] = UNSET


class FleetScenarioFile(_Table, kw_only=True):
    """A fleet-harness scenario (``tclfleet fleet run``): the workload, the phase schedule and
    the nemesis schedule."""

    name: Annotated[Name, Meta(description="run folder name; the fleet's id by default")] = "fleet"
    description: Annotated[Text, Meta(description="free text")] = ""
    seed: Annotated[Seed, Meta(description="seeds each agent's thermostat draw (with its index)")] = 0
    duration_s: Annotated[PositiveSeconds, Meta(description="wall seconds after every agent is live")]
    fleet: FleetTable
    tcl: FleetTcl = field(default_factory=FleetTcl)
    law: Annotated[LawConfig, Meta(description="the agents' switching law: their [law] table")] = field(default_factory=LawConfig)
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
    weather: Annotated[WeatherTable | UnsetType, Meta(description="the outdoor temperature each agent sees (absent: the constant tcl.Ta)")] = UNSET
    devices: Annotated[FleetDevices | UnsetType, Meta(description="with fleet.io = mock_devices: the mock devices (absent: the defaults)")] = UNSET

    def __post_init__(self) -> None:
        n = self.fleet.n
        devices = self.fleet.io == "mock_devices"
        if self.devices is not UNSET and not devices:
            raise invalid("schema", "devices", "needs fleet.io = 'mock_devices'")
        if "lockout" in self.checkers.enabled and not devices:
            raise invalid("schema", "checkers.enabled", "lockout judges the relay pins of fleet.io = 'mock_devices'")
        if devices and self.weather is not UNSET:
            raise invalid("schema", "weather", "not with fleet.io = 'mock_devices' (each room's ambient is its tcl.Ta)")
        k = self.hosts.count if self.hosts is not None else 0
        if self.hosts is not None and (self.router.endpoint is not None or self.router.count != 1):
            raise invalid("schema", "router", "with [hosts], each host runs its own router")
        for i, e in enumerate(self.nemesis):
            kind = e.__struct_config__.tag
            if kind in NET_FAULTS and self.hosts is None:
                raise invalid("schema", f"nemesis[{i}].fault", f"{kind} needs a [hosts] table")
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
