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
"""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from edge_agent.law import LawConfig, natural_cycle, rc_from_cycle

from .faults import FaultSpec, FaultSpecError
from .keys import check_name

LOCKOUT_DEFAULT_S = 60.0   # a real compressor's minimum ON/OFF time
# Harness control (ctl frames: fault injection, neighbour lists). "off": ignored (counted as
# drop_ctl_disabled), the production default; "open": plain ctl frames are obeyed (the fleet
# harness and the emulator, behind an ACL); "signed": only ctl frames signed with the harness key
# (edge_agent.auth, kind "ctl") are obeyed.
HARNESS_CONTROL = ("off", "open", "signed")
MAX_CLOCK_OFFSET_DEFAULT_S = 5.0      # largest clock fault a ctl frame may inject, by default
MAX_CLOCK_SKEW_DEFAULT_PPM = 500.0
# Zenoh's largest reassembled message (transport/link/rx/max_message_size; Zenoh's default is
# 1 GiB): a command of the largest fleet the agents accept (edge_agent.auth.MAX_ENVELOPE_BYTES,
# ≈ 1.13 MiB) with room; every config tclfleet writes or ships sets it.
ZENOH_MAX_MESSAGE_BYTES = 2 << 20


class ConfigError(ValueError):
    """Invalid agent configuration (message names the field)."""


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
    command_key_file: str | None = None   # ... or a key file of ``tclfleet keys new`` (edge_agent.auth)
    state_dir: str | None = None  # persists the last accepted seq per kind (replays after a restart)
    faults: FaultSpec = field(default_factory=FaultSpec)
    lockout_auto: bool = True     # compressor lock-out from the TCL's own cycle (law.min_on/min_off "auto")
    totals: bool = False          # gossip the regulation totals with the frequency ([consensus] totals)
    f_band: tuple[float, float] = (0.5, 2.0)   # plausible consensus frequency, × own f ([consensus] f_band)
    harness_control: str = "off"              # [harness] control: "off" | "open" | "signed"
    harness_key_file: str | None = None       # [harness] key_file: key verifying signed ctl frames
    max_clock_offset_s: float = MAX_CLOCK_OFFSET_DEFAULT_S   # bound on ctl clock faults (|offset_s|)
    max_clock_skew_ppm: float = MAX_CLOCK_SKEW_DEFAULT_PPM   # bound on ctl clock faults (|skew_ppm|)

    def __post_init__(self) -> None:
        try:
            check_name(self.id, "agent id")
            check_name(self.fleet, "fleet name")
            for n in self.neighbours:
                check_name(n, "neighbour id")
        except ValueError as e:
            raise ConfigError(str(e)) from None
        if self.id in self.neighbours or len(set(self.neighbours)) != len(self.neighbours):
            raise ConfigError("neighbours must be distinct and must not include the agent itself")
        if self.initial_mode not in ("free", "sync"):
            raise ConfigError(f"agent.initial_mode must be 'free' or 'sync', got {self.initial_mode!r}")
        if self.algorithm not in ("ratio", "laplace", "wmsr"):
            raise ConfigError(f"consensus.algorithm must be 'ratio', 'laplace' or 'wmsr', got {self.algorithm!r}")
        if type(self.totals) is not bool:
            raise ConfigError(f"consensus.totals must be true or false, got {self.totals!r}")
        if self.totals and self.algorithm != "ratio":
            raise ConfigError("consensus.totals needs consensus.algorithm = 'ratio' (exact sums under loss)")
        fb = self.f_band
        if (not isinstance(fb, (list, tuple)) or len(fb) != 2 or any(type(x) not in (int, float) for x in fb)
                or not (0 < fb[0] <= 1 <= fb[1] < math.inf)):
            raise ConfigError(f"consensus.f_band must be [lo, hi] with 0 < lo <= 1 <= hi (factors of the own "
                              f"frequency), got {fb!r}")
        self.f_band = (float(fb[0]), float(fb[1]))
        if type(self.f_byzantine) is not int or self.f_byzantine < 0:
            raise ConfigError(f"consensus.f_byzantine must be a non-negative int, got {self.f_byzantine!r}")
        for k in ("gossip_period_s", "speedup", "telemetry_hz", "P", "delta"):
            v = getattr(self, k)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"{k} must be a positive number, got {v!r}")
        if not (type(self.hello_period_s) in (int, float) and 0 <= self.hello_period_s <= 86400):
            raise ConfigError(f"telemetry.hello_period_s must be a number of seconds in [0, 86400], got "
                              f"{self.hello_period_s!r}")
        if not 0 < self.laplace_step < 1:
            raise ConfigError(f"consensus.laplace_step must lie in (0, 1), got {self.laplace_step!r}")
        try:
            self.law.validate()
        except ValueError as e:
            raise ConfigError(f"law: {e}") from None
        if self.R is not None and self.C is not None:
            try:
                f, d = natural_cycle(self.R, self.C, self.P, self.Ta, self.Ts, self.delta)
            except ValueError as e:
                raise ConfigError(f"tcl: {e}") from None
            self.f, self.d = float(f), float(d)
        elif self.f is not None and self.d is not None:
            if not (0 < self.f <= 1e3 and 0 < self.d < 1):
                raise ConfigError(f"tcl: need 0 < f <= 1000 Hz and 0 < d < 1, got f={self.f!r}, d={self.d!r}")
            try:
                R, C = rc_from_cycle(self.f, self.d, self.P, self.Ta, self.Ts, self.delta)
            except ValueError as e:
                raise ConfigError(f"tcl: {e}") from None
            self.R, self.C = float(R), float(C)
        else:
            raise ConfigError("tcl: give either (f, d) or (R, C)")
        if self.lockout_auto and self.law.min_on == 0 and self.law.min_off == 0:
            # 60 s, or half this TCL's shorter natural run (LED "TCLs": a fraction of a second)
            lock = min(LOCKOUT_DEFAULT_S, 0.5 * min(self.d, 1 - self.d) / self.f)
            lock = math.floor(lock / self.law.dt + 1e-9) * self.law.dt
            self.law = dataclasses.replace(self.law, min_on=lock, min_off=lock)
        rng = np.random.default_rng([self.seed, *self.id.encode()])
        if self.T0 is None:
            lo, hi = self.Ts - self.delta / 2, self.Ts + self.delta / 2
            self.T0 = float(rng.uniform(lo, hi))
        if self.theta0 is None:
            self.theta0 = float(rng.uniform(0, 2 * np.pi))
        if self.command_key is not None and len(self.command_key) < 16:
            raise ConfigError("command key must be at least 16 bytes")
        if self.harness_control not in HARNESS_CONTROL:
            raise ConfigError(f"harness.control must be one of {HARNESS_CONTROL}, got {self.harness_control!r}")
        if self.harness_control == "signed" and not self.harness_key_file:
            raise ConfigError("harness.control = 'signed' needs harness.key_file (the harness's verifying key)")
        for k, hi in (("max_clock_offset_s", 1e9), ("max_clock_skew_ppm", 1e5)):
            v = getattr(self, k)
            if type(v) not in (int, float) or not math.isfinite(v) or not 0 <= v <= hi:
                raise ConfigError(f"harness.{k} must be a number in [0, {hi:g}], got {v!r}")


_SECTIONS = {
    "agent": {"id", "fleet", "neighbours", "seed", "initial_mode", "state_dir"},
    "tcl": {"P", "Ts", "delta", "Ta", "f", "d", "R", "C", "T0", "theta0"},
    "law": {"dt", "samples_per_tick", "phase_mode", "lock_gain", "max_rate_dev", "guard", "guard_margin",
            "min_on", "min_off", "max_cycles_per_hour", "arc_edges", "cycle_factor", "reg_hold", "reg_reserve", "arc_anchor"},
    "consensus": {"algorithm", "gossip_period_s", "laplace_step", "f_byzantine", "totals", "f_band"},
    "clock": {"epoch", "speedup"},
    "telemetry": {"rate_hz", "hello_period_s"},
    "command": {"key_file", "kid"},
    "harness": {"control", "key_file", "max_clock_offset_s", "max_clock_skew_ppm"},
    "zenoh": {"config", "mode", "connect", "listen", "session"},
    "faults": None,
}


def load_toml(path: str | Path) -> dict[str, Any]:
    """Read an agent TOML file, rejecting unknown sections and keys."""
    try:
        data = tomllib.loads(Path(path).read_text())
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise ConfigError(f"{path}: {e}") from None
    for sec, body in data.items():
        if sec not in _SECTIONS:
            raise ConfigError(f"{path}: unknown section [{sec}]")
        allowed = _SECTIONS[sec]
        if allowed is not None:
            if not isinstance(body, dict):
                raise ConfigError(f"{path}: [{sec}] must be a table")
            bad = set(body) - allowed
            if sec == "command" and "key_hex" in bad:
                raise ConfigError(f"{path}: [command] key_hex is no longer supported: key material lives in files "
                                  "only. Write the key with `tclfleet keys new --out fleet.key` (give agents "
                                  "fleet.key.pub) and set [command] key_file instead")
            if bad:
                raise ConfigError(f"{path}: unknown key(s) in [{sec}]: {sorted(bad)}")
    return data


def agent_config(data: dict[str, Any], base_dir: Path | None = None) -> AgentConfig:
    """Build an :class:`AgentConfig` from the parsed TOML sections (plus flag overrides merged in)."""
    a, t, law, cons = (data.get(k, {}) for k in ("agent", "tcl", "law", "consensus"))
    clock, tm, cmd = (data.get(k, {}) for k in ("clock", "telemetry", "command"))
    if "id" not in a:
        raise ConfigError("agent.id is required")
    if "key_hex" in cmd:
        raise ConfigError("command.key_hex is no longer supported: key material lives in files only "
                          "(`tclfleet keys new`, then command.key_file)")
    def path(table: dict, key: str, where: str) -> str | None:
        """A path from the TOML, relative to the file's folder (``None`` when absent)."""
        if table.get(key) is None:
            return None
        if not isinstance(table[key], str) or not table[key]:
            raise ConfigError(f"{where}.{key} must be a path, got {table[key]!r}")
        p = Path(table[key])
        return str(base_dir / p if base_dir is not None and not p.is_absolute() else p)
    key_file = path(cmd, "key_file", "command")
    state_dir = path(a, "state_dir", "agent")
    hs = data.get("harness", {})
    harness_key = path(hs, "key_file", "harness")
    try:
        faults = FaultSpec.from_dict(data.get("faults"))
    except FaultSpecError as e:
        raise ConfigError(f"faults: {e}") from None
    law = dict(law)
    auto = all(law.get(k, "auto") == "auto" for k in ("min_on", "min_off"))
    for k in ("min_on", "min_off"):
        if law.get(k) == "auto":
            law.pop(k)
    try:
        lc = LawConfig(**law)
    except TypeError as e:
        raise ConfigError(f"law: {e}") from None
    kw: dict[str, Any] = dict(id=a["id"], fleet=a.get("fleet", "default"), neighbours=list(a.get("neighbours", [])),
                              seed=a.get("seed", 0), initial_mode=a.get("initial_mode", "sync"), law=lc,
                              faults=faults, command_kid=cmd.get("kid"), command_key_file=key_file,
                              state_dir=state_dir, lockout_auto=auto,
                              harness_control=hs.get("control", "off"), harness_key_file=harness_key)
    for k in ("max_clock_offset_s", "max_clock_skew_ppm"):
        if k in hs:
            kw[k] = hs[k]
    for k in ("P", "Ts", "delta", "Ta", "f", "d", "R", "C", "T0", "theta0"):
        if k in t:
            kw[k] = t[k]
    if "R" in t:
        kw.setdefault("f", None)
        kw.setdefault("d", None)
    for src, dst in (("algorithm", "algorithm"), ("gossip_period_s", "gossip_period_s"),
                     ("laplace_step", "laplace_step"), ("f_byzantine", "f_byzantine"), ("totals", "totals"),
                     ("f_band", "f_band")):
        if src in cons:
            kw[dst] = cons[src]
    if "epoch" in clock:
        kw["epoch"] = float(clock["epoch"])
    if "speedup" in clock:
        kw["speedup"] = clock["speedup"]
    if "rate_hz" in tm:
        kw["telemetry_hz"] = tm["rate_hz"]
    if "hello_period_s" in tm:
        kw["hello_period_s"] = tm["hello_period_s"]
    try:
        return AgentConfig(**kw)
    except TypeError as e:
        raise ConfigError(str(e)) from None


