"""Fleet-run scenario files (TOML): the workload, the phase schedule and the nemesis schedule.

The file format is declared once, in :class:`tclbase.schema.fleet.FleetScenarioFile`; this
module decodes a file against it (in full, before anything starts; errors name the field, exit
code 2 from the CLI) and builds the runtime :class:`FleetScenario`.
``tclfleet/scenarios/fleet_*.toml`` are examples; docs/fleet.md has the reference.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from msgspec import UNSET
from msgspec.structs import asdict

from tclbase.schema.configs import DefencesTable
from tclbase.schema.fleet import (
    CHECKERS,
    HOSTING,
    FleetCheckers,
    FleetDevices,
    FleetHosts,
    FleetRegulation,
    FleetScenarioFile,
)
from tclbase.schema.law import LawConfig
from tclbase.schema.nemesis import FAULT_KINDS, fault_kind, fault_params
from tclbase.schema.scenarios import angle, bounds
from tclbase.schema.weather import WeatherTable
from tclfleet.sim.scenario import Dist, ScenarioError, decode, read_toml

FAULTS = {kind: set(keys) for kind, keys in FAULT_KINDS.items()}   # fault: its keys (besides t_s, fault)
__all__ = ["CHECKERS", "FAULTS", "HOSTING", "Fault", "FleetScenario", "Phase", "load_fleet_scenario",
           "parse_fleet_scenario"]


@dataclass
class Phase:
    t_s: float
    mode: str
    alpha: float | None


@dataclass
class Fault:
    t_s: float
    fault: str
    params: dict[str, Any]

    @property
    def duration_s(self) -> float:
        return float(self.params.get("duration_s", self.params.get("down_s", 0.0)))


@dataclass
class FleetScenario:
    name: str
    seed: int
    duration_s: float
    fleet_id: str
    n: int
    hosting: str
    agents_per_worker: int
    topology: str
    topo_opts: dict[str, float]
    spawn_pace_s: float
    tcl: dict[str, Dist]
    law: LawConfig                  # the agents' [law] table, as declared (lock-outs may be "auto")
    algorithm: str
    gossip_period_s: float
    speedup: float
    telemetry_hz: float
    ttl_s: float
    resign_every_s: float
    slot_hold_s: float              # [coordinator] slot_hold_s, fleet s (coordinator.slots.SlotBook)
    phases: list[Phase]
    nemesis: list[Fault]
    checkers: FleetCheckers         # [checkers]: which judge the run, their limits
    router_endpoint: str | None
    routers: int = 1
    lease_s: float = 10.0
    lean_runtime: bool = False
    aggregate: bool = False      # [zenoh] aggregate: one wildcard declaration per session (Zenoh aggregation)
    transport: str = "agent"     # [zenoh] transport: agent (per-agent keys) or host (edge_agent.host_transport)
    description: str = ""
    source: dict[str, Any] = field(default_factory=dict)
    regulation: FleetRegulation | None = None   # [regulation], when a phase regulates
    hosts: FleetHosts | None = None             # [hosts]: emulated hosts
    defences: DefencesTable = field(default_factory=DefencesTable)   # [consensus.defences] for every agent
    law_given: frozenset[str] = frozenset()    # the [law] keys the file gives (the rest are the law's defaults)
    weather: WeatherTable | None = None        # [weather]; None: every agent at its constant tcl.Ta
    weather_dir: str = ""                      # relative weather files are read from the scenario's folder
    io: str = "emulated"                       # [fleet] io: emulated, or mock_devices (tclfleet.fleet.devices)
    devices: FleetDevices | None = None        # [devices] with io = mock_devices (absent: its defaults)

    def fleet_weather(self):
        """The run's :class:`tclfleet.fleet.weather.FleetWeather` (read and drawn once, kept on the
        object, not a field), or ``None``."""
        if self.weather is None:
            return None
        fw = self.__dict__.get("_fleet_weather")
        if fw is None:
            from .weather import FleetWeather, run_span_s
            fw = self.__dict__["_fleet_weather"] = FleetWeather.for_scenario(
                self.weather, self.weather_dir, [self.draw_tcl(i) for i in range(self.n)], self.seed,
                run_span_s(self.duration_s, self.n, self.speedup), self.name)
        return fw

    def host_of(self, i: int) -> int:
        """The emulated host of agent ``i`` (0 without [hosts])."""
        if self.hosts is None:
            return 0
        k = self.hosts.count
        return i % k if self.hosts.spread == "round_robin" else min(k - 1, i * k // max(self.n, 1))

    def regulation_spec(self) -> dict[str, Any] | None:
        """``[regulation]`` as the coordinator's spec carries it (absent keys: ``None``), or ``None``."""
        if self.regulation is None:
            return None
        return {k: None if v is UNSET else v for k, v in asdict(self.regulation).items()}

    @property
    def totals(self) -> bool:
        """Agents gossip the regulation totals when any phase regulates."""
        return any(p.mode == "regulate" for p in self.phases)

    def agent_ids(self) -> list[str]:
        return [f"a{i}" for i in range(self.n)]

    def draw_tcl(self, i: int) -> dict[str, float]:
        """TCL parameters of agent ``i``, from a generator seeded by ``(seed, i)``: the same agent
        gets the same thermostat whatever the fleet size, joiners included."""
        rng = np.random.default_rng([self.seed, i])
        return {k: float(d.sample(rng, 1)[0]) for k, d in sorted(self.tcl.items())}


