"""The agent's TOML file, declared once (``tclfleet agent -c agent.toml``; ``edge_agent.config``
builds its :class:`~edge_agent.config.AgentConfig` from it, and checks every AgentConfig made in
code against the same tables).

Every key is optional except ``agent.id``; absent keys take the defaults shown (``absent``: the
agent derives it — the TCL's natural cycle from (f, d) or (R, C), its initial temperature and
phase from the seed). ``edge_agent/examples/agent.toml`` is a complete example.
"""

from __future__ import annotations

from typing import Annotated, Literal

from msgspec import UNSET, Meta, Struct, UnsetType, field

from .core import invalid
from .faults import FaultsTable
from .io import IoTable
from .law import LawConfig
from .types import MAX_POWER, Celsius, Name, Names, UnixTime
from .weather import WeatherTable

Path_ = Annotated[str, Meta(min_length=1, max_length=4096, description="path, relative to the file's folder")]


class _Table(Struct, forbid_unknown_fields=True):
    pass


class AgentTable(_Table):
    """``[agent]``: who the agent is and where it keeps its state."""

    id: Annotated[Name, Meta(description="this agent's name (its key expressions)")]
    fleet: Annotated[Name, Meta(description="the fleet's name")] = "default"
    neighbours: Annotated[Names, Meta(description="ids of the agents this one gossips with")] = field(
        default_factory=list)
    seed: Annotated[int, Meta(ge=0, le=2**63 - 1, description="seeds the T0/theta0 draw when absent")] = 0
    initial_mode: Annotated[Literal["free", "sync"], Meta(description="mode before any command")] = "sync"
    state_dir: Annotated[Path_, Meta(description="keeps the last accepted seq per kind across restarts")] | None = None

    def __post_init__(self) -> None:
        if self.id in self.neighbours or len(set(self.neighbours)) != len(self.neighbours):
            raise invalid("schema", "neighbours", "must be distinct and must not include the agent itself")


class TclTable(_Table):
    """``[tcl]``: the thermal model, eq. (1): either the natural cycle (f, d) or (R, C)."""

    P: Annotated[float, Meta(gt=0.0, le=MAX_POWER, description="rated power, kW")] = 1.66
    Ts: Annotated[Celsius, Meta(description="set point, °C")] = 27.0
    delta: Annotated[float, Meta(gt=0.0, le=100.0, description="deadband width, °C")] = 3.0
    Ta: Annotated[Celsius, Meta(description="ambient temperature, °C")] = 32.0
    # the natural cycle; absent: 0.0031 Hz and 0.452 (the paper's Case 1 centre), unless R and C are given
    f: Annotated[float, Meta(gt=0.0, le=1e3, description="natural frequency, Hz")] | None | UnsetType = UNSET
    d: Annotated[float, Meta(gt=0.0, lt=1.0, description="natural duty cycle")] | None | UnsetType = UNSET
    R: Annotated[float, Meta(gt=0.0, le=1e6, description="thermal resistance, °C/kW")] | None = None
    C: Annotated[float, Meta(gt=0.0, le=1e9, description="thermal capacitance, kWh/°C")] | None = None
    T0: Annotated[Celsius, Meta(description="initial temperature, °C (default: seeded draw)")] | None = None
    theta0: Annotated[float, Meta(ge=-1e3, le=1e3, description="initial phase, rad (default: seeded draw)")] | None = None


