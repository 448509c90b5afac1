"""What the worker and coordinator process entry points share: reading their spec file, a stop
event set by SIGTERM/SIGINT, and the Zenoh config their spec asks for."""

from __future__ import annotations

import json
import signal
import sys
import threading
from collections.abc import Callable
from typing import Any


def read_spec(argv: list[str] | None, prog: str) -> dict | None:
    """The JSON spec named by the single argument, or None after printing the usage."""
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print(f"usage: python -m {prog} SPEC.json", file=sys.stderr)
        return None
    with open(argv[0]) as f:
        return json.load(f)


def stop_event() -> threading.Event:
    """An event set on SIGTERM or SIGINT (the harness ends its children with SIGTERM)."""
    done = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: done.set())
    return done


def zenoh_factory(spec: dict) -> Callable[[], Any]:
    """A deployed process brings its own (TLS, user/password) Zenoh config file; the harness gives
    router endpoints."""
    from edge_agent.config import zenoh_config

    zfile, endpoints = spec.get("zenoh_config"), spec.get("endpoints") or None
    return lambda: zenoh_config(zfile, mode=None if zfile else "client", connect=endpoints)
