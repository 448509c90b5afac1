"""A worker process of a fleet run: hosts the agents listed in its spec file until SIGTERM.

    python -m tclfleet.fleet.worker_main SPEC.json

The spec (written by the harness) holds the router endpoint, the session mode (``shared``: one
Zenoh session for all agents of this process; ``per_agent``: one each) and one
:class:`edge_agent.config.AgentConfig` mapping per agent. With a single agent and its own
session this is the "one OS process per thermostat" hosting mode.
"""

from __future__ import annotations

import json
import signal
import sys
import threading
import time


def agent_config(d: dict):
    from edge_agent.config import AgentConfig
    from edge_agent.law import LawConfig

    d = dict(d)
    d["law"] = LawConfig(**d["law"])
    return AgentConfig(**d)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print("usage: python -m tclfleet.fleet.worker_main SPEC.json", file=sys.stderr)
        return 2
    spec = json.loads(open(argv[0]).read())
    from edge_agent.config import zenoh_config
    from edge_agent.worker import Worker

    done = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: done.set())
    # a deployed worker brings its own (TLS, user/password) Zenoh config; the harness gives endpoints
    zfile, endpoints = spec.get("zenoh_config"), spec.get("endpoints") or None
    w = Worker(lambda: zenoh_config(zfile, mode=None if zfile else "client", connect=endpoints),
               session_mode=spec["session_mode"],
               open_pace_s=spec.get("open_pace_s", 0.01)).start()
    for d in spec["agents"]:
        if done.is_set():
            break
        w.add_agent(agent_config(d))
    print(f"worker up: {len(w.agents)} agents", flush=True)
    while not done.wait(1.0):
        pass
    t = time.monotonic()
    w.stop()
    print(f"worker stopped in {time.monotonic() - t:.2f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
