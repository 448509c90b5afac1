"""A worker process of a fleet run: hosts the agents listed in its spec file until SIGTERM.

    python -m tclfleet.fleet.worker_main SPEC.json

The spec (written by the harness) holds the router endpoint, the session mode (``shared``: one
Zenoh session for all agents of this process; ``per_agent``: one each) and one
:class:`edge_agent.config.AgentConfig` mapping per agent. With a single agent and its own
session this is the "one OS process per thermostat" hosting mode.
"""

from __future__ import annotations

import logging
import sys
import time

log = logging.getLogger("tclfleet.fleet.worker_main")


def agent_config(d: dict, weather_series=None):
    from edge_agent.config import AgentConfig

    if d.get("weather") is not None:   # the spec carries the series once for all its agents (tclfleet.fleet.weather)
        if weather_series is None:
            raise ValueError(f"agent {d.get('id')!r} has a weather but the spec no weather_series")
        d = {**d, "weather": {**d["weather"], "series": weather_series}}
    return AgentConfig(**d)      # its [law] table is decoded (and checked) by AgentConfig


def check_state(spec: dict) -> None:
    """Every agent's sequence-state file readable before any agent starts (``ValueError`` naming
    it): a torn file stops the worker (exit 2, which its unit does not restart) instead of leaving
    its agents rejecting every command."""
    from edge_agent.verifier import check_state_file

    for sd, fleet in sorted({(a["state_dir"], a.get("fleet", "default")) for a in spec["agents"] if a.get("state_dir")}):
        check_state_file(sd, fleet)


def host_grant(spec: dict) -> tuple[bytes | None, dict | None]:
    """The host transport's grant (spec ``host_grant_file``) and the keyring verifying the other
    hosts' (``grant_key_file``, default the first agent's ``command_key_file``: the fleet key;
    ``verify_grants = false``: none, membership unauthenticated — the undefended benchmark).
    A grant that does not verify for this host is an error (raises ``ValueError``)."""
    from edge_agent.fleetkeys import load_key, make_keyring
    from edge_agent.grants import GrantError, verify_grant

    path = spec.get("host_grant_file")
    if spec.get("transport", "agent") != "host" or not path:
        return None, None
    grant = open(path, "rb").read()
    if spec.get("verify_grants", True) is False:
        return grant, None      # sent, not verified: membership unauthenticated (a warning at start)
    key_file = spec.get("grant_key_file") or next((a.get("command_key_file") for a in spec["agents"]
                                                   if a.get("command_key_file")), None)
    if not key_file:
        raise ValueError(f"{path}: a host grant needs the fleet key to verify it (grant_key_file or the agents' "
                         "command_key_file)")
    key = load_key(key_file)
    ring = make_keyring(key.public_only() if key.alg == "ed25519" else key)
    fleet = spec["agents"][0].get("fleet", "default") if spec["agents"] else "default"
    try:
        verify_grant(grant, ring, fleet, spec.get("host_name") or "")
    except GrantError as e:
        raise ValueError(f"{path}: not a grant of host {spec.get('host_name')!r} under {key_file} ({e})") from None
    return grant, ring


def _profile_scheduler(w):
    """``TCLFLEET_WORKER_PROFILE=DIR``: profile the worker's scheduler thread (cProfile, where
    every agent's work runs) and write ``DIR/worker-<pid>.prof`` when it stops (a diagnostic:
    deterministic call counts beside a sampling profiler's picture). Returns the writer, or None."""
    import os

    out = os.environ.get("TCLFLEET_WORKER_PROFILE")
    if not out:
        return None
    import cProfile

    prof, loop = cProfile.Profile(), w._loop

    def profiled_loop():
        prof.enable()
        try:
            loop()
        finally:
            prof.disable()
    w._loop = profiled_loop

    def write():
        os.makedirs(out, exist_ok=True)
        prof.dump_stats(os.path.join(out, f"worker-{os.getpid()}.prof"))
    return write


def main(argv: list[str] | None = None) -> int:
    from edge_agent.worker import Worker

    from .spec import read_spec, stop_event, zenoh_factory

    spec = read_spec(argv, "tclfleet.fleet.worker_main")
    if spec is None:
        return 2
    done = stop_event()
    try:
        grant, keyring = host_grant(spec)
        check_state(spec)
    except (OSError, ValueError) as e:
        print(f"tclfleet.fleet.worker_main: {e}", file=sys.stderr)
        return 2
    w = Worker(zenoh_factory(spec), session_mode=spec["session_mode"],
               open_pace_s=spec.get("open_pace_s", 0.01), open_deadline_s=spec.get("open_deadline_s", 0.0),
               transport=spec.get("transport", "agent"), host_name=spec.get("host_name"),
               host_grant=grant, grant_keyring=keyring)
    t0, c0 = time.monotonic(), time.process_time()
    series = None
    if spec.get("weather_series"):   # one WeatherSeries shared by the worker's agents
        from tclbase.weather import WeatherSeries
        series = WeatherSeries.from_table(spec["weather_series"])
    for d in spec["agents"]:
        if done.is_set():
            break
        w.add_agent(agent_config(d, series))
    # what bring-up made lives as long as the worker (agents, their laws, configs, modules): out of
    # the collector's generations, so its full collections walk only what the run allocates since
    import gc
    gc.collect()   # bring-up's garbage first: frozen objects are never freed
    gc.freeze()
    # the scheduler starts once every agent is declared: while it runs, each Zenoh call of the
    # declaring thread waits for the GIL behind it (2,000 agents took 50 s to declare, 5 s without);
    # what arrived meanwhile is queued and handled first
    prof = _profile_scheduler(w)
    w.start()
    declare_s, declare_cpu_s = time.monotonic() - t0, time.process_time() - c0
    print(f"worker up: {len(w.agents)} agents", flush=True)
    # how long declaring took (bring-up diagnostics: benchmarks/bench_bringup.py reads these)
    log.info("worker up: %d agents", len(w.agents),
             extra={"agents": len(w.agents), "declare_s": round(declare_s, 3), "declare_cpu_s": round(declare_cpu_s, 3),
                    "zenoh_subscribers": w.zenoh_subscribers})
    done.wait()   # no polling: thousands of idle worker processes must not wake every second
    t = time.monotonic()
    w.stop()
    if prof is not None:
        prof()
    print(f"worker stopped in {time.monotonic() - t:.2f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
