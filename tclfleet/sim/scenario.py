"""Scenario files (TOML) for the population simulator: reading, validation, sampling.

The file format is declared once, in :class:`tclbase.schema.scenarios.SimScenarioFile` (tables,
keys, types, ranges, defaults, limits); this module decodes a file against it and builds the
runtime :class:`Scenario`. A bad file raises :class:`ScenarioError` naming the field and the value
(the CLI turns it into exit code 2). See ``tclfleet/scenarios/*.toml`` and docs/simulator.md's scenario
reference for examples.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field, make_dataclass
from pathlib import Path
from typing import Any, TypeVar, get_args

import numpy as np
from msgspec import UNSET
from msgspec.structs import asdict, fields

from tclbase.schema.core import SchemaError, convert, lookup
from tclbase.schema.law import LawConfig, LawSettings
from tclbase.schema.scenarios import Law, SimRegulation, SimScenarioFile, Topology, angle, bounds
from tclbase.schema.weather import WeatherTable

LAWS, TOPOLOGIES = get_args(Law), get_args(Topology)
T = TypeVar("T")


class ScenarioError(SchemaError):
    """A scenario field is missing, unknown, of the wrong type or out of range (or a file cannot be
    read). ``field`` is the dotted path (also ``path``), ``value`` what the file gave there, ``why``
    the message; ``str(e)`` reads ``"[<source>: ]scenario field '<field>' = <value>: <why>"``."""

    def __init__(self, fieldname: str, value: Any, why: str, source: str = "", reason: str = "schema") -> None:
        super().__init__(why, fieldname, reason, source)
        self.field, self.value, self.why = fieldname, value, why
        shown = repr(value)
        shown = shown if len(shown) <= 200 else shown[:197] + "..."
        self.args = ("".join((f"{source}: " if source else "", f"scenario field '{fieldname}' = {shown}: {why}")),)


def decode(raw: Any, type_: type[T], source: str = "") -> T:
    """``raw`` (a parsed TOML file) validated against a declaration of
    :mod:`tclbase.schema.scenarios`; a mismatch raises :class:`ScenarioError` naming the field."""
    try:
        return convert(raw, type_, source)
    except SchemaError as e:
        value = lookup(raw, f".{e.path}") if e.path else raw
        raise ScenarioError(e.path or "<root>", value, e.message, source, e.reason) from None


@dataclass
class Dist:
    """A fixed value or a uniform range ``[lo, hi]``."""

    lo: float
    hi: float

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        if self.lo == self.hi:
            return np.full(n, self.lo)
        return rng.uniform(self.lo, self.hi, n)


@dataclass
class Phase:
    """One entry of the control schedule, in force from ``t`` seconds on."""

    t: float
    alpha: float
    consensus: bool
    lock: bool


# The ``[regulation]`` table, how a regulation run is set up (``tclfleet regulate``): the fields
# and defaults of its declaration (:class:`~tclbase.schema.scenarios.SimRegulation` says what they
# mean); an absent ``capacity_kW`` is None.
Regulation = make_dataclass("Regulation", [(f.name, f.type, field(default=None if f.default is UNSET else f.default))
                                           for f in fields(SimRegulation)])
Regulation.__module__ = __name__      # pickled with the Scenario (make_dataclass takes module= from Python 3.12)


@dataclass
class Scenario:
    name: str
    seed: int
    n: int
    law: str
    params: dict[str, Dist]
    T0: str | float
    phase0: str
    W: float
    topology: str
    topo_opts: dict[str, float]
    slots: str
    law_settings: LawConfig          # [control]'s law settings on the [time] clock; lock-outs may be "auto"
    schedule: list[Phase]
    omega: Dist | None
    K: float
    duration: float
    dt: float
    control_step: float
    output_every: float
    steady_after: float
    engine: str
    sample_tcls: int
    description: str = ""
    source: dict[str, Any] = field(default_factory=dict)
    regulation: Regulation | None = None
    weather: WeatherTable | None = None   # [weather]; None: the constant ambient of [fleet] Ta
    weather_dir: str = ""                 # relative weather files are read from the scenario's folder

    @property
    def samples_per_tick(self) -> int:
        return int(round(self.control_step / self.dt))


def _d(v: Any) -> Dist:
    return Dist(*bounds(v))


#: keys of ``[regulation]`` that are the law's settings, now written once in ``[control]``
MOVED_TO_CONTROL = {"hold_s": "reg_hold", "reserve": "reg_reserve", "cycle_factor": "cycle_factor"}


def parse_scenario(raw: dict[str, Any], source: str = "") -> Scenario:
    """Validate a scenario mapping (as loaded from TOML) and return a :class:`Scenario`."""
    reg = raw.get("regulation") if isinstance(raw, dict) else None
    for old, new in MOVED_TO_CONTROL.items():
        if isinstance(reg, dict) and old in reg:
            raise ScenarioError(f"regulation.{old}", reg[old], f"a setting of the law: write it as control.{new} "
                                "(the law's settings live in [control], declared once)", source)
    f = decode(raw, SimScenarioFile, source)
    fl, ct, ku, tm = f.fleet, f.control, f.kuramoto, f.time
    n = fl.n
    keys = ("P", "Ts", "delta", "Ta") + (("R", "C") if fl.R is not UNSET else ("f", "d"))
    params = {k: _d(getattr(fl, k)) for k in keys}
    alpha_default = angle(ct.alpha, n)
    schedule = [Phase(e.t, alpha_default if e.alpha is UNSET else angle(e.alpha, n), e.consensus, e.lock)
                for e in ct.schedule]
    if not schedule or schedule[0].t > 0:
        schedule.insert(0, Phase(0.0, alpha_default, True, True))
    if fl.law == "kuramoto" and ku.alpha is not UNSET:
        schedule = [Phase(0.0, angle(ku.alpha, n), True, True)]

    regulation = None
    if "regulation" in raw:
        rg = f.regulation
        if fl.law != "da":
            raise ScenarioError("fleet.law", fl.law, "a [regulation] scenario needs the DA law ('da')", source)
        regulation = Regulation(**{k: None if v is UNSET else v for k, v in asdict(rg).items()})

    law_settings = LawConfig(**{k: getattr(ct, k) for k in LawSettings.__struct_fields__}, dt=tm.dt,
                             samples_per_tick=int(round(tm.control_step / tm.dt)))
    return Scenario(name=f.name, seed=f.seed, n=n, law=fl.law, params=params, T0=fl.T0, phase0=fl.phase0, W=ct.W,
                    topology=ct.topology, topo_opts={"k": float(ct.degree), "chords": float(ct.chords), "p": ct.rewire},
                    slots=ct.slots, law_settings=law_settings, schedule=schedule,
                    omega=None if ku.omega is UNSET else _d(ku.omega), K=ku.K, duration=tm.duration, dt=tm.dt,
                    control_step=tm.control_step, output_every=tm.output_every, steady_after=tm.steady_after,
                    engine=tm.engine, sample_tcls=min(f.output.sample_tcls, n), description=f.description,
                    source=raw, regulation=regulation, weather=None if f.weather is UNSET else f.weather,
                    weather_dir=str(Path(source).parent) if source and f.weather is not UNSET else "")


def read_toml(path: str | Path) -> dict[str, Any]:
    """A TOML file as a mapping; unreadable or invalid files raise :class:`ScenarioError`."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise ScenarioError("<file>", str(path), f"cannot read: {e.strerror}", reason="malformed") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError("<file>", str(path), f"not valid TOML: {e}", reason="malformed") from None


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario TOML file."""
    return parse_scenario(read_toml(path), str(path))