def zenoh_config(path: str | Path | None = None, mode: str | None = None, connect: list[str] | None = None,
                 listen: list[str] | None = None):
    """A ``zenoh.Config`` from an optional JSON5 file, with fleet-safe settings forced on top.

    Shared memory is switched off (it runs out at a few hundred sessions per host); Zenoh's
    largest reassembled message is capped at :data:`ZENOH_MAX_MESSAGE_BYTES`; multicast
    scouting is off unless the file turns it on explicitly, so tests and fleets never discover
    strangers on the LAN."""
    import zenoh

    if path:
        try:
            cfg = zenoh.Config.from_file(str(path))
        except Exception as e:  # zenoh raises ZError with the parser's message
            raise ConfigError(f"zenoh config {path}: {e}") from None
    else:
        cfg = zenoh.Config()
        cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("transport/shared_memory/enabled", "false")
    try:
        mm = int(json.loads(cfg.get_json("transport/link/rx/max_message_size")))
    except Exception:
        mm = 1 << 30
    if mm > ZENOH_MAX_MESSAGE_BYTES:   # never larger than what tclfleet needs (bounded before trusted)
        cfg.insert_json5("transport/link/rx/max_message_size", str(ZENOH_MAX_MESSAGE_BYTES))
    if mode:
        if mode not in ("peer", "client", "router"):
            raise ConfigError(f"zenoh mode must be peer, client or router, got {mode!r}")
        cfg.insert_json5("mode", json.dumps(mode))
    if connect:
        cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if listen:
        cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
    return cfg
