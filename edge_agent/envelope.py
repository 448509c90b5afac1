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
``{"r": float in [-1, 1], "cap": kW > 0, "base": kW >= 0}`` (:func:`validate_signal_body`); a
verifier is made for one kind (a signal can never pass as a command, nor the reverse), and
each kind keeps its own ``last_seq``. Harness control frames (``tclfleet agent`` with
``[harness] control = "signed"``) use kind ``"ctl"`` and the body ``{"frame": bin}``, the plain
ctl frame of ``edge_agent.wire`` (≤ 64 KiB, :func:`validate_ctl_body`), signed with the harness key.

* ``seq`` grows strictly: :class:`CommandSigner` issues ``max(last + 1, time_ns // 1000)`` and
  persists it before returning, so a restarted coordinator never reuses a sequence number;
  a verifier rejects every ``seq <= last accepted`` (replay).
* ``issued``/``expires`` are Unix seconds; a command is accepted only while
  ``issued - max_skew <= now <= expires``.
* Every check raises :class:`CommandRejected` with a reason of :data:`REASONS`.

Bounded before trusted: an envelope is size-checked (:data:`ENVELOPE_LIMITS`, from the fleet size
:data:`MAX_FLEET_AGENTS`) and decoded with tight msgpack limits (one map of five entries, short
strings, no arrays) before its signature is checked (:func:`unpack_envelope`); the payload is
decoded, with limits of its own, only after the signature verifies (:func:`open_payload`).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import msgpack

from edge_agent.atomic import atomic_write
from edge_agent.fleetkeys import ALGS, MAX_KID_LEN, FleetKey, as_key
from edge_agent.modes import MODES

ENVELOPE_VERSION = 1

REASONS = ("unsigned", "bad_signature", "unknown_key", "replayed", "expired", "future", "out_of_range",
           "malformed", "wrong_fleet")

# Bounded before trusted: everything decoded before the signature is checked has a size that
# follows from the fleet's size. A command lists one slot per agent (a name of at most 64 ASCII
# characters and a uint32: at most SLOT_ENTRY_BYTES packed), so its envelope is at most
# envelope_limit(MAX_FLEET_AGENTS); signal frames are a few dozen bytes.
MAX_FLEET_AGENTS = 16_384
SLOT_ENTRY_BYTES = 72
ENVELOPE_OVERHEAD = 1024


def envelope_limit(n_agents: int) -> int:
    """Largest command envelope a fleet of ``n_agents`` produces, bytes."""
    return ENVELOPE_OVERHEAD + SLOT_ENTRY_BYTES * int(n_agents)


MAX_ENVELOPE_BYTES = envelope_limit(MAX_FLEET_AGENTS)    # ≈ 1.13 MiB
MAX_SIG_ENVELOPE_BYTES = 1024
MAX_SLOTS = MAX_FLEET_AGENTS
MAX_N = 10_000_000
MAX_ID_LEN = 128
MAX_FLEET_LEN = 128
MAX_SPEEDUP = 1e6
MAX_SEQ = (1 << 63) - 1
KINDS = ("cmd", "sig", "ctl")
MAX_CTL_FRAME_BYTES = 65536       # edge_agent.wire.MAX_CTL_BYTES: the plain ctl frame a "ctl" envelope carries
MAX_CAPACITY_KW = 1e8
TWO_PI = 2.0 * math.pi


class CommandRejected(Exception):
    """A command was refused; ``reason`` is one of :data:`REASONS`, ``detail`` says why."""

    def __init__(self, reason: str, detail: str = "") -> None:
        if reason not in REASONS:
            raise ValueError(f"unknown rejection reason {reason!r}")
        self.reason, self.detail = reason, detail
        super().__init__(f"{reason}: {detail}" if detail else reason)



# ---------------------------------------------------------------------------------- validation

def _is_num(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _finite(x: Any, name: str) -> float:
    if not _is_num(x):
        raise CommandRejected("malformed", f"{name} must be a number, got {type(x).__name__}")
    try:
        v = float(x)
    except OverflowError:
        raise CommandRejected("out_of_range", f"{name} overflows a float") from None
    if not math.isfinite(v):
        raise CommandRejected("out_of_range", f"{name} must be finite, got {v!r}")
    return v


def _int(x: Any, name: str) -> int:
    if not isinstance(x, int) or isinstance(x, bool):
        raise CommandRejected("malformed", f"{name} must be an integer, got {type(x).__name__}")
    return x


def _exact_keys(m: Any, keys: set[str], name: str) -> dict:
    if not isinstance(m, dict):
        raise CommandRejected("malformed", f"{name} must be a map, got {type(m).__name__}")
    got = set(m)
    if got != keys:
        missing, extra = sorted(keys - got), sorted(map(repr, got - keys))
        raise CommandRejected("malformed", f"{name}: missing {missing}, unexpected {extra}")
    return m


def validate_body(body: Any) -> dict[str, Any]:
    """Check a command body's types and ranges; return a normalised copy (floats as float).

    Raises :class:`CommandRejected` ``malformed`` (wrong shape/type) or ``out_of_range``.
    """
    b = _exact_keys(body, {"epoch", "speedup", "alpha", "mode", "n", "slots"}, "body")
    epoch = _finite(b["epoch"], "body.epoch")
    if epoch < 0:
        raise CommandRejected("out_of_range", f"body.epoch = {epoch} must be >= 0 (Unix s)")
    speedup = _finite(b["speedup"], "body.speedup")
    if not (0 < speedup <= MAX_SPEEDUP):
        raise CommandRejected("out_of_range", f"body.speedup = {speedup} must be in (0, {MAX_SPEEDUP:g}]")
    alpha = _finite(b["alpha"], "body.alpha")
    if not (0.0 <= alpha <= TWO_PI):
        raise CommandRejected("out_of_range", f"body.alpha = {alpha} rad must be in [0, 2π]")
    mode = b["mode"]
    if not isinstance(mode, str):
        raise CommandRejected("malformed", "body.mode must be a string")
    if mode not in MODES:
        raise CommandRejected("out_of_range", f"body.mode = {mode[:32]!r} must be one of {list(MODES)}")
    n = _int(b["n"], "body.n")
    if not (1 <= n <= MAX_N):
        raise CommandRejected("out_of_range", f"body.n = {n} must be in [1, {MAX_N}]")
    slots = b["slots"]
    if not isinstance(slots, dict):
        raise CommandRejected("malformed", "body.slots must be a map {agent_id: slot}")
    if len(slots) > min(n, MAX_SLOTS):
        raise CommandRejected("out_of_range", f"body.slots has {len(slots)} entries, more than n = {n}")
    out_slots: dict[str, int] = {}
    for aid, k in slots.items():
        if not isinstance(aid, str):
            raise CommandRejected("malformed", "body.slots keys must be agent-id strings")
        if not (1 <= len(aid) <= MAX_ID_LEN) or not aid.isprintable():
            raise CommandRejected("out_of_range", f"agent id {aid[:32]!r} must be 1..{MAX_ID_LEN} printable chars")
        k = _int(k, f"body.slots[{aid[:32]!r}]")
        if not (0 <= k < n):
            raise CommandRejected("out_of_range", f"body.slots[{aid[:32]!r}] = {k} must be in [0, n = {n})")
        out_slots[aid] = k
    return {"epoch": epoch, "speedup": speedup, "alpha": alpha, "mode": mode, "n": n, "slots": out_slots}


def validate_signal_body(body: Any) -> dict[str, Any]:
    """Check a regulation signal body: ``r`` (normalised signal, [−1, 1]), ``cap`` (committed
    capacity, kW, > 0) and ``base`` (baseline, kW, ≥ 0); returns a normalised copy."""
    b = _exact_keys(body, {"r", "cap", "base"}, "body")
    r = _finite(b["r"], "body.r")
    if not -1.0 <= r <= 1.0:
        raise CommandRejected("out_of_range", f"body.r = {r} must be in [-1, 1]")
    cap = _finite(b["cap"], "body.cap")
    if not 0.0 < cap <= MAX_CAPACITY_KW:
        raise CommandRejected("out_of_range", f"body.cap = {cap} kW must be in (0, {MAX_CAPACITY_KW:g}]")
    base = _finite(b["base"], "body.base")
    if not 0.0 <= base <= MAX_CAPACITY_KW:
        raise CommandRejected("out_of_range", f"body.base = {base} kW must be in [0, {MAX_CAPACITY_KW:g}]")
    return {"r": r, "cap": cap, "base": base}


def validate_ctl_body(body: Any) -> dict[str, Any]:
    """Check a harness control body: ``frame``, the bytes of a plain ctl frame (``edge_agent.wire``,
    decoded and validated by the agent once the envelope verifies)."""
    b = _exact_keys(body, {"frame"}, "body")
    frame = b["frame"]
    if not isinstance(frame, bytes) or not 0 < len(frame) <= MAX_CTL_FRAME_BYTES:
        raise CommandRejected("malformed", f"body.frame must be 1..{MAX_CTL_FRAME_BYTES} bytes of bin")
    return {"frame": frame}


BODY_CHECKS = {"cmd": validate_body, "sig": validate_signal_body, "ctl": validate_ctl_body}


# msgpack limits, per decode. The envelope (decoded before the signature is checked) is one map
# of 5 short strings and two bins: no arrays, no ext, no large maps. A payload is decoded only
# once its signature verifies, still with limits (a leaked key must not buy unbounded work).
_BASE_LIMITS = dict(raw=False, strict_map_key=True, use_list=True, max_ext_len=0)


def envelope_unpack_limits(max_bytes: int) -> dict[str, int]:
    """``msgpack.unpackb`` limits for an envelope of at most ``max_bytes`` (before authentication)."""
    return dict(_BASE_LIMITS, max_bin_len=int(max_bytes), max_str_len=4 * MAX_KID_LEN, max_array_len=0,
                max_map_len=8)   # 5 keys; a few more so a stray or bare payload map is named, not just refused


PAYLOAD_UNPACK_LIMITS = {
    # 6 payload keys, 6 body keys, one slot per agent; strings: fleet, kind, mode, agent ids
    "cmd": dict(_BASE_LIMITS, max_bin_len=0, max_str_len=4 * MAX_ID_LEN, max_array_len=0,
                max_map_len=MAX_SLOTS),
    "sig": dict(_BASE_LIMITS, max_bin_len=0, max_str_len=4 * MAX_FLEET_LEN, max_array_len=0, max_map_len=8),
    "ctl": dict(_BASE_LIMITS, max_bin_len=MAX_CTL_FRAME_BYTES, max_str_len=4 * MAX_FLEET_LEN, max_array_len=0,
                max_map_len=8),
}
ENVELOPE_LIMITS = {"cmd": MAX_ENVELOPE_BYTES, "sig": MAX_SIG_ENVELOPE_BYTES, "ctl": MAX_CTL_FRAME_BYTES + 1024}


def _unpack(raw: bytes, what: str, limits: Mapping[str, Any]) -> Any:
    try:
        return msgpack.unpackb(raw, **limits)
    except Exception as e:  # msgpack raises many types (ExtraData, FormatError, StackError, ValueError, ...)
        raise CommandRejected("malformed", f"{what} is not valid msgpack within limits ({type(e).__name__})") from None


def unpack_envelope(raw: bytes, max_bytes: int) -> tuple[str, str, bytes, bytes]:
    """``(alg, kid, p, sig)`` of an envelope of at most ``max_bytes``, before anything in it is
    trusted: size, msgpack limits, shape and version (the signature is the verifier's to check).

    Raises :class:`CommandRejected` ``malformed``, or ``unsigned`` when it carries no signature."""
    if len(raw) > max_bytes:
        raise CommandRejected("malformed", f"envelope of {len(raw)} bytes exceeds {max_bytes}")
    env = _unpack(raw, "envelope", envelope_unpack_limits(max_bytes))
    if not isinstance(env, dict):
        raise CommandRejected("malformed", "envelope must be a map")
    if "sig" not in env or env.get("sig") in (None, b""):
        raise CommandRejected("unsigned", "envelope carries no signature")
    env = _exact_keys(env, {"v", "alg", "kid", "p", "sig"}, "envelope")
    if env["v"] != ENVELOPE_VERSION or isinstance(env["v"], bool):
        raise CommandRejected("malformed", f"envelope version {env['v']!r} != {ENVELOPE_VERSION}")
    alg, kid, p, sig = env["alg"], env["kid"], env["p"], env["sig"]
    if not isinstance(alg, str) or alg not in ALGS:
        raise CommandRejected("malformed", "unknown alg")
    if not isinstance(kid, str) or not isinstance(p, bytes) or not isinstance(sig, bytes):
        raise CommandRejected("malformed", "kid must be str; p and sig must be bin")
    return alg, kid, p, sig


def open_payload(p: bytes, kind: str, fleet: str, max_ttl: float) -> dict[str, Any]:
    """The payload ``p`` of an envelope whose signature verified, decoded (with the limits of its
    ``kind``) and checked: kind, fleet (``wrong_fleet``), ``seq``, a validity window of at most
    ``max_ttl`` s, and the body of its kind. Returns ``{"kind", "fleet", "seq", "issued",
    "expires", "body"}`` normalised; the time window and replay are the verifier's to judge."""
    limits = PAYLOAD_UNPACK_LIMITS.get(kind, PAYLOAD_UNPACK_LIMITS["cmd"])
    payload = _exact_keys(_unpack(p, "payload", limits), {"kind", "fleet", "seq", "issued", "expires", "body"},
                          "payload")
    if payload["kind"] != kind:
        raise CommandRejected("malformed", f"payload kind must be {kind!r}")
    if not isinstance(payload["fleet"], str):
        raise CommandRejected("malformed", "payload.fleet must be a string")
    if payload["fleet"] != fleet:
        raise CommandRejected("wrong_fleet", f"command for fleet {payload['fleet'][:MAX_FLEET_LEN]!r}")
    seq = _int(payload["seq"], "payload.seq")
    if not (0 <= seq <= MAX_SEQ):
        raise CommandRejected("out_of_range", f"seq = {seq} outside [0, 2^63)")
    issued = _finite(payload["issued"], "payload.issued")
    expires = _finite(payload["expires"], "payload.expires")
    if expires < issued:
        raise CommandRejected("out_of_range", "expires < issued")
    if expires - issued > max_ttl:
        raise CommandRejected("out_of_range",
                              f"validity window {expires - issued:g} s > max_ttl {max_ttl:g} s")
    body = BODY_CHECKS[kind](payload["body"])
    return {"kind": kind, "fleet": payload["fleet"], "seq": seq, "issued": issued, "expires": expires,
            "body": body}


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

        ``kind``: ``"cmd"`` (α command) or ``"sig"`` (regulation signal). Returns the msgpack
        envelope bytes. Raises ``ValueError`` for an invalid body or ttl (the signer refuses to
        emit what a verifier would reject).
        """
        if kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
        try:
            clean = BODY_CHECKS[kind](dict(body) if isinstance(body, Mapping) else body)
        except CommandRejected as e:
            raise ValueError(f"invalid command body: {e}") from None
        if not (_is_num(ttl) and math.isfinite(ttl) and ttl > 0):
            raise ValueError(f"ttl must be a positive finite number of seconds, got {ttl!r}")
        issued = time.time() if now is None else float(now)
        payload = {"kind": kind, "fleet": self.fleet, "seq": self.next_seq(), "issued": issued,
                   "expires": issued + float(ttl), "body": clean}
        return seal(self.key, payload)
