"""``tclfleet keys`` (command-signing keys), ``tclfleet dnn`` (train/evaluate/predict),
``tclfleet loadfollow`` and ``tclfleet report`` (telemetry store)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from tclfleet.cli import UsageError


def register(sub: argparse._SubParsersAction) -> None:
    _register_keys(sub)


# ------------------------------------------------------------------------------------------ keys

def _register_keys(sub: argparse._SubParsersAction) -> None:
    k = sub.add_parser("keys", help="create or inspect command-signing keys",
                       description="Fleet keys sign the coordinator's α commands (edge_agent.auth). "
                                   "HMAC-SHA256 keys are shared secrets; Ed25519 keys let agents hold only "
                                   "the public half (written beside the key as <file>.pub).")
    ks = k.add_subparsers(dest="keys_command", metavar="ACTION")
    ks.required = True
    n = ks.add_parser("new", help="generate a key file (0600, atomic; refuses to overwrite)")
    n.add_argument("--out", required=True, help="key file to write, e.g. fleet.key")
    n.add_argument("--ed25519", action="store_true", help="Ed25519 key pair instead of an HMAC-SHA256 secret")
    n.add_argument("--kid", help="key id (default: the key's fingerprint)")
    n.add_argument("--force", action="store_true", help="overwrite an existing file")
    n.set_defaults(func=_keys_new)
    s = ks.add_parser("show", help="print a key file's algorithm, id and fingerprint (never the secret)")
    s.add_argument("file", help="key file (or .pub)")
    s.add_argument("--json", action="store_true", help="machine-readable output")
    s.set_defaults(func=_keys_show)


def _keys_new(args: argparse.Namespace) -> int:
    from edge_agent.auth import generate_key, save_key

    try:
        key = generate_key("ed25519" if args.ed25519 else "hmac-sha256", kid=args.kid)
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

    from edge_agent.auth import KeyFileError, load_key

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
    mode = Path(args.file).stat().st_mode & 0o077
    if key.can_sign and mode:
        print(f"warning: {args.file} is readable by group/others (mode {oct(Path(args.file).stat().st_mode & 0o777)})",
              file=sys.stderr)
    return 0
