"""Signed envelopes: the one format of the coordinator's α commands, its regulation signals and the
harness's control frames — packed and signed here (:class:`CommandSigner`), checked by the agents
(:class:`edge_agent.verifier.CommandVerifier`).

Envelope (msgpack map)::

    {"v": 1, "alg": "hmac-sha256" | "ed25519", "kid": str, "p": bin, "sig": bin}

``sig`` is computed over the raw bytes ``p`` (never over a re-encoding), with HMAC-SHA256 and a
fleet secret, or Ed25519 (``cryptography``) where agents hold only the public key (the keys and
their files: :mod:`edge_agent.fleetkeys`). ``p`` is the msgpack encoding of the payload::

    {"kind": "cmd", "fleet": str, "seq": int, "issued": float, "expires": float,
     "body": {"epoch": float, "speedup": float, "alpha": float, "mode": str, "n": int,
              "slots": {agent_id: int}}}

Regulation signal frames use the same envelope with ``"kind": "sig"`` and the body
``{"r": float in [-1, 1], "cap": kW > 0, "base": kW >= 0, "rated"?: kW >= 0}``; a
verifier is made for one kind (a signal can never pass as a command, nor the reverse), and
each kind keeps its own ``last_seq``. Harness control frames (``tclfleet agent`` with
``[harness] control = "signed"``) use kind ``"ctl"`` and the body ``{"frame": bin}``, the plain
ctl frame of ``edge_agent.wire`` (≤ 64 KiB), signed with the harness key. Operator requests to the
coordinator (``coordinator.requests``; the MQTT gateway sends them) use kind ``"req"``, the body
``{"op", "mode"?, "alpha"?, "on"?, "via"}`` (≤ 1 KiB), signed with an operator key the coordinator
trusts; no agent verifier accepts that kind. The envelope, the
payloads and the bodies are declared once in :mod:`tclbase.schema.frames` (``edge_agent/PROTOCOL.md``
shows them); :func:`check_body` checks a body against its declaration.

* ``seq`` grows strictly: :class:`CommandSigner` issues ``max(last + 1, time_ns // 1000)`` and
  persists it before returning, so a restarted coordinator never reuses a sequence number;
  a verifier rejects every ``seq <= last accepted`` (replay).
* ``issued``/``expires`` are Unix seconds; a command is accepted only while
  ``issued - max_skew <= now <= expires``.
* Every check raises :class:`CommandRejected` with a reason of :data:`REASONS`.

Bounded before trusted: an envelope is size-checked (:data:`ENVELOPE_LIMITS`, from the fleet size
:data:`MAX_FLEET_AGENTS`) and decoded against its declaration (one map of five keys, a kid of at
most 64 characters, two bins) before its signature is checked (:func:`unpack_envelope`); the
payload is decoded against the declaration of its kind (at most 16,384 slots of agent names)
only after the signature verifies (:func:`open_payload`).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import msgpack
import msgspec

from edge_agent.fleetkeys import MAX_KID_LEN, FleetKey, as_key
from tclbase.atomic import atomic_write
from tclbase.schema import SchemaError, convert, decode_msgpack
from tclbase.schema.frames import (
    BODIES,
    ENVELOPE_VERSION,
    MAX_CTL_FRAME_BYTES,
    MAX_FLEET_AGENTS,
    MAX_REQUEST_ENVELOPE_BYTES,
    MAX_SEQ,
    PAYLOADS,
    Envelope,
)

__all__ = ["ENVELOPE_VERSION", "MAX_SEQ", "MAX_FLEET_AGENTS", "REASONS", "KINDS", "CommandRejected",
           "CommandSigner", "check_body", "unpack_envelope", "open_payload", "seal", "envelope_limit",
           "ENVELOPE_LIMITS", "MAX_ENVELOPE_BYTES", "MAX_SIG_ENVELOPE_BYTES"]

REASONS = ("unsigned", "bad_signature", "unknown_key", "replayed", "expired", "future", "out_of_range",
           "malformed", "wrong_fleet", "state_io")
# A signer numbers its envelopes max(last + 1, Unix µs) (CommandSigner.next_seq): an honest seq never
# leads its own ``issued`` by more than the signing rate allows. A verifier rejects a seq further than
# this ahead of its own clock (``future``), so one envelope signed with a far-future seq (a leaked
# key, a signer's clock excursion) holds a fleet back for at most this long instead of for good.
SEQ_AHEAD_S = 30.0

# Bounded before trusted: everything decoded before the signature is checked has a size that
# follows from the fleet's size. A command lists one slot per agent (a name of at most 64 ASCII
# characters and a uint32: at most SLOT_ENTRY_BYTES packed), so its envelope is at most
# envelope_limit(MAX_FLEET_AGENTS); signal frames are a few dozen bytes.
SLOT_ENTRY_BYTES = 72
ENVELOPE_OVERHEAD = 1024


def envelope_limit(n_agents: int) -> int:
    """Largest command envelope a fleet of ``n_agents`` produces, bytes."""
    return ENVELOPE_OVERHEAD + SLOT_ENTRY_BYTES * int(n_agents)


MAX_ENVELOPE_BYTES = envelope_limit(MAX_FLEET_AGENTS)    # ≈ 1.13 MiB
MAX_SIG_ENVELOPE_BYTES = 1024
MAX_FLEET_LEN = 128
KINDS = ("cmd", "sig", "ctl", "req")


class CommandRejected(Exception):
    """A command was refused; ``reason`` is one of :data:`REASONS`, ``detail`` says why."""

    def __init__(self, reason: str, detail: str = "") -> None:
        if reason not in REASONS:
            raise ValueError(f"unknown rejection reason {reason!r}")
        self.reason, self.detail = reason, detail
        super().__init__(f"{reason}: {detail}" if detail else reason)



# ---------------------------------------------------------------------------------- validation

def _rejected(e: SchemaError, what: str) -> CommandRejected:
    """A schema failure as a rejection: a value out of its range is ``out_of_range``, anything
    else (shape, type, unknown or missing key, a bad name) ``malformed``; the field is named."""
    reason = "out_of_range" if e.reason in ("range", "nonfinite") and e.path != "kind" else "malformed"
    return CommandRejected(reason, f"{what}.{e.path}: {e.message}" if e.path else f"{what}: {e.message}")


def _fields(body: msgspec.Struct) -> dict[str, Any]:
    """A body's fields as a map, without the optional ones it leaves out (a request's ``alpha``)."""
    return {k: v for k, v in msgspec.structs.asdict(body).items() if v is not msgspec.UNSET}


def check_body(kind: str, body: Any) -> dict[str, Any]:
    """Check a body of ``kind`` (``cmd``, ``sig``, ``ctl``, ``req``) against its declaration
    (:data:`tclbase.schema.frames.BODIES`) and return it normalised (numbers as declared).
    Raises :class:`CommandRejected` ``malformed`` or ``out_of_range``."""
    try:
        return _fields(convert(body, BODIES[kind], "body"))
    except SchemaError as e:
        raise _rejected(e, "body") from None


# msgpack limits of the one decode done without a schema: naming an unsigned envelope (what is
# missing) when it fails its declaration; bounded like everything read before the signature
def envelope_unpack_limits(max_bytes: int) -> dict[str, int]:
    """``msgpack.unpackb`` limits for an envelope of at most ``max_bytes`` (before authentication)."""
    return dict(raw=False, strict_map_key=True, use_list=True, max_ext_len=0, max_bin_len=int(max_bytes),
                max_str_len=4 * MAX_KID_LEN, max_array_len=0, max_map_len=8)


ENVELOPE_LIMITS = {"cmd": MAX_ENVELOPE_BYTES, "sig": MAX_SIG_ENVELOPE_BYTES, "ctl": MAX_CTL_FRAME_BYTES + 1024,
                   "req": MAX_REQUEST_ENVELOPE_BYTES}


def _unsigned(raw: bytes, max_bytes: int) -> bool:
    try:
        env = msgpack.unpackb(raw, **envelope_unpack_limits(max_bytes))
    except Exception:  # noqa: BLE001 - it already failed its declaration: malformed
        return False
    return isinstance(env, dict) and env.get("sig") in (None, b"")


def unpack_envelope(raw: bytes, max_bytes: int) -> tuple[str, str, bytes, bytes]:
    """``(alg, kid, p, sig)`` of an envelope of at most ``max_bytes``, before anything in it is
    trusted: size, then its declaration (:class:`tclbase.schema.frames.Envelope`: five keys,
    a known version and alg, a short kid, two bins) — the signature is the verifier's to check.

    Raises :class:`CommandRejected` ``malformed``, or ``unsigned`` when it carries no signature."""
    if len(raw) > max_bytes:
        raise CommandRejected("malformed", f"envelope of {len(raw)} bytes exceeds {max_bytes}")
    try:
        env = decode_msgpack(raw, Envelope, max_bytes, "envelope")
    except SchemaError as e:
        if _unsigned(raw, max_bytes):
            raise CommandRejected("unsigned", "envelope carries no signature") from None
        raise CommandRejected("malformed", str(e)) from None
    if not env.sig:
        raise CommandRejected("unsigned", "envelope carries no signature")
    return env.alg, env.kid, env.p, env.sig


def open_payload(p: bytes, kind: str, fleet: str, max_ttl: float) -> dict[str, Any]:
    """The payload ``p`` of an envelope whose signature verified, decoded against the declaration
    of its ``kind`` (:data:`tclbase.schema.frames.PAYLOADS`: kind, fleet, seq, times, body) and
    checked: the fleet (``wrong_fleet``) and a validity window of at most ``max_ttl`` s. Returns
    ``{"kind", "fleet", "seq", "issued", "expires", "body"}`` normalised; the time window and
    replay are the verifier's to judge."""
    try:
        pl = decode_msgpack(p, PAYLOADS[kind], ENVELOPE_LIMITS[kind], "payload")
    except SchemaError as e:
        raise _rejected(e, "payload") from None
    if pl.fleet != fleet:
        raise CommandRejected("wrong_fleet", f"command for fleet {pl.fleet!r}")
    if pl.expires < pl.issued:
        raise CommandRejected("out_of_range", "expires < issued")
    if pl.expires - pl.issued > max_ttl:
        raise CommandRejected("out_of_range",
                              f"validity window {pl.expires - pl.issued:g} s > max_ttl {max_ttl:g} s")
    return {"kind": kind, "fleet": pl.fleet, "seq": pl.seq, "issued": float(pl.issued),
            "expires": float(pl.expires), "body": _fields(pl.body)}


