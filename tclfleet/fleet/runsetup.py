"""A fleet run's setup, before any process starts: the fleet's keys in the run folder, and the spec
files the coordinator and every worker process are started with (``specs/<name>.json``), with the
configuration of each agent they host."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from msgspec.structs import asdict

from edge_agent.fleetkeys import FleetKey, generate_key, load_key, save_key
from tclbase import keyexpr

from .priority import INFRA_NICE
from .scenario import FleetScenario


@dataclass
class RunKeys:
    """The fleet's keys in the run folder. ``key_file``: the fleet key, which the coordinator signs
    with; agents verify with its public half only (``pub_file``; Ed25519, the default of
    ``generate_key``). ``next_key_file``: the key a rotation moves to (nemesis ``rotate_key``),
    provisioned to every agent ahead ([command] next_key_file) as a real fleet would be before its
    coordinator switches; ``None`` without a rotation in the schedule."""

    key_file: Path
    key: FleetKey
    pub_file: Path
    next_key_file: Path | None


def provision_keys(sc: FleetScenario, out: Path) -> RunKeys:
    key_file = out / "fleet.key"
    save_key(generate_key(kid=f"{sc.fleet_id}-key"), key_file)
    next_key_file = None
    if any(f.fault == "rotate_key" for f in sc.nemesis):
        next_key_file = out / "fleet.next.key"
        save_key(generate_key(kid=f"{sc.fleet_id}-key2"), next_key_file)
    return RunKeys(key_file, load_key(key_file), key_file.with_name(key_file.name + ".pub"), next_key_file)


def write_spec(out: Path, name: str, spec: dict[str, Any]) -> Path:
    """``specs/<name>.json`` of the run folder ``out``: what process ``name`` is started with."""
    path = out / "specs" / f"{name}.json"
    path.parent.mkdir(exist_ok=True)
    path.write_text(json.dumps(spec))
    return path


def coordinator_spec(sc: FleetScenario, endpoint: str, key_file: Path, epoch: float, t0: float,
                     out: Path) -> dict[str, Any]:
    return {"endpoints": [endpoint], "fleet": sc.fleet_id, "key_file": str(key_file),
            "speedup": sc.speedup, "epoch": epoch, "ttl_s": sc.ttl_s,
            "resign_every_s": sc.resign_every_s, "slot_hold_s": sc.slot_hold_s, "seq_file": str(out / "coordinator.seq"),
            "t0": t0, "phases": [(p.t_s, p.mode, p.alpha) for p in sc.phases],
            "lease_s": sc.lease_s, "regulation": sc.regulation_spec(), "priority": INFRA_NICE,
            # under weather the baseline and the consensus anchor move: the coordinator takes them
            # from the fleet's reports (coordinator.baseline), not from the hellos
            "baseline": "fleet" if sc.weather is not None else "hellos"}


def agent_config(sc: FleetScenario, i: int, neighbours: list[str], epoch: float, keys: RunKeys) -> dict[str, Any]:
    """The configuration of agent ``i`` in its worker's spec: its thermostat, the law's settings and
    defences of the scenario, the keys it verifies commands with, and the harness's controls."""
    tcl = sc.draw_tcl(i)
    return {"id": f"a{i}", "fleet": sc.fleet_id, "neighbours": neighbours, "seed": sc.seed + i,
            "initial_mode": "free", **tcl, "law": sc.law.as_table(), "algorithm": sc.algorithm,
            "gossip_period_s": sc.gossip_period_s, "speedup": sc.speedup, "epoch": epoch,
            "telemetry_hz": sc.telemetry_hz, "command_key_file": str(keys.pub_file), "totals": sc.totals,
            **({"command_next_key_file": str(keys.next_key_file) + ".pub"} if keys.next_key_file else {}),
            "defences": asdict(sc.defences),
            # the harness drives its agents over ctl: fault injection, neighbour lists at run time
            "harness_control": "open", **clock_bounds(sc),
            # over UDP links (emulated hosts, transport = "udp") a lost gossip frame stays lost
            "gossip_reliability": "best_effort" if sc.hosts and sc.hosts.transport == "udp" else "reliable",
            # its building's view of the weather; the series is in its worker's spec (tclfleet.fleet.weather)
            **({"weather": sc.fleet_weather().agent(i)} if sc.weather is not None else {})}


def clock_bounds(sc: FleetScenario) -> dict[str, float]:
    """The agents' bounds on ctl clock faults: the defaults, widened to the scenario's skews."""
    from edge_agent.config import MAX_CLOCK_OFFSET_DEFAULT_S, MAX_CLOCK_SKEW_DEFAULT_PPM

    sk = [f.params for f in sc.nemesis if f.fault == "skew"]
    return {"max_clock_offset_s": max([MAX_CLOCK_OFFSET_DEFAULT_S] + [abs(p.get("offset_s", 0.0)) for p in sk]),
            "max_clock_skew_ppm": max([MAX_CLOCK_SKEW_DEFAULT_PPM] + [abs(p.get("skew_ppm", 0.0)) for p in sk])}


def aggregate_keys(fleet: str) -> dict[str, list[str]]:
    """Zenoh aggregation for a worker's session (``[zenoh] aggregate``): it declares one wildcard
    subscriber / publisher for all its agents' gossip, ctl and telemetry keys instead of one each,
    so the router matches a few declarations per worker instead of thousands (Zenoh's
    ``aggregation/subscribers`` and ``aggregation/publishers`` session settings)."""
    return {"subscribers": [keyexpr.gossip(fleet, "*"), keyexpr.agent_ctl(fleet, "*")],
            "publishers": [keyexpr.gossip(fleet, "*"), keyexpr.telemetry(fleet, "*")]}


def worker_spec(sc: FleetScenario, name: str, endpoints: list[str], agents: list[dict[str, Any]]) -> dict[str, Any]:
    """The spec of worker process ``name`` hosting ``agents`` (their configurations)."""
    return {"endpoints": endpoints, "session_mode": "shared" if sc.hosting == "shared" else "per_agent",
            "open_pace_s": 0.005, "agents": agents,
            "lease_s": sc.lease_s, "lean_runtime": sc.lean_runtime,
            "aggregate": aggregate_keys(sc.fleet_id) if sc.aggregate else None,
            "transport": sc.transport, "host_name": name,
            "max_links": 2 if len(endpoints) > 1 else None,
            # the harness waits for the fleet up to wait_live's timeout: so may a worker's opens
            "open_deadline_s": 60.0 + 0.05 * sc.n,
            # the weather series, once for all the worker's agents (their coefficients are in their configs)
            **({"weather_series": sc.fleet_weather().series_table()} if sc.weather is not None else {})}
