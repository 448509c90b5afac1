"""A Zenoh router as its own process, opened from Python (no zenohd binary needed).

    python -m tclfleet.fleet.router --listen tcp/127.0.0.1:7447 [--config router.json5]
           [--connect tcp/host:port ...] [--max-sessions 4000]

``--connect`` links this router to other routers (multi-host fleets: one router per host,
router-to-router links). Runs until SIGTERM/SIGINT; prints ``ready <zid> <endpoints>`` once it
listens (:func:`tclfleet.deploy.router.serve`, the one router process; this module only builds its
config from flags, with what a fleet on one host needs: many sessions, many handshakes at once).
"""

from __future__ import annotations

import argparse
import json
import sys


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tclfleet.fleet.router", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--listen", action="append", required=True, help="endpoint to listen on (repeatable)")
    ap.add_argument("--connect", action="append", default=[], help="router endpoint to link to (repeatable)")
    ap.add_argument("--config", help="Zenoh JSON5 config file to start from")
    ap.add_argument("--max-sessions", type=int, default=4000)
    ap.add_argument("--max-links", type=int, default=1,
                    help="links per session (2: a UDP link beside the TCP one carries best-effort traffic)")
    ap.add_argument("--priority", type=int, default=None, metavar="NICE",
                    help="raise this process's priority to NICE (the fleet harness: -20, so agents "
                         "on the same machine cannot starve it; tclfleet.fleet.priority)")
    ap.add_argument("--label", default="", help="ignored; shows in ps (the harness passes its run folder)")
    ap.add_argument("--lease-s", type=float, default=10.0,
                    help="session lease in seconds (Zenoh's default 10; keep-alives every lease/4)")
    a = ap.parse_args(argv)
    from tclfleet import logs

    logs.setup_from_env("router")   # the harness's TCLFLEET_LOG_* (the name comes from TCLFLEET_LOG_NAME)
    if a.priority is not None:   # before Zenoh starts its threads: they inherit it
        from .priority import raise_priority
        raise_priority(a.priority)
    from tclbase.zsession import open_session, zenoh_config

    from .spec import lease_json5

    def cfg():
        c = zenoh_config(a.config, mode="router", listen=a.listen, connect=a.connect or None)
        c.insert_json5("transport/unicast/max_sessions", json.dumps(a.max_sessions))
        # Zenoh accepts 100 handshakes at a time by default: a fleet coming up opens more
        c.insert_json5("transport/unicast/accept_pending", json.dumps(max(100, a.max_sessions // 2)))
        c.insert_json5("transport/unicast/accept_timeout", "30000")   # a starved CPU handshakes slowly
        if a.max_links > 1:
            c.insert_json5("transport/unicast/max_links", json.dumps(a.max_links))
        for k, v in lease_json5(a.lease_s).items():
            c.insert_json5(k, v)
        return c

    from tclfleet.deploy.router import serve

    return serve(cfg(), open_session=open_session)


if __name__ == "__main__":
    sys.exit(main())
