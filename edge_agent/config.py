"""Agent configuration: a TOML file, command-line flags on top, and a Zenoh JSON5 file.

TOML layout (every key optional except ``agent.id``; see ``edge_agent/examples/agent.toml``)::

    [agent]      id, fleet, neighbours = [...], seed, initial_mode = "free" | "sync",
                 state_dir (last accepted command/signal seq, kept across restarts)
    [tcl]        P, Ts, delta, Ta, and either (f, d) or (R, C); T0, theta0 (default: seeded draw)
    [law]        dt, samples_per_tick, phase_mode, lock_gain, max_rate_dev, guard, guard_margin,
                 min_on, min_off ("auto" or s), arc_edges, cycle_factor, reg_hold, reg_reserve
    [consensus]  algorithm = "ratio" | "laplace" | "wmsr", gossip_period_s, laplace_step, f_byzantine
    [clock]      epoch (unix s; default: start of the agent's worker process), speedup
    [telemetry]  rate_hz
    [command]    key_file (key material lives in files only: ``tclfleet keys new``)
    [harness]    control = "off" | "open" | "signed", key_file, max_clock_offset_s, max_clock_skew_ppm
    [zenoh]      config (path to a JSON5 file), mode, connect = [...], listen = [...]
    [faults]     see edge_agent/faults.py
    [io]         backend = "emulated" | "device", relay, indoor, outdoor, safety, watchdog (edge_agent.io)
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
from msgspec import UNSET

from edge_agent.law import LawConfig, natural_cycle, rc_from_cycle
from tclbase.errors import ConfigError
from tclbase.schema import SchemaError, convert, read_toml, to_python
from tclbase.schema.configs import AgentFile, DefencesTable
from tclbase.schema.io import IoTable

from .faults import FaultSpec, FaultSpecError

# Harness control (ctl frames: fault injection, neighbour lists). "off": ignored (counted as
# drop_ctl_disabled), the production default; "open": plain ctl frames are obeyed (the fleet
# harness and the emulator, behind an ACL); "signed": only ctl frames signed with the harness key
# (edge_agent.envelope, kind "ctl") are obeyed.
HARNESS_CONTROL = ("off", "open", "signed")
MAX_CLOCK_OFFSET_DEFAULT_S = 5.0      # largest clock fault a ctl frame may inject, by default
MAX_CLOCK_SKEW_DEFAULT_PPM = 500.0



@dataclass
class AgentConfig:
    """Everything one agent needs. Frequencies in Hz, temperatures in °C, power in kW."""

    id: str
    fleet: str = "default"
    neighbours: list[str] = field(default_factory=list)
    seed: int = 0
    initial_mode: str = "sync"
    # TCL (defaults: the paper's Case 1 centre)
    P: float = 1.66
    Ts: float = 27.0
    delta: float = 3.0
    Ta: float = 32.0
    f: float | None = 0.0031
    d: float | None = 0.452
    R: float | None = None
    C: float | None = None
    T0: float | None = None
    theta0: float | None = None
    law: LawConfig = field(default_factory=LawConfig)
    algorithm: str = "ratio"
    gossip_period_s: float = 0.05
    laplace_step: float = 0.1
    f_byzantine: int = 1          # W-MSR: faulty neighbours tolerated (edge_agent.resilient)
    epoch: float | None = None
    speedup: float = 1.0
    telemetry_hz: float = 1.0
    hello_period_s: float = 30.0  # the hello is repeated this often (0: once, at start) ([telemetry] hello_period_s)
    command_key: bytes | None = None      # HMAC-SHA256 fleet secret (with command_kid) ...
    command_kid: str | None = None
    command_key_file: str | None = None   # ... or a key file of ``tclfleet keys new`` (edge_agent.fleetkeys)
    command_next_key_file: str | None = None   # the key a rotation moves to, provisioned ahead ([command] next_key_file)
    state_dir: str | None = None  # persists the last accepted seq per kind (replays after a restart)
    faults: FaultSpec = field(default_factory=FaultSpec)
    totals: bool = False          # gossip the regulation totals with the frequency ([consensus] totals)
    f_band: tuple[float, float] = (0.5, 2.0)   # plausible consensus frequency, × own f ([consensus] f_band)
    gossip_reliability: str = "reliable"       # [consensus] gossip_reliability: "reliable" | "best_effort"
    defences: DefencesTable = field(default_factory=DefencesTable)   # [consensus.defences], used as declared
    harness_control: str = "off"              # [harness] control: "off" | "open" | "signed"
    harness_key_file: str | None = None       # [harness] key_file: key verifying signed ctl frames
    max_clock_offset_s: float = MAX_CLOCK_OFFSET_DEFAULT_S   # bound on ctl clock faults (|offset_s|)
    max_clock_skew_ppm: float = MAX_CLOCK_SKEW_DEFAULT_PPM   # bound on ctl clock faults (|skew_ppm|)
    io: IoTable = field(default_factory=IoTable)   # [io]: relay and sensors (edge_agent.io), used as declared
    # the weather this TCL's building sees (edge_agent.agent_weather: series, Ta_mean, offset, scale,
    # solar[, Ta_lo, Ta_hi, step_s]); None: the constant Ta. The fleet harness gives it (tclfleet.fleet.weather)
    weather: dict | None = None

    def __post_init__(self) -> None:
        if isinstance(self.law, dict):         # a worker spec carries it as its [law] table
            try:
                self.law = msgspec.convert(self.law, LawConfig)
            except msgspec.ValidationError as e:
                raise ConfigError(f"law: {e}") from None
        if isinstance(self.defences, dict):    # a worker spec carries it as a map
            try:
                self.defences = msgspec.convert(self.defences, DefencesTable)
            except msgspec.ValidationError as e:
                raise ConfigError(f"consensus.defences: {e}") from None
        if isinstance(self.io, dict):          # a worker spec carries it as a map
            try:
                self.io = convert(self.io, IoTable, "io")
            except SchemaError as e:
                raise ConfigError(str(e)) from None
        # every single-field type and limit is declared once, in the file's tables
        # (tclbase.schema.configs): an AgentConfig made in code is checked against them too
        try:
            convert(to_python(self._as_tables()), AgentFile, "agent config")
        except SchemaError as e:
            raise ConfigError(str(e)) from None
        self.f_band = (float(self.f_band[0]), float(self.f_band[1]))
        try:
            self.law.validate()
        except ValueError as e:
            raise ConfigError(f"law: {e}") from None
        try:   # the natural cycle (f, d) and the thermal constants (R, C) determine each other
            if self.R is not None and self.C is not None:
                f, d = natural_cycle(self.R, self.C, self.P, self.Ta, self.Ts, self.delta)
                self.f, self.d = float(f), float(d)
            elif self.f is not None and self.d is not None:
                R, C = rc_from_cycle(self.f, self.d, self.P, self.Ta, self.Ts, self.delta)
                self.R, self.C = float(R), float(C)
            else:
                raise ValueError("give either (f, d) or (R, C)")
        except ValueError as e:
            raise ConfigError(f"tcl: {e}") from None
        # "auto" lock-outs: 60 s, or half this TCL's shorter natural run (LED "TCLs": a fraction of a second)
        self.law = self.law.resolved(self.d, self.f)
        rng = np.random.default_rng([self.seed, *self.id.encode()])
        if self.T0 is None:
            lo, hi = self.Ts - self.delta / 2, self.Ts + self.delta / 2
            self.T0 = float(rng.uniform(lo, hi))
        if self.theta0 is None:
            self.theta0 = float(rng.uniform(0, 2 * np.pi))
        if self.command_key is not None and len(self.command_key) < 16:
            raise ConfigError("command key must be at least 16 bytes")

    def _as_tables(self) -> dict[str, Any]:
        """This config as the tables of an agent file (what :class:`AgentFile` checks)."""
        law = self.law.as_table()
        return {
            "agent": {"id": self.id, "fleet": self.fleet, "neighbours": list(self.neighbours), "seed": self.seed,
                      "initial_mode": self.initial_mode, "state_dir": self.state_dir},
            "tcl": {"P": self.P, "Ts": self.Ts, "delta": self.delta, "Ta": self.Ta, "f": self.f, "d": self.d,
                    "R": self.R, "C": self.C, "T0": self.T0, "theta0": self.theta0},
            "law": law,
            "consensus": {"algorithm": self.algorithm, "gossip_period_s": self.gossip_period_s,
                          "laplace_step": self.laplace_step, "f_byzantine": self.f_byzantine, "totals": self.totals,
                          "gossip_reliability": self.gossip_reliability,
                          "defences": msgspec.structs.asdict(self.defences),
                          "f_band": list(self.f_band) if isinstance(self.f_band, (list, tuple)) else self.f_band},
            "clock": {"epoch": self.epoch, "speedup": self.speedup},
            "telemetry": {"rate_hz": self.telemetry_hz, "hello_period_s": self.hello_period_s},
            "command": {"key_file": self.command_key_file, "kid": self.command_kid,
                        "next_key_file": self.command_next_key_file},
            "harness": {"control": self.harness_control, "key_file": self.harness_key_file,
                        "max_clock_offset_s": self.max_clock_offset_s, "max_clock_skew_ppm": self.max_clock_skew_ppm},
            "io": msgspec.to_builtins(self.io),
        }


_KEY_HEX = ("[command] key_hex is no longer supported: key material lives in files only. Write the key with "
            "`tclfleet keys new --out fleet.key` (give agents fleet.key.pub) and set [command] key_file instead")


def load_toml(path: str | Path, kind: type = AgentFile) -> dict[str, Any]:
    """Read an agent TOML file (or, with ``kind=FaultsFile``, a faults file), rejecting unknown
    sections and keys and every value outside its declaration (:mod:`tclbase.schema.configs`).
    Returns the parsed map, for command-line flags to be merged into before :func:`agent_config`."""
    try:
        data = read_toml(path)
        if isinstance(data.get("command"), dict) and "key_hex" in data["command"]:
            raise ConfigError(f"{path}: {_KEY_HEX}")
        if kind is AgentFile and "agent" not in data:   # flags may still give the id: check the rest
            convert({**data, "agent": {"id": "x"}}, kind, str(path))
        else:
            convert(data, kind, str(path))
    except SchemaError as e:
        raise ConfigError(str(e)) from None
    return data


def agent_config(data: dict[str, Any], base_dir: Path | None = None) -> AgentConfig:
    """Build an :class:`AgentConfig` from the parsed TOML sections (plus flag overrides merged in)."""
    if isinstance(data.get("command"), dict) and "key_hex" in data["command"]:
        raise ConfigError(_KEY_HEX)
    try:
        f = convert(data, AgentFile, "agent config")
    except SchemaError as e:
        raise ConfigError(str(e)) from None

    def path(p: str | None) -> str | None:
        """A path from the TOML, relative to the file's folder (``None`` when absent)."""
        if p is None:
            return None
        q = Path(p)
        return str(base_dir / q if base_dir is not None and not q.is_absolute() else q)
    t, c, a, h = f.tcl, f.consensus, f.agent, f.harness
    if t.R is not None and t.f is UNSET and t.d is UNSET:
        fd = {"f": None, "d": None}          # the natural cycle follows from (R, C)
    else:
        fd = {k: getattr(t, k) for k in ("f", "d") if getattr(t, k) is not UNSET}
    try:
        return AgentConfig(
            id=a.id, fleet=a.fleet, neighbours=list(a.neighbours), seed=a.seed, initial_mode=a.initial_mode,
            state_dir=path(a.state_dir), law=f.law,
            faults=FaultSpec.from_dict(f.faults), P=t.P, Ts=t.Ts, delta=t.delta, Ta=t.Ta, R=t.R, C=t.C, T0=t.T0,
            theta0=t.theta0, **fd, algorithm=c.algorithm, gossip_period_s=c.gossip_period_s,
            laplace_step=c.laplace_step, f_byzantine=c.f_byzantine, totals=c.totals, f_band=tuple(c.f_band),
            gossip_reliability=c.gossip_reliability, defences=c.defences,
            epoch=f.clock.epoch, speedup=f.clock.speedup, telemetry_hz=f.telemetry.rate_hz,
            hello_period_s=f.telemetry.hello_period_s, command_kid=f.command.kid,
            command_key_file=path(f.command.key_file), command_next_key_file=path(f.command.next_key_file),
            harness_control=h.control, harness_key_file=path(h.key_file),
            max_clock_offset_s=h.max_clock_offset_s, max_clock_skew_ppm=h.max_clock_skew_ppm,
            io=_io_paths(f.io, path), weather=None if f.weather is None else agent_weather(f.weather, a.seed, base_dir))
    except FaultSpecError as e:
        raise ConfigError(f"faults: {e}") from None


