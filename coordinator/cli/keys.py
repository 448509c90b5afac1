"""``tclfleet keys``: create or inspect command-signing keys."""

from __future__ import annotations

import argparse
from pathlib import Path

from tclbase.cliutil import deprecated_alias, emit, json_arg
from tclbase.errors import UsageError


def register(sub: argparse._SubParsersAction) -> None:
    k = sub.add_parser("keys", help="create or inspect command-signing keys",
                       description="Fleet keys sign the coordinator's α commands (edge_agent.auth). "
                                   "The default, Ed25519, lets agents hold only the public half (written beside "
                                   "the key as <file>.pub); --hmac makes a shared HMAC-SHA256 secret instead "
                                   "(every agent then holds the signing secret). Secret key files must be 0600: "
                                   "one readable by group or others is refused wherever it is loaded.")
    ks = k.add_subparsers(dest="keys_command", metavar="ACTION")
    ks.required = True
    n = ks.add_parser("new", help="generate a key file (0600, atomic; refuses to overwrite)")
    n.add_argument("-o", "--out", required=True, help="key file to write, e.g. fleet.key")
    alg = n.add_mutually_exclusive_group()
    alg.add_argument("--ed25519", action="store_true", help="Ed25519 key pair (the default)")
    alg.add_argument("--hmac", action="store_true",
                     help="HMAC-SHA256 shared secret instead (agents then hold the signing secret)")
    n.add_argument("--kid", help="key id (default: the key's fingerprint)")
    n.add_argument("--overwrite", action="store_true", help="replace an existing key file")
    deprecated_alias(n, "--force", "--overwrite")
    json_arg(n)
    n.set_defaults(func=_keys_new)
    s = ks.add_parser("show", help="print a key file's algorithm, id and fingerprint (never the secret)")
    s.add_argument("file", help="key file (or .pub)")
    json_arg(s)
    s.set_defaults(func=_keys_show)
    g = ks.add_parser("grant", help="sign a host grant: the agent ids a host-transport worker may speak for",
                      description="A grant (edge_agent/grants.py, PROTOCOL.md §3) binds a host-transport worker to the "
                                  "agent ids it may gossip for and list in its roster, signed with the fleet key; other "
                                  "workers drop what it says in any other id's name. Give the worker the file "
                                  "(its spec's host_grant_file); it never needs the signing key.")
    g.add_argument("--command-key", dest="key", required=True, metavar="FILE",
                   help="the fleet's command signing key file (not the .pub)")
    deprecated_alias(g, "--key", "--command-key")
    g.add_argument("--fleet", required=True, help="fleet name")
    g.add_argument("--host-name", dest="host", required=True, help="the worker's host name (its spec's host_name)")
    g.add_argument("--agents", required=True, help="comma-separated agent ids it carries")
    g.add_argument("-o", "--out", required=True, help="grant file to write, e.g. worker-w2.grant")
    json_arg(g)
    g.set_defaults(func=_keys_grant)


def _keys_new(args: argparse.Namespace) -> int:
    from edge_agent.fleetkeys import generate_key, save_key

    try:
        key = generate_key("hmac-sha256" if args.hmac else "ed25519", kid=args.kid)
    except ValueError as e:
        raise UsageError(str(e)) from None
    try:
        written = save_key(key, args.out, overwrite=args.overwrite)
    except FileExistsError as e:
        raise UsageError(str(e)) from None
    except OSError as e:
        raise UsageError(f"cannot write {args.out}: {e.strerror}") from None
    emit(args, {"written": [str(p) for p in written], "alg": key.alg, "kid": key.kid,
                "fingerprint": key.fingerprint()},
         "".join(f"wrote {p}\n" for p in written) + f"alg={key.alg} kid={key.kid} fingerprint={key.fingerprint()}")
    return 0


def _keys_show(args: argparse.Namespace) -> int:
    import base64

    from edge_agent.fleetkeys import KeyFileError, load_key

    try:
        key = load_key(args.file)
    except KeyFileError as e:
        raise UsageError(str(e)) from None
    pub = key.public_bytes()
    info = {"file": str(Path(args.file)), "alg": key.alg, "kid": key.kid, "fingerprint": key.fingerprint(),
            "can_sign": key.can_sign, "public": base64.b64encode(pub).decode() if pub else None}
    emit(args, info, "\n".join(f"{kk}: {v}" for kk, v in info.items() if v is not None))
    return 0


def _keys_grant(args: argparse.Namespace) -> int:
    from edge_agent.fleetkeys import KeyFileError, load_key
    from edge_agent.grants import sign_grant
    from tclbase.atomic import atomic_write

    try:
        key = load_key(args.key)
    except KeyFileError as e:
        raise UsageError(f"--command-key {args.key}: {e}") from None
    ids = [a for a in args.agents.split(",") if a]
    if not ids:
        raise UsageError("--agents: no agent id given")
    try:
        raw = sign_grant(key, args.fleet, args.host, ids)
    except ValueError as e:
        raise UsageError(str(e)) from None
    try:
        atomic_write(Path(args.out), raw, 0o644, overwrite=True)
    except OSError as e:
        raise UsageError(f"--out {args.out}: {e.strerror}") from None
    emit(args, {"written": str(args.out), "fleet": args.fleet, "host": args.host, "agents": sorted(set(ids)),
                "kid": key.kid},
         f"wrote {args.out}: host {args.host} of fleet {args.fleet} may speak for {len(set(ids))} agents "
         f"(key {key.kid})")
    return 0
