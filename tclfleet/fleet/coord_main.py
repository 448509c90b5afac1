"""The coordinator process of a fleet run (killable and restartable by the nemesis).

    python -m tclfleet.fleet.coord_main SPEC.json

The spec holds the router endpoint, fleet id, key file, clock (epoch, speed-up), command TTL and
the phase schedule ``[(t_s, mode, alpha), ...]`` relative to the run start ``t0``. A restarted
coordinator picks up the phase in force, keeps the fleet epoch, and — through its sequence file —
never reissues a sequence number.
"""

from __future__ import annotations

import json
import logging
import signal
import sys
import threading
import time

log = logging.getLogger("tclfleet.fleet.coord_main")


def main(argv: list[str] | None = None) -> int:
    from coordinator.service import Coordinator
    from coordinator.service_config import CoordinatorConfig

    from .spec import read_spec, stop_event, zenoh_factory

    spec = read_spec(argv, "tclfleet.fleet.coord_main")
    if spec is None:
        return 2
    if spec.get("priority") is not None:   # ahead of the agents it commands (tclfleet.fleet.priority)
        from .priority import raise_priority
        raise_priority(spec["priority"])
    done = stop_event()
    phases = spec["phases"]
    t0 = spec["t0"]

    def phase_at(now: float):
        cur = phases[0]
        for p in phases:
            if now - t0 >= p[0]:
                cur = p
        return cur

    first = phase_at(time.time())
    cfg = CoordinatorConfig(fleet=spec["fleet"], key=spec["key_file"], mode=first[1], speedup=spec["speedup"],
                            epoch=spec["epoch"], ttl_s=spec["ttl_s"], resign_every_s=spec["resign_every_s"],
                            slot_hold_s=spec["slot_hold_s"], seq_file=spec["seq_file"], baseline=spec.get("baseline", "hellos"))
    regulator = None
    if spec.get("regulation"):
        from coordinator.regsignal import parse_signal
        from coordinator.regulate import LiveRegulator

        rg = spec["regulation"]
        regulator = LiveRegulator(parse_signal(rg["signal"]), capacity_frac=rg["capacity"],
                                  capacity_kW=rg.get("capacity_kW"), period_s=rg["period_s"])
        # a restarted coordinator resumes the signal where the fleet clock says it is
        starts = [p[0] for p in phases if p[1] == "regulate"]
        if starts:
            regulator.t_start = starts[0] * spec["speedup"] + (t0 - spec["epoch"]) * spec["speedup"]
    coord = Coordinator(cfg, zenoh_factory(spec), regulator=regulator).start()
    if first[2] is not None:
        coord.set_mode(first[1], first[2])
    applied = first
    print(f"coordinator up, phase {first}", flush=True)
    log.info("coordinator up, phase %s", first, extra={"phase": list(first)})
    # SIGHUP: the harness rotated the key (nemesis rotate_key): the spec names the new key file
    reload = threading.Event()
    signal.signal(signal.SIGHUP, lambda *_: reload.set())
    spec_path = (sys.argv[1:] if argv is None else argv)[0]
    while not done.wait(0.05):
        if reload.is_set():
            reload.clear()
            _rotate(coord, spec_path)
        p = phase_at(time.time())
        if p is not applied:
            coord.set_mode(p[1], p[2])
            applied = p
            print(f"phase {p}", flush=True)
            log.info("phase %s", p, extra={"phase": list(p)})
    coord.stop()
    return 0


def _rotate(coord, spec_path: str) -> None:
    """Sign with the key file the spec names now, if it is a new key (logged either way)."""
    from edge_agent.fleetkeys import load_key

    try:
        with open(spec_path) as f:
            key = load_key(json.load(f)["key_file"])
        if key.kid != coord.signer.kid:
            kid = coord.rotate_key(key)
            print(f"signing key rotated to {kid}", flush=True)
            log.warning("signing key rotated to %s", kid)
    except Exception:
        log.exception("key rotation failed; still signing with %s", coord.signer.kid)


if __name__ == "__main__":
    sys.exit(main())