def agent_weather(tab, seed: int, base_dir: Path | None = None) -> dict[str, Any]:
    """The configuration's ``weather`` (:mod:`edge_agent.agent_weather`) from an agent file's
    ``[weather]`` table: the series read once (:func:`tclbase.weather.load_weather`; a TMY file
    needs pvlib, the ``[sim]`` extra; a CSV ``t_s,Ta[,ghi]`` does not) and this building's
    coefficients — a number as given, a ``[lo, hi]`` drawn from the agent's ``seed`` (as a fleet
    draws them, :meth:`tclbase.weather.BuildingWeather.draw`). Errors name ``weather``."""
    from tclbase.weather import BuildingWeather, WeatherError, load_weather

    from .agent_weather import WEATHER_STEP_S

    try:
        series = load_weather(tab, base_dir)
        b = BuildingWeather.draw(series, tab, 1, seed, min(86400.0, float(series.t_s[-1])))
    except WeatherError as e:
        raise ConfigError(str(e)) from None
    return {"series": series.as_table(), "Ta_mean": float(b.Ta_mean), "offset": float(b.offset[0]),
            "scale": float(b.scale[0]), "solar": float(b.solar[0]), "step_s": WEATHER_STEP_S}



def _io_paths(io: IoTable, path) -> IoTable:
    """The ``[io]`` table with its file paths relative to the agent file's folder."""
    rep = msgspec.structs.replace
    return rep(io, indoor=rep(io.indoor, path=path(io.indoor.path)),
               outdoor=rep(io.outdoor, path=path(io.outdoor.path)))
