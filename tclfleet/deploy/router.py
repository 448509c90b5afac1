"""``tclfleet deploy router``: a Zenoh router opened from the Python wheel (no zenohd binary).

The config file is loaded **as it is** (``zenoh.Config.from_file``): whatever TLS, auth and ACL it
holds is what the router enforces. The process prints one line ``ready <zid> <endpoints>`` on
stdout once the router listens, then runs until SIGTERM/SIGINT and closes the session.
"""

from __future__ import annotations

import signal
import sys
import threading


def serve(cfg, open_session=None) -> int:
    """Run a Zenoh router from ``cfg`` until SIGTERM/SIGINT: the one router process of tclfleet
    (``tclfleet deploy router`` for a deployment, ``python -m tclfleet.fleet.router`` for the
    harness and the benchmarks). Prints ``ready <zid> <endpoints>`` once it listens."""
    import zenoh

    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    try:
        session = open_session(lambda: cfg) if open_session is not None else zenoh.open(cfg)
    except Exception as e:  # a missing certificate, a port in use, ...
        print(f"tclfleet router: cannot open the router: {e}", file=sys.stderr)
        return 1
    try:
        print(f"ready {session.zid()} {cfg.get_json('listen/endpoints')}", flush=True)
        while not stop.wait(1.0):
            pass
    finally:
        session.close()
    print("stopped", flush=True)
    return 0


def run(config_path: str, log_level: str | None = None) -> int:
    """``tclfleet deploy router``: the config file loaded as it is (its TLS, auth and ACL enforced)."""
    import zenoh

    if log_level:
        zenoh.init_log_from_env_or(log_level)
    try:
        cfg = zenoh.Config.from_file(config_path)
    except Exception as e:  # zenoh raises ZError with the parser's message
        raise ValueError(f"{config_path}: {e}") from None
    mode = cfg.get_json("mode")
    if mode != '"router"':
        raise ValueError(f"{config_path}: mode is {mode}, expected \"router\"")
    return serve(cfg)


if __name__ == "__main__":  # pragma: no cover - the CLI is the entry point
    sys.exit(run(sys.argv[1]))