def parse_fleet_scenario(raw: dict[str, Any], source: str = "") -> FleetScenario:
    """Validate a fleet scenario mapping (as loaded from TOML) and return a :class:`FleetScenario`."""
    f = decode(raw, FleetScenarioFile, source)
    fl, lw = f.fleet, f.law
    n = fl.n
    phases = [Phase(p.t_s, p.mode, None if p.alpha is UNSET else angle(p.alpha, n)) for p in f.phases]
    nemesis = sorted((Fault(e.t_s, fault_kind(e), fault_params(e)) for e in f.nemesis), key=lambda e: e.t_s)
    regulation = None
    if any(p.mode == "regulate" for p in phases):
        rg = f.regulation
        from coordinator.regsignal import SignalError, parse_signal
        try:
            parse_signal(rg.signal)
        except SignalError as e:
            raise ScenarioError("regulation.signal", rg.signal, str(e), source) from None
        regulation = rg
    elif "regulation" in raw:
        raise ScenarioError("regulation", raw["regulation"], "needs a phase with mode = 'regulate'", source)
    if f.zenoh.transport == "host" and fl.hosting != "shared":
        raise ScenarioError("zenoh.transport", "host", f"needs fleet.hosting = 'shared', not {fl.hosting!r}", source)
    sc = FleetScenario(name=f.name, seed=f.seed, duration_s=f.duration_s, fleet_id=f.name if fl.id is UNSET else fl.id,
                       n=n, hosting=fl.hosting, agents_per_worker=fl.agents_per_worker, topology=fl.topology,
                       topo_opts={"k": fl.degree, "chords": fl.chords, "p": fl.rewire}, spawn_pace_s=fl.spawn_pace_s,
                       tcl={k: Dist(*bounds(v)) for k, v in asdict(f.tcl).items()}, law=lw,
                       algorithm=f.consensus.algorithm, gossip_period_s=f.consensus.gossip_period_s,
                       speedup=f.clock.speedup, telemetry_hz=f.telemetry.rate_hz, ttl_s=f.coordinator.ttl_s,
                       resign_every_s=f.coordinator.resign_every_s, slot_hold_s=f.coordinator.slot_hold_s,
                       phases=phases, nemesis=nemesis,
                       checkers=f.checkers, router_endpoint=f.router.endpoint,
                       routers=f.router.count, lease_s=f.zenoh.lease_s, lean_runtime=f.zenoh.lean_runtime,
                       aggregate=f.zenoh.aggregate, transport=f.zenoh.transport, description=f.description,
                       regulation=regulation, source=raw,
                       hosts=f.hosts, defences=f.consensus.defences,
                       law_given=frozenset(raw.get("law") or ()),
                       weather=None if f.weather is UNSET else f.weather,
                       weather_dir=str(Path(source).parent) if source and f.weather is not UNSET else "",
                       io=fl.io, devices=(f.devices if f.devices is not UNSET else FleetDevices())
                       if fl.io == "mock_devices" else None)
    sc.fleet_weather()   # a weather file that cannot be read or does not cover the run: an error now, naming it
    return sc


def load_fleet_scenario(path: str | Path) -> FleetScenario:
    """Read and validate a fleet scenario TOML file."""
    return parse_fleet_scenario(read_toml(path), str(path))
