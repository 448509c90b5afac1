"""Zenoh sessions as every tclfleet process opens them: a fleet-safe ``zenoh.Config``, ``zenoh.open``
with back-off, and a teardown that never raises.

One session per process role (an agent, a worker of many agents, the coordinator, the gateway,
the dashboard), as in the zenoh-python examples; key expressions are in :mod:`tclbase.keyexpr`.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from tclbase.errors import ConfigError

# Zenoh's largest reassembled message (transport/link/rx/max_message_size; Zenoh's default is
# 1 GiB): a command of the largest fleet the agents accept (edge_agent.envelope.MAX_ENVELOPE_BYTES,
# ≈ 1.13 MiB) with room; every config tclfleet writes or ships sets it.
ZENOH_MAX_MESSAGE_BYTES = 2 << 20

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

def open_session(config_factory: Callable[[], Any], retries: int = 8, backoff_s: float = 0.2,
                 deadline_s: float = 0.0):
    """``zenoh.open`` with retries and exponential back-off (a fresh Config per attempt).

    At least ``retries`` attempts; with ``deadline_s`` it keeps trying until that many seconds
    have passed (a router busy accepting a thousand new sessions refuses some for tens of
    seconds). Back-off grows ×1.5 up to 5 s, with ±25 % jitter so refused clients do not all
    come back at the same instant."""
    import random

    import zenoh

    err: Exception | None = None
    end = time.monotonic() + deadline_s
    i = 0
    while i < retries or time.monotonic() < end:
        try:
            return zenoh.open(config_factory())
        except Exception as e:  # ZError("Unable to connect ...") under bursts
            err = e
            time.sleep(min(backoff_s * (1.5 ** i), 5.0) * random.uniform(0.75, 1.25))
            i += 1
    raise RuntimeError(f"zenoh.open failed after {i} attempts: {err}")

def close_session(session: Any, decls: list[Any]) -> None:
    """Undeclare ``decls`` (emptied) and close ``session`` (may be ``None``), each best effort: what
    :func:`open_session` opened, torn down on stop even when the router is already gone."""
    for d in decls:
        try:
            d.undeclare()
        except Exception:
            pass
    decls.clear()
    if session is not None:
        try:
            session.close()
        except Exception:
            pass
