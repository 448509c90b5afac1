"""Scenario files (TOML) for the population simulator: schema, validation, sampling.

Every field is checked before anything runs; a bad file raises :class:`ScenarioError` naming the
field and the value (the CLI turns it into exit code 2). See ``tclfleet/scenarios/*.toml`` and
the README's scenario reference for examples.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

LAWS = ("da", "hysteresis", "kuramoto")
TOPOLOGIES = ("complete", "ring", "ring_chords", "random_regular", "small_world")


class ScenarioError(ValueError):
    """A scenario field is missing, unknown, of the wrong type or out of range."""

    def __init__(self, fieldname: str, value: Any, why: str) -> None:
        self.field, self.value, self.why = fieldname, value, why
        super().__init__(f"scenario field '{fieldname}' = {value!r}: {why}")


def parse_angle(v: Any, n: int, fieldname: str) -> float:
    """An angle in rad: a number, or a string ``"2pi/N"``, ``"pi/2"``, ``"pi/500"``, ``"0"``."""
    if isinstance(v, bool):
        raise ScenarioError(fieldname, v, "expected an angle (number or e.g. '2pi/N')")
    if isinstance(v, (int, float)):
        x = float(v)
    elif isinstance(v, str):
        expr = v.replace(" ", "").lower()
        num, _, den = expr.partition("/")
        mult = 1.0
        if num.endswith("pi"):
            head = num[:-2]
            try:
                mult = math.pi * (float(head) if head else 1.0)
            except ValueError:
                raise ScenarioError(fieldname, v, "expected an angle like '2pi/N' or 'pi/2'") from None
        else:
            try:
                mult = float(num)
            except ValueError:
                raise ScenarioError(fieldname, v, "expected an angle like '2pi/N' or 'pi/2'") from None
        if den:
            if den == "n":
                div = float(n)
            else:
                try:
                    div = float(den)
                except ValueError:
                    raise ScenarioError(fieldname, v, "denominator must be a number or N") from None
            if div == 0:
                raise ScenarioError(fieldname, v, "division by zero")
            mult /= div
        x = mult
    else:
        raise ScenarioError(fieldname, v, "expected an angle (number or e.g. '2pi/N')")
    if not math.isfinite(x):
        raise ScenarioError(fieldname, v, "must be finite")
    return x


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


@dataclass
class Regulation:
    """The ``[regulation]`` table: how a regulation run is set up (``tclfleet regulate``).

    ``capacity`` is a fraction of the fleet's baseline ``Σ P d`` (or ``capacity_kW`` absolute);
    the signal starts at ``start`` s (the fleet converges and desynchronises before) and lasts
    ``duration`` s. ``hold_s`` and ``reserve`` are the law's flexibility settings; ``alpha_window``
    is how often the α baseline re-solves the delay calculator.
    """

    capacity: float = 0.1
    capacity_kW: float | None = None
    start: float = 7200.0
    duration: float = 3600.0
    hold_s: float = 600.0
    reserve: float = 0.1
    alpha_window: float = 60.0
    cycle_factor: float = 1.0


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
    phase_mode: str
    lock_gain: float
    max_rate_dev: float
    guard: bool
    guard_margin: float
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
    min_on: float | str = "auto"      # compressor lock-out, s ("auto": see lockout_seconds)
    min_off: float | str = "auto"
    arc_edges: str = "retreat"
    arc_anchor: str = "centre"        # where an ON arc sits on its phase: "centre" (eq. 11) or "start"
    regulation: Regulation | None = None

    @property
    def samples_per_tick(self) -> int:
        return int(round(self.control_step / self.dt))


_TOP = {"name", "description", "seed", "fleet", "control", "kuramoto", "time", "output", "regulation"}
_FLEET = {"n", "law", "P", "Ts", "delta", "Ta", "f", "d", "R", "C", "T0", "phase0"}
_CONTROL = {"W", "topology", "degree", "chords", "rewire", "alpha", "slots", "phase_mode", "lock_gain",
            "max_rate_dev", "guard", "guard_margin", "schedule", "min_on", "min_off", "arc_edges", "arc_anchor"}
_REGULATION = {"capacity", "capacity_kW", "start", "duration", "hold_s", "reserve", "alpha_window", "cycle_factor"}
_KURAMOTO = {"omega", "K", "alpha"}
_TIME = {"duration", "dt", "control_step", "output_every", "steady_after", "engine"}
_OUTPUT = {"sample_tcls"}


def _table(d: dict, key: str, allowed: set[str], prefix: str) -> dict:
    v = d.get(key, {})
    if not isinstance(v, dict):
        raise ScenarioError(f"{prefix}{key}", v, "expected a table")
    for k in v:
        if k not in allowed:
            raise ScenarioError(f"{prefix}{key}.{k}", v[k], f"unknown key; allowed: {sorted(allowed)}")
    return v


def _num(tab: dict, key: str, fieldname: str, default: Any = None, *, positive: bool = False,
         nonneg: bool = False, lo: float | None = None, hi: float | None = None, integer: bool = False,
         open_lo: bool = False, open_hi: bool = False) -> Any:
    if key not in tab:
        if default is None:
            raise ScenarioError(fieldname, None, "required field is missing")
        return default
    v = tab[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ScenarioError(fieldname, v, "expected a number")
    if integer and (not isinstance(v, int)):
        raise ScenarioError(fieldname, v, "expected an integer")
    x = float(v)
    if not math.isfinite(x):
        raise ScenarioError(fieldname, v, "must be finite (no NaN/inf)")
    if positive and x <= 0:
        raise ScenarioError(fieldname, v, "must be > 0")
    if nonneg and x < 0:
        raise ScenarioError(fieldname, v, "must be >= 0")
    if lo is not None and (x < lo or (open_lo and x == lo)):
        raise ScenarioError(fieldname, v, f"must be {'>' if open_lo else '>='} {lo}")
    if hi is not None and (x > hi or (open_hi and x == hi)):
        raise ScenarioError(fieldname, v, f"must be {'<' if open_hi else '<='} {hi}")
    return int(v) if integer else x


def _dist(tab: dict, key: str, fieldname: str, default: float | None = None, *, positive: bool = False,
          open01: bool = False) -> Dist | None:
    if key not in tab:
        return None if default is None else Dist(default, default)
    v = tab[key]
    vals = v if isinstance(v, list) else [v]
    if isinstance(v, list) and len(v) != 2:
        raise ScenarioError(fieldname, v, "a range must be [lo, hi]")
    out = []
    for x in vals:
        if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(float(x)):
            raise ScenarioError(fieldname, v, "expected a finite number or [lo, hi]")
        x = float(x)
        if positive and x <= 0:
            raise ScenarioError(fieldname, v, "must be > 0")
        if open01 and not (0 < x < 1):
            raise ScenarioError(fieldname, v, "must lie in (0, 1)")
        out.append(x)
    if len(out) == 2 and out[0] > out[1]:
        raise ScenarioError(fieldname, v, "inverted range: lo > hi")
    return Dist(out[0], out[-1])


def _choice(tab: dict, key: str, fieldname: str, choices: tuple[str, ...], default: str) -> str:
    v = tab.get(key, default)
    if not isinstance(v, str) or v not in choices:
        raise ScenarioError(fieldname, v, f"must be one of {list(choices)}")
    return v


def _bool(tab: dict, key: str, fieldname: str, default: bool) -> bool:
    v = tab.get(key, default)
    if not isinstance(v, bool):
        raise ScenarioError(fieldname, v, "expected true or false")
    return v


def parse_scenario(raw: dict[str, Any]) -> Scenario:
    """Validate a scenario mapping (as loaded from TOML) and return a :class:`Scenario`."""
    if not isinstance(raw, dict):
        raise ScenarioError("<root>", raw, "expected a table")
    for k in raw:
        if k not in _TOP:
            raise ScenarioError(k, raw[k], f"unknown key; allowed: {sorted(_TOP)}")
    name = raw.get("name", "scenario")
    if not isinstance(name, str) or not name or any(c in name for c in "/\\\0"):
        raise ScenarioError("name", name, "expected a non-empty string without path separators")
    desc = raw.get("description", "")
    if not isinstance(desc, str):
        raise ScenarioError("description", desc, "expected a string")
    seed = _num(raw, "seed", "seed", 0, integer=True, nonneg=True)
    fl = _table(raw, "fleet", _FLEET, "")
    if "fleet" not in raw:
        raise ScenarioError("fleet", None, "required table is missing")
    n = _num(fl, "n", "fleet.n", integer=True, lo=1)
    if n > 10_000_000:
        raise ScenarioError("fleet.n", n, "must be <= 10,000,000")
    law = _choice(fl, "law", "fleet.law", LAWS, "da")
    params: dict[str, Dist] = {}
    params["P"] = _dist(fl, "P", "fleet.P", positive=True) or _missing("fleet.P")
    params["Ts"] = _dist(fl, "Ts", "fleet.Ts") or _missing("fleet.Ts")
    params["delta"] = _dist(fl, "delta", "fleet.delta", positive=True) or _missing("fleet.delta")
    params["Ta"] = _dist(fl, "Ta", "fleet.Ta") or _missing("fleet.Ta")
    has_fd = "f" in fl or "d" in fl
    has_rc = "R" in fl or "C" in fl
    if has_fd and has_rc:
        raise ScenarioError("fleet.R", fl.get("R"), "give either (f, d) or (R, C), not both")
    if has_rc:
        params["R"] = _dist(fl, "R", "fleet.R", positive=True) or _missing("fleet.R")
        params["C"] = _dist(fl, "C", "fleet.C", positive=True) or _missing("fleet.C")
    else:
        params["f"] = _dist(fl, "f", "fleet.f", positive=True) or _missing("fleet.f")
        params["d"] = _dist(fl, "d", "fleet.d", open01=True) or _missing("fleet.d")
        Tmax_hi = params["Ts"].hi + params["delta"].hi / 2
        if params["Ta"].lo <= Tmax_hi:
            raise ScenarioError("fleet.Ta", fl.get("Ta"), f"must exceed Ts + delta/2 = {Tmax_hi:g} for the TCL to cycle")
    T0 = fl.get("T0", "band")
    if not (T0 == "band" or (isinstance(T0, (int, float)) and not isinstance(T0, bool) and math.isfinite(T0))):
        raise ScenarioError("fleet.T0", T0, "expected 'band' or a finite temperature")
    phase0 = _choice(fl, "phase0", "fleet.phase0", ("random", "zero"), "random")

    ct = _table(raw, "control", _CONTROL, "")
    W = _num(ct, "W", "control.W", 0.0, nonneg=True)
    topology = _choice(ct, "topology", "control.topology", TOPOLOGIES, "complete")
    topo_opts = {"k": float(_num(ct, "degree", "control.degree", 4, integer=True, lo=2)),
                 "chords": float(_num(ct, "chords", "control.chords", 1, integer=True, nonneg=True)),
                 "p": _num(ct, "rewire", "control.rewire", 0.1, lo=0, hi=1)}
    alpha_default = parse_angle(ct.get("alpha", "2pi/N"), n, "control.alpha")
    slots = _choice(ct, "slots", "control.slots", ("random", "index", "balanced"), "random")
    lockout = {}
    for key in ("min_on", "min_off"):
        v = ct.get(key, "auto")
        lockout[key] = v if v == "auto" else _num(ct, key, f"control.{key}", nonneg=True)
    arc_edges = _choice(ct, "arc_edges", "control.arc_edges", ("retreat", "centred"), "retreat")
    arc_anchor = _choice(ct, "arc_anchor", "control.arc_anchor", ("centre", "start"), "centre")
    phase_mode = _choice(ct, "phase_mode", "control.phase_mode", ("locked", "absolute"), "locked")
    lock_gain = _num(ct, "lock_gain", "control.lock_gain", 0.01, nonneg=True)
    max_rate_dev = _num(ct, "max_rate_dev", "control.max_rate_dev", 0.2, lo=0, hi=1, open_hi=True)
    guard = _bool(ct, "guard", "control.guard", True)
    guard_margin = _num(ct, "guard_margin", "control.guard_margin", 0.5, nonneg=True)
    sched_raw = ct.get("schedule", [])
    if not isinstance(sched_raw, list):
        raise ScenarioError("control.schedule", sched_raw, "expected an array of tables")
    schedule: list[Phase] = []
    for i, e in enumerate(sched_raw):
        fn = f"control.schedule[{i}]"
        if not isinstance(e, dict):
            raise ScenarioError(fn, e, "expected a table {t, alpha, consensus, lock}")
        for k in e:
            if k not in {"t", "alpha", "consensus", "lock"}:
                raise ScenarioError(f"{fn}.{k}", e[k], "unknown key; allowed: ['alpha', 'consensus', 'lock', 't']")
        t = _num(e, "t", f"{fn}.t", nonneg=True)
        if schedule and t <= schedule[-1].t:
            raise ScenarioError(f"{fn}.t", t, "schedule times must increase")
        a = parse_angle(e["alpha"], n, f"{fn}.alpha") if "alpha" in e else alpha_default
        schedule.append(Phase(t, a, _bool(e, "consensus", f"{fn}.consensus", True), _bool(e, "lock", f"{fn}.lock", True)))
    if not schedule or schedule[0].t > 0:
        schedule.insert(0, Phase(0.0, alpha_default, True, True))

    ku = _table(raw, "kuramoto", _KURAMOTO, "")
    omega = _dist(ku, "omega", "kuramoto.omega", positive=True)
    if law == "kuramoto" and omega is None:
        raise ScenarioError("kuramoto.omega", None, "required for law = 'kuramoto'")
    K = _num(ku, "K", "kuramoto.K", 0.267, nonneg=True)
    if law == "kuramoto" and "alpha" in ku:
        a = parse_angle(ku["alpha"], n, "kuramoto.alpha")
        schedule = [Phase(0.0, a, True, True)]

    tm = _table(raw, "time", _TIME, "")
    if "time" not in raw:
        raise ScenarioError("time", None, "required table is missing")
    duration = _num(tm, "duration", "time.duration", positive=True)
    dt = _num(tm, "dt", "time.dt", 1.0, positive=True)
    control_step = _num(tm, "control_step", "time.control_step", 10.0 * dt, positive=True)
    m = control_step / dt
    if abs(m - round(m)) > 1e-9 or round(m) < 1:
        raise ScenarioError("time.control_step", control_step, f"must be a whole multiple of time.dt = {dt:g}")
    if duration < control_step:
        raise ScenarioError("time.duration", duration, f"must be at least one control step ({control_step:g} s)")
    if duration / dt > 5e8:
        raise ScenarioError("time.duration", duration, "more than 5e8 samples; raise time.dt")
    output_every = _num(tm, "output_every", "time.output_every", control_step, positive=True)
    if abs(output_every / control_step - round(output_every / control_step)) > 1e-9 or output_every < control_step:
        raise ScenarioError("time.output_every", output_every, f"must be a whole multiple of time.control_step = {control_step:g}")
    steady_after = _num(tm, "steady_after", "time.steady_after", duration / 2, nonneg=True)
    if steady_after >= duration:
        raise ScenarioError("time.steady_after", steady_after, f"must be < time.duration = {duration:g}")
    engine = _choice(tm, "engine", "time.engine", ("events", "stepped"), "events")
    if lock_gain * control_step > 1:
        raise ScenarioError("control.lock_gain", lock_gain, f"lock_gain * control_step must be <= 1 (is {lock_gain * control_step:g})")

    out = _table(raw, "output", _OUTPUT, "")
    sample_tcls = _num(out, "sample_tcls", "output.sample_tcls", 20, integer=True, nonneg=True)

    regulation = None
    if "regulation" in raw:
        rg = _table(raw, "regulation", _REGULATION, "")
        regulation = Regulation(
            capacity=_num(rg, "capacity", "regulation.capacity", 0.1, lo=0, hi=1, open_lo=True),
            capacity_kW=_num(rg, "capacity_kW", "regulation.capacity_kW", positive=True) if "capacity_kW" in rg else None,
            start=_num(rg, "start", "regulation.start", 7200.0, nonneg=True),
            duration=_num(rg, "duration", "regulation.duration", 3600.0, positive=True),
            hold_s=_num(rg, "hold_s", "regulation.hold_s", 600.0, positive=True),
            reserve=_num(rg, "reserve", "regulation.reserve", 0.1, lo=0, hi=guard_margin),
            alpha_window=_num(rg, "alpha_window", "regulation.alpha_window", 60.0, positive=True),
            cycle_factor=_num(rg, "cycle_factor", "regulation.cycle_factor", 1.0, lo=1.0, hi=3.0))
        if law != "da":
            raise ScenarioError("fleet.law", law, "a [regulation] scenario needs the DA law ('da')")

    return Scenario(name=name, seed=seed, n=n, law=law, params=params, T0=T0, phase0=phase0, W=W,
                    topology=topology, topo_opts=topo_opts, slots=slots, phase_mode=phase_mode,
                    lock_gain=lock_gain, max_rate_dev=max_rate_dev, guard=guard, guard_margin=guard_margin,
                    schedule=schedule, omega=omega, K=K, duration=duration, dt=dt, control_step=control_step,
                    output_every=output_every, steady_after=steady_after, engine=engine,
                    sample_tcls=min(sample_tcls, n), description=desc, source=raw,
                    min_on=lockout["min_on"], min_off=lockout["min_off"], arc_edges=arc_edges, arc_anchor=arc_anchor,
                    regulation=regulation)


def _missing(fieldname: str) -> Dist:
    raise ScenarioError(fieldname, None, "required field is missing")


def read_toml(path: str | Path) -> dict[str, Any]:
    """A TOML file as a mapping; unreadable or invalid files raise :class:`ScenarioError`."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise ScenarioError("<file>", str(path), f"cannot read: {e.strerror}") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError("<file>", str(path), f"not valid TOML: {e}") from None


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario TOML file."""
    return parse_scenario(read_toml(path))