def seal(key: FleetKey, payload: Mapping[str, Any]) -> bytes:
    """The envelope of ``payload``: its msgpack bytes ``p``, signed by ``key`` over exactly those bytes."""
    p = msgpack.packb(payload, use_bin_type=True)
    return msgpack.packb({"v": ENVELOPE_VERSION, "alg": key.alg, "kid": key.kid, "p": p, "sig": key.sign(p)},
                         use_bin_type=True)


# ------------------------------------------------------------------------------------- signing

class CommandSigner:
    """Signs command bodies for one fleet with one key, issuing strictly increasing ``seq``.

    Parameters
    ----------
    key : FleetKey, bytes or path
        A signing key (HMAC secret bytes, a :class:`~edge_agent.fleetkeys.FleetKey`, or a key-file path).
    kid : str
        Key id written into the envelope (must match the key's kid for a FleetKey/key file).
    fleet : str
        Fleet name; verifiers reject commands for another fleet.
    seq_file : path, optional
        File holding the last issued ``seq``; read at start, rewritten (atomically, fsync'ed)
        before each envelope is returned. Without it, ``seq`` still starts from the clock in µs,
        so a restart only repeats a seq if the wall clock went backwards.
    """

    def __init__(self, key: FleetKey | bytes | str | Path, kid: str | None, fleet: str,
                 seq_file: str | Path | None = None) -> None:
        k = as_key(key, kid)
        if kid is not None and k.kid != kid:
            if isinstance(key, FleetKey) or isinstance(key, (str, Path)):
                raise ValueError(f"kid {kid!r} does not match the key's kid {k.kid!r}")
        if not k.can_sign:
            raise ValueError(f"key {k.kid!r} is public-only: it cannot sign")
        if not isinstance(fleet, str) or not (1 <= len(fleet) <= MAX_FLEET_LEN):
            raise ValueError(f"fleet must be a string of 1..{MAX_FLEET_LEN} characters")
        self.key, self.kid, self.fleet = k, k.kid, fleet
        self.seq_file = Path(seq_file) if seq_file is not None else None
        self._lock = threading.Lock()
        self.last_seq = 0
        if self.seq_file is not None and self.seq_file.exists():
            text = self.seq_file.read_text().strip()
            try:
                self.last_seq = int(text)
            except ValueError:
                raise ValueError(f"{self.seq_file}: expected an integer sequence number, got {text[:40]!r}") from None

    def next_seq(self) -> int:
        with self._lock:
            seq = max(self.last_seq + 1, time.time_ns() // 1000)
            if seq > MAX_SEQ:
                raise OverflowError("sequence number exhausted")
            if self.seq_file is not None:
                atomic_write(self.seq_file, f"{seq}\n".encode(), 0o600, overwrite=True)
            self.last_seq = seq
            return seq

    def sign(self, body: Mapping[str, Any], ttl: float, now: float | None = None, kind: str = "cmd") -> bytes:
        """Validate ``body``, wrap it in a payload valid for ``ttl`` seconds and sign it.

        ``kind``: ``"cmd"`` (α command), ``"sig"`` (regulation signal), ``"ctl"`` or ``"req"``
        (an operator request to the coordinator). Returns the msgpack
        envelope bytes. Raises ``ValueError`` for an invalid body or ttl (the signer refuses to
        emit what a verifier would reject).
        """
        if kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
        try:
            clean = check_body(kind, dict(body) if isinstance(body, Mapping) else body)
        except CommandRejected as e:
            raise ValueError(f"invalid command body: {e}") from None
        if not (type(ttl) in (int, float) and math.isfinite(ttl) and ttl > 0):
            raise ValueError(f"ttl must be a positive finite number of seconds, got {ttl!r}")
        issued = time.time() if now is None else float(now)
        payload = {"kind": kind, "fleet": self.fleet, "seq": self.next_seq(), "issued": issued,
                   "expires": issued + float(ttl), "body": clean}
        return seal(self.key, payload)