class DefencesTable(Struct, forbid_unknown_fields=True, frozen=True):
    """``[consensus.defences]``: what bounds one faulty or hostile neighbour (``edge_agent/PROTOCOL.md``
    §3, "What one neighbour can do"). Every check is counted; ``enabled = false`` trusts every
    neighbour, as tclfleet did before (kept to measure what the defences buy)."""

    enabled: Annotated[bool, Meta(description="bound what a neighbour may add; quarantine repeat offenders")] = True
    anchor_tol: Annotated[float, Meta(ge=0.0, le=1.0, description=(
        "the law's frequency stays within this fraction of the coordinator's signed reference (fref)"))] = 0.004
    settle_s: Annotated[float, Meta(ge=0.0, le=3600.0, description=(
        "wall s a round runs before neighbours are judged against the anchor"))] = 5.0
    drift_tol: Annotated[float, Meta(ge=0.0, le=1.0, description=(
        "a settled neighbour whose increments lie this much (relative) farther from the anchor than "
        "the receiver's own estimate commits a violation"))] = 0.002
    violations: Annotated[int, Meta(ge=1, le=1_000_000, description="violations within window_s that quarantine a neighbour")] = 3
    window_s: Annotated[float, Meta(gt=0.0, le=86400.0, description="s")] = 30.0
    quarantine_s: Annotated[float, Meta(ge=0.0, le=86400.0, description="how long a quarantined neighbour stays out, s")] = 60.0
    round_budget: Annotated[int, Meta(ge=1, le=1_000_000, description=(
        "settled rounds one neighbour may interrupt within window_s (more: a violation each)"))] = 5
    silence_s: Annotated[float, Meta(ge=0.0, le=86400.0, description=(
        "a live neighbour that sent nothing of the round for this long leaves it until it speaks (0: never)"))] = 0.0
    totals_tol: Annotated[float, Meta(ge=0.0, le=10.0, description=(
        "gossiped N and baseline must agree with the signed n and base within this fraction, else the "
        "agent takes the proportional share"))] = 0.1
    share_cap: Annotated[float, Meta(gt=0.0, le=1000.0, description=(
        "largest duty offset, as a multiple of the fleet request spread evenly over the signed n "
        "(the honest aggregate stays within base +- share_cap * cap)"))] = 1.5


class ConsensusTable(_Table):
    """``[consensus]``: the frequency consensus, eq. (10) (ratio consensus by default)."""

    algorithm: Annotated[Literal["ratio", "laplace", "wmsr"], Meta(
        description="ratio: exact under loss; laplace: eq. (10); wmsr: tolerates f_byzantine faulty neighbours")] = "ratio"
    gossip_period_s: Annotated[float, Meta(gt=0.0, le=3600.0, description="s")] = 0.05
    laplace_step: Annotated[float, Meta(gt=0.0, lt=1.0, description="ε of eq. (10)")] = 0.1
    f_byzantine: Annotated[int, Meta(ge=0, le=1024, description="W-MSR: faulty neighbours tolerated")] = 1
    totals: Annotated[bool, Meta(description="also gossip the regulation totals (ratio only)")] = False
    gossip_reliability: Annotated[Literal["reliable", "best_effort"], Meta(
        description="best_effort: gossip rides a UDP link when the session has one (loss stays loss)")] = "reliable"
    f_band: Annotated[tuple[Annotated[float, Meta(gt=0.0, le=1.0)], Annotated[float, Meta(ge=1.0, le=1e6)]], Meta(
        description="plausible consensus frequency, × own f; gossip outside is dropped")] = (0.5, 2.0)
    defences: DefencesTable = field(default_factory=DefencesTable)

    def __post_init__(self) -> None:
        if self.totals and self.algorithm != "ratio":
            raise invalid("schema", "totals", "needs consensus.algorithm = 'ratio' (exact sums under loss)")


class ClockTable(_Table):
    """``[clock]``: the fleet clock (the coordinator's commands set it too)."""

    epoch: Annotated[UnixTime, Meta(description="fleet clock zero, unix s (default: the worker's start)")] | None = None
    speedup: Annotated[float, Meta(gt=0.0, le=1e6, description="fleet seconds per wall second")] = 1.0


class TelemetryTable(_Table):
    rate_hz: Annotated[float, Meta(gt=0.0, le=1000.0, description="telemetry frames per wall second")] = 1.0
    hello_period_s: Annotated[float, Meta(ge=0.0, le=86400.0, description="hello repeat, s (0: once)")] = 30.0


