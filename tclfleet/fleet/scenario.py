"""Fleet-run scenario files (TOML): the workload, the phase schedule and the nemesis schedule.

Validated in full before anything starts; errors name the field (exit code 2 from the CLI).
``tclfleet/scenarios/fleet_*.toml`` are examples; the README has the reference.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from edge_agent.keys import NAME_RE
from edge_agent.modes import MODES
from tclfleet.sim.scenario import Dist, ScenarioError, _bool, _choice, _dist, _num, _table, parse_angle, read_toml

HOSTING = ("shared", "sessions", "processes")

FAULTS = {
    # fault: allowed keys (besides t_s, fault)
    "links": {"duration_s", "drop", "delay_ms", "jitter_ms", "dist", "dup", "reorder", "reorder_ms"},
    "partition": {"duration_s", "fraction"},
    "kill": {"count", "restart_after_s"},
    "kill_worker": {"count"},
    "stop": {"count", "duration_s"},
    "router_restart": {"down_s"},
    "coordinator_restart": {"down_s"},
    "skew": {"count", "duration_s", "offset_s", "skew_ppm"},
    "churn": {"leave", "join"},
    "forge": {"count"},
}
CHECKERS = ("consensus", "desync", "comfort", "command_safety", "liveness", "accounting", "regulation")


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
    law: dict[str, Any]
    algorithm: str
    gossip_period_s: float
    speedup: float
    telemetry_hz: float
    ttl_s: float
    resign_every_s: float
    phases: list[Phase]
    nemesis: list[Fault]
    checks: dict[str, Any]
    enabled_checkers: list[str]
    router_endpoint: str | None
    routers: int = 1
    lease_s: float = 10.0
    lean_runtime: bool = False
    aggregate: bool = False      # [zenoh] aggregate: one wildcard declaration per session (DESIGN.md §7)
    description: str = ""
    source: dict[str, Any] = field(default_factory=dict)
    regulation: dict[str, Any] | None = None   # [regulation]: signal, capacity, period_s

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


_TOP = {"name", "description", "seed", "duration_s", "fleet", "tcl", "law", "consensus", "clock", "telemetry",
        "coordinator", "phases", "nemesis", "checkers", "router", "zenoh", "regulation"}


def parse_fleet_scenario(raw: dict[str, Any]) -> FleetScenario:
    if not isinstance(raw, dict):
        raise ScenarioError("<root>", raw, "expected a table")
    for k in raw:
        if k not in _TOP:
            raise ScenarioError(k, raw[k], f"unknown key; allowed: {sorted(_TOP)}")
    name = raw.get("name", "fleet")
    if not isinstance(name, str) or not NAME_RE.match(name):
        raise ScenarioError("name", name, "expected 1-64 characters from [A-Za-z0-9_.-]")
    desc = raw.get("description", "")
    if not isinstance(desc, str):
        raise ScenarioError("description", desc, "expected a string")
    seed = _num(raw, "seed", "seed", 0, integer=True, nonneg=True)
    duration = _num(raw, "duration_s", "duration_s", positive=True)
    fl = _table(raw, "fleet", {"id", "n", "hosting", "agents_per_worker", "topology", "degree", "chords", "rewire",
                               "spawn_pace_s"}, "")
    fleet_id = fl.get("id", name)
    if not isinstance(fleet_id, str) or not NAME_RE.match(fleet_id):
        raise ScenarioError("fleet.id", fleet_id, "expected 1-64 characters from [A-Za-z0-9_.-]")
    n = _num(fl, "n", "fleet.n", integer=True, lo=2, hi=20000)
    hosting = _choice(fl, "hosting", "fleet.hosting", HOSTING, "shared")
    apw = _num(fl, "agents_per_worker", "fleet.agents_per_worker", 100, integer=True, lo=1, hi=20000)
    topology = _choice(fl, "topology", "fleet.topology", ("ring", "ring_chords", "random_regular", "small_world",
                                                          "complete"), "ring_chords")
    if topology == "complete" and n > 50:
        raise ScenarioError("fleet.topology", topology, "complete gossip graphs are for n <= 50")
    topo_opts = {"k": _num(fl, "degree", "fleet.degree", 4, integer=True, lo=2),
                 "chords": _num(fl, "chords", "fleet.chords", 1, integer=True, nonneg=True),
                 "p": _num(fl, "rewire", "fleet.rewire", 0.1, lo=0, hi=1)}
    pace = _num(fl, "spawn_pace_s", "fleet.spawn_pace_s", 0.01, nonneg=True, hi=10)

    tc = _table(raw, "tcl", {"P", "Ts", "delta", "Ta", "f", "d"}, "")
    tcl = {"P": _dist(tc, "P", "tcl.P", 1.66, positive=True), "Ts": _dist(tc, "Ts", "tcl.Ts", 27.0),
           "delta": _dist(tc, "delta", "tcl.delta", 3.0, positive=True), "Ta": _dist(tc, "Ta", "tcl.Ta", 32.0),
           "f": _dist(tc, "f", "tcl.f", None, positive=True) or Dist(0.0029, 0.0033),
           "d": _dist(tc, "d", "tcl.d", None, open01=True) or Dist(0.422, 0.482)}
    if tcl["Ta"].lo <= tcl["Ts"].hi + tcl["delta"].hi / 2:
        raise ScenarioError("tcl.Ta", tc.get("Ta"), "must exceed Ts + delta/2")

    lw = _table(raw, "law", {"dt", "samples_per_tick", "phase_mode", "lock_gain", "max_rate_dev", "guard",
                             "guard_margin", "min_on", "min_off", "arc_edges", "arc_anchor", "cycle_factor",
                             "reg_hold", "reg_reserve"}, "")
    law = {"dt": _num(lw, "dt", "law.dt", 1.0, positive=True),
           "samples_per_tick": _num(lw, "samples_per_tick", "law.samples_per_tick", 10, integer=True, lo=1),
           "phase_mode": _choice(lw, "phase_mode", "law.phase_mode", ("locked", "absolute"), "locked"),
           "lock_gain": _num(lw, "lock_gain", "law.lock_gain", 0.02, nonneg=True),
           "max_rate_dev": _num(lw, "max_rate_dev", "law.max_rate_dev", 0.3, lo=0, hi=1, open_hi=True),
           "guard": _bool(lw, "guard", "law.guard", True),
           "guard_margin": _num(lw, "guard_margin", "law.guard_margin", 0.5, nonneg=True)}
    for key in ("min_on", "min_off"):
        if key in lw:
            law[key] = lw[key] if lw[key] == "auto" else _num(lw, key, f"law.{key}", nonneg=True)
    for key, choices in (("arc_edges", ("retreat", "centred")), ("arc_anchor", ("centre", "start"))):
        if key in lw:
            law[key] = _choice(lw, key, f"law.{key}", choices, choices[0])
    if "cycle_factor" in lw:
        law["cycle_factor"] = _num(lw, "cycle_factor", "law.cycle_factor", lo=1.0, hi=3.0)
    if "reg_hold" in lw:
        law["reg_hold"] = _num(lw, "reg_hold", "law.reg_hold", positive=True)
    if "reg_reserve" in lw:
        law["reg_reserve"] = _num(lw, "reg_reserve", "law.reg_reserve", lo=0.0, hi=law["guard_margin"])
    if law["lock_gain"] * law["dt"] * law["samples_per_tick"] > 1:
        raise ScenarioError("law.lock_gain", law["lock_gain"], "lock_gain * dt * samples_per_tick must be <= 1")
    cs = _table(raw, "consensus", {"algorithm", "gossip_period_s"}, "")
    algorithm = _choice(cs, "algorithm", "consensus.algorithm", ("ratio", "laplace"), "ratio")
    gossip = _num(cs, "gossip_period_s", "consensus.gossip_period_s", 0.1, positive=True, lo=0.005)
    ck = _table(raw, "clock", {"speedup"}, "")
    speedup = _num(ck, "speedup", "clock.speedup", 25.0, positive=True, hi=1e5)
    tm = _table(raw, "telemetry", {"rate_hz"}, "")
    tel = _num(tm, "rate_hz", "telemetry.rate_hz", 4.0, positive=True, hi=100)
    co = _table(raw, "coordinator", {"ttl_s", "resign_every_s"}, "")
    ttl = _num(co, "ttl_s", "coordinator.ttl_s", 10.0, positive=True)
    resign = _num(co, "resign_every_s", "coordinator.resign_every_s", 2.0, positive=True)
    if resign >= ttl:
        raise ScenarioError("coordinator.resign_every_s", resign, "must be shorter than coordinator.ttl_s")

    phases = []
    raw_ph = raw.get("phases", [{"t_s": 0.0, "mode": "desync"}])
    if not isinstance(raw_ph, list) or not raw_ph:
        raise ScenarioError("phases", raw_ph, "expected a non-empty array of tables")
    for i, p in enumerate(raw_ph):
        fn = f"phases[{i}]"
        if not isinstance(p, dict):
            raise ScenarioError(fn, p, "expected a table {t_s, mode, alpha}")
        for k in p:
            if k not in {"t_s", "mode", "alpha"}:
                raise ScenarioError(f"{fn}.{k}", p[k], "unknown key; allowed: ['alpha', 'mode', 't_s']")
        t = _num(p, "t_s", f"{fn}.t_s", nonneg=True)
        if phases and t <= phases[-1].t_s:
            raise ScenarioError(f"{fn}.t_s", t, "phase times must increase")
        mode = _choice(p, "mode", f"{fn}.mode", MODES, "desync")
        alpha = parse_angle(p["alpha"], n, f"{fn}.alpha") if "alpha" in p else None
        if alpha is not None and not 0 <= alpha <= 2 * math.pi:
            raise ScenarioError(f"{fn}.alpha", p["alpha"], "must lie in [0, 2π]")
        phases.append(Phase(t, mode, alpha))

    nemesis = []
    raw_nm = raw.get("nemesis", [])
    if not isinstance(raw_nm, list):
        raise ScenarioError("nemesis", raw_nm, "expected an array of tables")
    for i, e in enumerate(raw_nm):
        fn = f"nemesis[{i}]"
        if not isinstance(e, dict):
            raise ScenarioError(fn, e, "expected a table {t_s, fault, ...}")
        kind = _choice(e, "fault", f"{fn}.fault", tuple(FAULTS), "links")
        if "fault" not in e:
            raise ScenarioError(f"{fn}.fault", None, f"required; one of {sorted(FAULTS)}")
        for k in e:
            if k not in FAULTS[kind] | {"t_s", "fault"}:
                raise ScenarioError(f"{fn}.{k}", e[k], f"unknown key for fault {kind!r}; allowed: {sorted(FAULTS[kind])}")
        t = _num(e, "t_s", f"{fn}.t_s", nonneg=True)
        if t >= duration:
            raise ScenarioError(f"{fn}.t_s", t, f"must be < duration_s = {duration:g}")
        params: dict[str, Any] = {}
        for k in FAULTS[kind]:
            if k in e:
                if k == "dist":
                    params[k] = _choice(e, k, f"{fn}.{k}", ("uniform", "normal"), "uniform")
                elif k in ("count", "leave", "join"):
                    params[k] = _num(e, k, f"{fn}.{k}", integer=True, lo=1, hi=n)
                elif k in ("drop", "dup", "reorder", "fraction"):
                    params[k] = _num(e, k, f"{fn}.{k}", lo=0, hi=1)
                elif k == "offset_s":
                    params[k] = _num(e, k, f"{fn}.{k}", lo=-3600, hi=3600)
                elif k == "skew_ppm":
                    params[k] = _num(e, k, f"{fn}.{k}", lo=-1e5, hi=1e5)
                else:
                    params[k] = _num(e, k, f"{fn}.{k}", nonneg=True)
        nemesis.append(Fault(t, kind, params))
    nemesis.sort(key=lambda f: f.t_s)

    ch = _table(raw, "checkers", {"enabled", "consensus_eps", "converge_within_s", "settle_s", "desync_margin_pct",
                                  "comfort_dm_per_h_max", "liveness_gap_s", "accounting_slack",
                                  "regulation_min_composite", "regulation_settle_s"}, "")
    enabled = ch.get("enabled", list(CHECKERS))
    if not isinstance(enabled, list) or any(c not in CHECKERS for c in enabled):
        raise ScenarioError("checkers.enabled", enabled, f"expected a list from {list(CHECKERS)}")
    checks = {"consensus_eps": _num(ch, "consensus_eps", "checkers.consensus_eps", 1e-6, positive=True),
              "converge_within_s": _num(ch, "converge_within_s", "checkers.converge_within_s", 20.0, positive=True),
              "settle_s": _num(ch, "settle_s", "checkers.settle_s", 20.0, nonneg=True),
              "desync_margin_pct": _num(ch, "desync_margin_pct", "checkers.desync_margin_pct", 8.0, nonneg=True),
              "comfort_dm_per_h_max": _num(ch, "comfort_dm_per_h_max", "checkers.comfort_dm_per_h_max", 30.0,
                                           nonneg=True),
              "liveness_gap_s": _num(ch, "liveness_gap_s", "checkers.liveness_gap_s", 5.0, positive=True),
              "accounting_slack": _num(ch, "accounting_slack", "checkers.accounting_slack", 0.0, nonneg=True),
              "regulation_min_composite": _num(ch, "regulation_min_composite", "checkers.regulation_min_composite",
                                               0.9, lo=0, hi=1),
              "regulation_settle_s": _num(ch, "regulation_settle_s", "checkers.regulation_settle_s", 5.0,
                                          nonneg=True)}
    regulation = None
    if any(p.mode == "regulate" for p in phases):
        rg = _table(raw, "regulation", {"signal", "capacity", "capacity_kW", "period_s"}, "")
        sig = rg.get("signal", "pjm")
        if not isinstance(sig, str):
            raise ScenarioError("regulation.signal", sig, "expected 'pjm', 'pjm:YYYY-MM-DD:HH' or a CSV path")
        from coordinator.regsignal import SignalError, parse_signal
        try:
            parse_signal(sig)
        except SignalError as e:
            raise ScenarioError("regulation.signal", sig, str(e)) from None
        regulation = {"signal": sig, "capacity": _num(rg, "capacity", "regulation.capacity", 0.1, lo=0, hi=1,
                                                      open_lo=True),
                      "capacity_kW": _num(rg, "capacity_kW", "regulation.capacity_kW", positive=True)
                      if "capacity_kW" in rg else None,
                      "period_s": _num(rg, "period_s", "regulation.period_s", 2.0, positive=True)}
        if algorithm != "ratio":
            raise ScenarioError("consensus.algorithm", algorithm, "regulation gossips its totals by ratio consensus")
    elif "regulation" in raw:
        raise ScenarioError("regulation", raw["regulation"], "needs a phase with mode = 'regulate'")
    rt = _table(raw, "router", {"endpoint", "count"}, "")
    ep = rt.get("endpoint")
    if ep is not None and (not isinstance(ep, str) or "/" not in ep):
        raise ScenarioError("router.endpoint", ep, "expected a Zenoh endpoint like 'tcp/127.0.0.1:7447'")
    routers = _num(rt, "count", "router.count", 1, integer=True, lo=1, hi=16)
    if ep is not None and routers != 1:
        raise ScenarioError("router.count", routers, "an existing router.endpoint means count = 1")
    zt = _table(raw, "zenoh", {"lease_s", "lean_runtime", "aggregate"}, "")
    # the lease is how long a silent session stays declared: long leases spare 2,000 processes on 2
    # cores their keep-alives, but a SIGSTOPped agent is noticed only when its lease runs out
    lease = _num(zt, "lease_s", "zenoh.lease_s", 10.0, lo=1.0, hi=3600.0)
    lean = _bool(zt, "lean_runtime", "zenoh.lean_runtime", False)
    aggregate = _bool(zt, "aggregate", "zenoh.aggregate", False)
    return FleetScenario(name=name, seed=seed, duration_s=duration, fleet_id=fleet_id, n=n, hosting=hosting,
                         agents_per_worker=apw, topology=topology, topo_opts=topo_opts, spawn_pace_s=pace, tcl=tcl,
                         law=law, algorithm=algorithm, gossip_period_s=gossip, speedup=speedup, telemetry_hz=tel,
                         ttl_s=ttl, resign_every_s=resign, phases=phases, nemesis=nemesis, checks=checks,
                         enabled_checkers=list(enabled), router_endpoint=ep, routers=routers, lease_s=lease,
                         lean_runtime=lean, aggregate=aggregate, description=desc, regulation=regulation,
                         source=raw)


def load_fleet_scenario(path: str | Path) -> FleetScenario:
    """Read and validate a fleet scenario TOML file."""
    return parse_fleet_scenario(read_toml(path))
