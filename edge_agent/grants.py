"""Host grants: which agent ids a host (a worker on the host transport) may speak for.

Why. On the host transport (:mod:`edge_agent.host_transport`) a worker puts one gossip batch and one
roster for all its agents. The deploy ACL confines the *keys* a worker may put
(``host/<own>/…``), not what is inside them: without more, a batch entry or a roster of host
``w1`` may name ``g0`` of host ``w2``, and ``w1`` then gossips as ``g0`` or keeps a dead ``g0``
present (its consensus mass never leaves). A grant binds a host to its ids with the fleet key,
which no worker holds on an Ed25519 fleet (agents and workers hold the public half only).

Format: the envelope of :mod:`edge_agent.envelope` (``{"v": 1, "alg", "kid", "p", "sig"}``, the
signature over the raw bytes ``p``) whose payload is::

    {"kind": "grant", "fleet": str, "host": str, "ids": [agent id, ...], "issued": unix s}

The payload's ``kind`` keeps a grant from ever passing as a command, signal or ctl frame (each
verifier accepts one kind) and the reverse. A grant does not expire: it is revoked by
re-provisioning the host (a new grant; the deploy ACL, which names the same principal, is the
other half). Who signs: ``tclfleet deploy install`` for a host worker (given the signing key on
the admin machine; only the public half is installed), ``tclfleet keys grant``, and the fleet
harness for its emulated hosts. Receivers verify a roster's grant once (cached by its bytes) and
drop, counted, batch entries and roster ids the grant does not name (PROTOCOL.md §3a).
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterable

import msgpack

from tclbase.keyexpr import check_name
from tclbase.schema.frames import MAX_GRANT_BYTES

from .fleetkeys import FleetKey


class GrantError(ValueError):
    """A grant that does not verify; ``reason`` is the counter suffix (``drop_grant_<reason>``)."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


def sign_grant(key: FleetKey, fleet: str, host: str, ids: Iterable[str], issued: float | None = None) -> bytes:
    """A grant letting ``host`` speak for ``ids`` in ``fleet``, signed with ``key`` (the fleet's
    signing key). Raises ``ValueError`` for a bad name or a public-only key."""
    check_name(fleet, "fleet")
    check_name(host, "host")
    ids = sorted({check_name(i, "agent id") for i in ids})
    p = msgpack.packb({"kind": "grant", "fleet": fleet, "host": host, "ids": ids,
                       "issued": float(time.time() if issued is None else issued)}, use_bin_type=True)
    if len(p) > MAX_GRANT_BYTES - 256:
        raise ValueError(f"a grant of {len(ids)} ids is larger than {MAX_GRANT_BYTES} bytes")
    return msgpack.packb({"v": 1, "alg": key.alg, "kid": key.kid, "p": p, "sig": key.sign(p)}, use_bin_type=True)


def verify_grant(raw: bytes, keyring: dict[str, FleetKey], fleet: str, host: str) -> frozenset[str]:
    """The ids a valid grant of ``host`` in ``fleet`` names; raises :class:`GrantError`
    (``size``, ``malformed``, ``unknown_kid``, ``bad_signature``, ``kind``, ``fleet``, ``host``)."""
    if not isinstance(raw, (bytes, bytearray)) or len(raw) > MAX_GRANT_BYTES:
        raise GrantError("size", f"not bytes or larger than {MAX_GRANT_BYTES} B")
    try:
        env = msgpack.unpackb(raw, raw=False, strict_map_key=True)
    except Exception as e:
        raise GrantError("malformed", f"not msgpack ({type(e).__name__})") from None
    if not (isinstance(env, dict) and env.get("v") == 1 and isinstance(env.get("p"), bytes)
            and isinstance(env.get("sig"), bytes) and isinstance(env.get("kid"), str)):
        raise GrantError("malformed", "not a v1 envelope {v, alg, kid, p, sig}")
    key = keyring.get(env["kid"])
    if key is None:
        raise GrantError("unknown_kid", f"key id {env['kid']!r} is not trusted")
    if env.get("alg") != key.alg or not key.check(env["p"], env["sig"]):
        raise GrantError("bad_signature", f"not signed by key {key.kid!r}")
    try:
        p = msgpack.unpackb(env["p"], raw=False, strict_map_key=True)
    except Exception:
        raise GrantError("malformed", "payload is not msgpack") from None
    if not isinstance(p, dict) or p.get("kind") != "grant":
        raise GrantError("kind", f"payload kind {p.get('kind') if isinstance(p, dict) else None!r}, not 'grant'")
    if p.get("fleet") != fleet:
        raise GrantError("fleet", f"granted in fleet {p.get('fleet')!r}, not {fleet!r}")
    if p.get("host") != host:
        raise GrantError("host", f"granted to host {p.get('host')!r}, not {host!r}")
    ids, issued = p.get("ids"), p.get("issued")
    if not (isinstance(ids, list) and all(isinstance(i, str) for i in ids)
            and isinstance(issued, (int, float)) and math.isfinite(issued)):
        raise GrantError("malformed", "ids must be a list of names and issued a number")
    return frozenset(ids)