class CommandTable(_Table):
    """``[command]``: the key verifying coordinator commands (key material lives in files only)."""

    key_file: Annotated[Path_, Meta(description="a key of `tclfleet keys new` (agents: the .pub)")] | None = None
    kid: Annotated[str, Meta(min_length=1, max_length=64, description="key id (default: the file's)")] | None = None
    next_key_file: Annotated[Path_, Meta(description=(
        "the key a rotation moves to, provisioned ahead (agents: its .pub): commands signed by either "
        "key are obeyed, each key id with its own last seq (counted cmd_next_key)"))] | None = None

    def __post_init__(self) -> None:
        if self.next_key_file is not None and self.key_file is None:
            raise invalid("schema", "next_key_file", "needs key_file (the key in force until the rotation)")


class HarnessTable(_Table):
    """``[harness]``: whether ctl frames (fault injection, neighbour lists) are obeyed: ``off``
    (production), ``open`` (the harness, behind an ACL) or ``signed`` (with the harness key)."""

    control: Annotated[Literal["off", "open", "signed"], Meta(description="whether ctl frames are obeyed")] = "off"
    key_file: Annotated[Path_, Meta(description="the harness's verifying key (control = signed)")] | None = None
    max_clock_offset_s: Annotated[float, Meta(ge=0.0, le=1e9, description="largest clock fault a ctl may inject")] = 5.0
    max_clock_skew_ppm: Annotated[float, Meta(ge=0.0, le=1e5, description="largest clock skew a ctl may inject")] = 500.0

    def __post_init__(self) -> None:
        if self.control == "signed" and not self.key_file:
            raise invalid("schema", "key_file", "harness.control = 'signed' needs the harness's verifying key")


Endpoint = Annotated[str, Meta(min_length=1, max_length=512)]


class ZenohTable(_Table):
    """``[zenoh]``: the session (a JSON5 file, and/or mode and endpoints on top of it)."""

    config: Annotated[Path_, Meta(description="Zenoh JSON5 file (deploy/zenoh/*.json5)")] | None = None
    mode: Annotated[Literal["peer", "client", "router"], Meta(description="overrides the file's mode")] | None = None
    connect: Annotated[list[Endpoint], Meta(max_length=64, description="endpoints to connect to")] = field(
        default_factory=list)
    listen: Annotated[list[Endpoint], Meta(max_length=64, description="endpoints to listen on")] = field(
        default_factory=list)


class AgentFile(_Table):
    """An agent's TOML file."""

    agent: AgentTable
    tcl: Annotated[TclTable, Meta(description="the thermal model")] = field(default_factory=TclTable)
    law: Annotated[LawConfig, Meta(description="the switching law")] = field(default_factory=LawConfig)
    consensus: Annotated[ConsensusTable, Meta(description="frequency consensus")] = field(default_factory=ConsensusTable)
    clock: Annotated[ClockTable, Meta(description="the fleet clock")] = field(default_factory=ClockTable)
    telemetry: Annotated[TelemetryTable, Meta(description="reports")] = field(default_factory=TelemetryTable)
    command: Annotated[CommandTable, Meta(description="coordinator commands")] = field(default_factory=CommandTable)
    harness: Annotated[HarnessTable, Meta(description="ctl frames")] = field(default_factory=HarnessTable)
    zenoh: Annotated[ZenohTable, Meta(description="the Zenoh session")] = field(default_factory=ZenohTable)
    faults: Annotated[FaultsTable, Meta(description="fault injection")] = field(default_factory=FaultsTable)
    io: Annotated[IoTable, Meta(description="relay and sensors (tclbase.schema.io)")] = field(default_factory=IoTable)
    weather: Annotated[WeatherTable, Meta(description=(
        "the weather this TCL's building sees (tclbase.schema.weather): fleet time 0 is the file's start; "
        "a [lo, hi] offset/scale/solar is drawn from [agent] seed"))] | None = None


class FaultsFile(_Table):
    """A file of faults only (``tclfleet agent --faults FILE``)."""

    faults: FaultsTable = field(default_factory=FaultsTable)
