"""What the worker and coordinator process entry points share: reading their spec file (and
setting up their logging from the environment the harness gives, :mod:`tclfleet.logs`), a stop
event set by SIGTERM/SIGINT, and the Zenoh config their spec asks for."""

from __future__ import annotations

import json
import signal
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

from tclfleet import logs  # imported here, not per call: the fork server preloads this module


def read_spec(argv: list[str] | None, prog: str) -> dict | None:
    """The JSON spec named by the single argument, or None after printing the usage."""
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print(f"usage: python -m {prog} SPEC.json", file=sys.stderr)
        return None
    with open(argv[0]) as f:
        spec = json.load(f)
    # the harness names each spec after its process (specs/w3.json, specs/coordinator.json): that
    # name picks its log file RUN/logs/<name>.jsonl (forked workers share one environment)
    logs.setup_from_env(Path(argv[0]).stem)
    return spec


def stop_event() -> threading.Event:
    """An event set on SIGTERM or SIGINT (the harness ends its children with SIGTERM)."""
    done = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: done.set())
    return done


# Zenoh's runtime pools, one thread each: an agent process needs no more, and 2,000 processes with
# the default pools (2 rx threads, ...) spend a third of their idle CPU on thread wake-ups.
LEAN_RUNTIME = ("(app: (worker_threads: 1), acc: (worker_threads: 1), tx: (worker_threads: 1), "
                "rx: (worker_threads: 1), net: (worker_threads: 1))")


def lease_json5(lease_s: float) -> dict[str, str]:
    """Config overrides for a session lease of ``lease_s`` (keep-alives every lease/4)."""
    return {"transport/link/tx/lease": json.dumps(int(round(lease_s * 1000)))}


def zenoh_factory(spec: dict) -> Callable[[], Any]:
    """A deployed process brings its own (TLS, user/password) Zenoh config file; the harness gives
    router endpoints, and may ask for a lease (``lease_s``) and lean runtime pools (``lean_runtime``,
    applied through ``ZENOH_RUNTIME`` before this process opens its first session)."""
    import os

    from tclbase.zsession import zenoh_config

    if spec.get("lean_runtime"):
        os.environ.setdefault("ZENOH_RUNTIME", LEAN_RUNTIME)
    zfile, endpoints = spec.get("zenoh_config"), spec.get("endpoints") or None
    extra = lease_json5(spec["lease_s"]) if spec.get("lease_s") else {}
    for what, kes in (spec.get("aggregate") or {}).items():   # subscribers / publishers
        extra[f"aggregation/{what}"] = json.dumps(list(kes))
    if spec.get("max_links"):   # a UDP link beside the TCP one: best-effort traffic takes it
        extra["transport/unicast/max_links"] = json.dumps(int(spec["max_links"]))

    def make():
        cfg = zenoh_config(zfile, mode=None if zfile else "client", connect=endpoints)
        for k, v in extra.items():
            cfg.insert_json5(k, v)
        return cfg
    return make
