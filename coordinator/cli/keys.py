"""``tclfleet keys``: create or inspect command-signing keys."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from tclfleet.errors import UsageError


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
    n.add_argument("--out", required=True, help="key file to write, e.g. fleet.key")
    alg = n.add_mutually_exclusive_group()
    alg.add_argument("--ed25519", action="store_true", help="Ed25519 key pair (the default)")
    alg.add_argument("--hmac", action="store_true",
                     help="HMAC-SHA256 shared secret instead (agents then hold the signing secret)")
    n.add_argument("--kid", help="key id (default: the key's fingerprint)")
    n.add_argument("--force", action="store_true", help="overwrite an existing file")
    n.set_defaults(func=_keys_new)
    s = ks.add_parser("show", help="print a key file's algorithm, id and fingerprint (never the secret)")
    s.add_argument("file", help="key file (or .pub)")
    s.add_argument("--json", action="store_true", help="machine-readable output")
    s.set_defaults(func=_keys_show)


def _keys_new(args: argparse.Namespace) -> int:
    from edge_agent.fleetkeys import generate_key, save_key

    try:
        key = generate_key("hmac-sha256" if args.hmac else "ed25519", kid=args.kid)
    except ValueError as e:
        raise UsageError(str(e)) from None
    try:
        written = save_key(key, args.out, overwrite=args.force)
    except FileExistsError as e:
        raise UsageError(str(e)) from None
    except OSError as e:
        raise UsageError(f"cannot write {args.out}: {e.strerror}") from None
    for p in written:
        print(f"wrote {p}")
    print(f"alg={key.alg} kid={key.kid} fingerprint={key.fingerprint()}")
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
    if args.json:
        print(json.dumps(info, indent=1))
    else:
        for kk, v in info.items():
            if v is not None:
                print(f"{kk}: {v}")
    return 0
