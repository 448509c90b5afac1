"""Signed α commands: one envelope format shared by the coordinator (signs) and the agents (verify).

Envelope (msgpack map)::

    {"v": 1, "alg": "hmac-sha256" | "ed25519", "kid": str, "p": bin, "sig": bin}

``sig`` is computed over the raw bytes ``p`` (never over a re-encoding), with HMAC-SHA256 and a
fleet secret, or Ed25519 (``cryptography``) where agents hold only the public key. ``p`` is the
msgpack encoding of the payload::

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
  :class:`CommandVerifier` rejects every ``seq <= last accepted`` (replay).
* ``issued``/``expires`` are Unix seconds; a command is accepted only while
  ``issued - max_skew <= now <= expires``.
* :meth:`CommandVerifier.verify` raises only :class:`CommandRejected` (reason in
  :data:`REASONS`) whatever bytes it is given, and counts every outcome in ``counters``.

Key files (JSON, written 0600 by ``tclfleet keys new``)::

    {"tclfleet_key": 1, "alg": "hmac-sha256", "kid": "...", "secret": "<base64, 32 bytes>"}
    {"tclfleet_key": 1, "alg": "ed25519", "kid": "...", "private": "<base64>", "public": "<base64>"}

An Ed25519 key (the default of ``tclfleet keys new``) also gets a ``<file>.pub`` companion with
only ``public`` — the file to give to agents. :func:`load_key` refuses a secret key file that
group or others may access.

Bounded before trusted: an envelope is size-checked (:data:`ENVELOPE_LIMITS`, from the fleet size
:data:`MAX_FLEET_AGENTS`) and decoded with tight msgpack limits (one map of five entries, short
strings, no arrays) before its signature is checked; the payload is decoded, with limits of its
own, only after the signature verifies. :class:`AuthCache` is bounded in entries and bytes.
Across restarts, :class:`SeqStore` keeps the last accepted ``seq`` per kind on disk.
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import json
import math
import os
import secrets
import threading
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgpack

from edge_agent.modes import MODES

ENVELOPE_VERSION = 1
ALGS = ("hmac-sha256", "ed25519")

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
AUTH_CACHE_BYTES = 4 << 20        # envelope bytes an AuthCache may hold (besides its entry count)
MAX_N = 10_000_000
MAX_ID_LEN = 128
MAX_FLEET_LEN = 128
MAX_KID_LEN = 64
MAX_SPEEDUP = 1e6
MAX_SEQ = (1 << 63) - 1
KINDS = ("cmd", "sig", "ctl")
MAX_CTL_FRAME_BYTES = 65536       # edge_agent.wire.MAX_CTL_BYTES: the plain ctl frame a "ctl" envelope carries
MAX_CAPACITY_KW = 1e8
TWO_PI = 2.0 * math.pi
KEY_FILE_VERSION = 1


class CommandRejected(Exception):
    """A command was refused; ``reason`` is one of :data:`REASONS`, ``detail`` says why."""

    def __init__(self, reason: str, detail: str = "") -> None:
        if reason not in REASONS:
            raise ValueError(f"unknown rejection reason {reason!r}")
        self.reason, self.detail = reason, detail
        super().__init__(f"{reason}: {detail}" if detail else reason)


class KeyFileError(ValueError):
    """A key file cannot be read or is invalid; the message names the file and the field."""


# ---------------------------------------------------------------------------------------- keys

@dataclass(frozen=True)
class FleetKey:
    """One key: an HMAC secret, an Ed25519 private key (signs and verifies) or public key (verifies)."""

    alg: str
    kid: str
    secret: bytes | None = None       # hmac-sha256
    private: bytes | None = None      # ed25519, 32-byte raw seed
    public: bytes | None = None       # ed25519, 32-byte raw public key

    def __post_init__(self) -> None:
        if self.alg not in ALGS:
            raise ValueError(f"alg must be one of {ALGS}, got {self.alg!r}")
        _check_kid(self.kid)
        if self.alg == "hmac-sha256":
            if not isinstance(self.secret, bytes) or len(self.secret) < 16:
                raise ValueError("an hmac-sha256 key needs a secret of at least 16 bytes")
        else:
            if self.private is None and self.public is None:
                raise ValueError("an ed25519 key needs a private or a public key")
            if self.private is not None and len(self.private) != 32:
                raise ValueError("ed25519 private key must be 32 raw bytes")
            if self.public is not None and len(self.public) != 32:
                raise ValueError("ed25519 public key must be 32 raw bytes")

    @property
    def can_sign(self) -> bool:
        return self.secret is not None or self.private is not None

    def public_bytes(self) -> bytes | None:
        """The Ed25519 public key (derived from the private key if needed); None for HMAC."""
        if self.alg != "ed25519":
            return None
        if self.public is not None:
            return self.public
        from cryptography.hazmat.primitives import serialization
        from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

        sk = Ed25519PrivateKey.from_private_bytes(self.private)  # type: ignore[arg-type]
        return sk.public_key().public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)

    def fingerprint(self) -> str:
        """SHA-256 (hex, 16 chars) of the public key, or of the HMAC secret (safe to print)."""
        material = self.public_bytes() if self.alg == "ed25519" else self.secret
        return hashlib.sha256(b"tclfleet-key:" + material).hexdigest()[:16]  # type: ignore[operator]

    def public_only(self) -> FleetKey:
        """The verifying half of an Ed25519 key (an HMAC key has no public half)."""
        if self.alg != "ed25519":
            raise ValueError("an hmac-sha256 key has no public half: agents need the shared secret")
        return FleetKey(alg="ed25519", kid=self.kid, public=self.public_bytes())

    def sign(self, data: bytes) -> bytes:
        if self.alg == "hmac-sha256":
            if self.secret is None:
                raise ValueError("key has no secret")
            return hmac.new(self.secret, data, hashlib.sha256).digest()
        if self.private is None:
            raise ValueError(f"key {self.kid!r} is public-only: it cannot sign")
        from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

        return Ed25519PrivateKey.from_private_bytes(self.private).sign(data)

    def check(self, data: bytes, sig: bytes) -> bool:
        """True when ``sig`` is a valid signature of ``data`` (constant time for HMAC)."""
        if self.alg == "hmac-sha256":
            return hmac.compare_digest(self.sign(data), sig)
        from cryptography.exceptions import InvalidSignature
        from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

        if len(sig) != 64:
            return False
        try:
            Ed25519PublicKey.from_public_bytes(self.public_bytes()).verify(sig, data)  # type: ignore[arg-type]
        except InvalidSignature:
            return False
        return True


def _check_kid(kid: Any) -> None:
    if not isinstance(kid, str) or not (1 <= len(kid) <= MAX_KID_LEN) or not kid.isprintable():
        raise ValueError(f"kid must be a printable string of 1..{MAX_KID_LEN} characters, got {kid!r}")


def generate_key(alg: str = "ed25519", kid: str | None = None) -> FleetKey:
    """A fresh random key (Ed25519 unless ``alg`` says otherwise); ``kid`` defaults to its fingerprint."""
    if alg == "hmac-sha256":
        k = FleetKey(alg=alg, kid="tmp", secret=secrets.token_bytes(32))
    elif alg == "ed25519":
        from cryptography.hazmat.primitives import serialization
        from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

        sk = Ed25519PrivateKey.generate()
        raw = sk.private_bytes(serialization.Encoding.Raw, serialization.PrivateFormat.Raw,
                               serialization.NoEncryption())
        pub = sk.public_key().public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
        k = FleetKey(alg=alg, kid="tmp", private=raw, public=pub)
    else:
        raise ValueError(f"alg must be one of {ALGS}, got {alg!r}")
    return FleetKey(alg=k.alg, kid=kid or k.fingerprint(), secret=k.secret, private=k.private, public=k.public)


def key_to_json(key: FleetKey, public_only: bool = False) -> str:
    doc: dict[str, Any] = {"tclfleet_key": KEY_FILE_VERSION, "alg": key.alg, "kid": key.kid}
    b64 = lambda b: base64.b64encode(b).decode("ascii")  # noqa: E731
    if key.alg == "hmac-sha256":
        if public_only:
            raise ValueError("an hmac-sha256 key has no public half")
        doc["secret"] = b64(key.secret)  # type: ignore[arg-type]
    else:
        if key.private is not None and not public_only:
            doc["private"] = b64(key.private)
        doc["public"] = b64(key.public_bytes())  # type: ignore[arg-type]
    return json.dumps(doc, indent=1) + "\n"


def key_from_json(text: str, source: str = "<key>") -> FleetKey:
    """Parse a key file's text; :class:`KeyFileError` names ``source`` and the bad field."""
    try:
        doc = json.loads(text)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise KeyFileError(f"{source}: not a tclfleet key file (invalid JSON: {e})") from None
    if not isinstance(doc, dict):
        raise KeyFileError(f"{source}: not a tclfleet key file (expected a JSON object)")
    if doc.get("tclfleet_key") != KEY_FILE_VERSION:
        raise KeyFileError(f"{source}: field 'tclfleet_key' = {doc.get('tclfleet_key')!r}: expected {KEY_FILE_VERSION}")
    alg = doc.get("alg")
    if alg not in ALGS:
        raise KeyFileError(f"{source}: field 'alg' = {alg!r}: expected one of {list(ALGS)}")
    kid = doc.get("kid")
    try:
        _check_kid(kid)
    except ValueError as e:
        raise KeyFileError(f"{source}: field 'kid': {e}") from None

    def field(name: str, required: bool) -> bytes | None:
        v = doc.get(name)
        if v is None:
            if required:
                raise KeyFileError(f"{source}: field '{name}' is missing")
            return None
        try:
            return base64.b64decode(v, validate=True)
        except (ValueError, TypeError):
            raise KeyFileError(f"{source}: field '{name}': not valid base64") from None

    extra = set(doc) - {"tclfleet_key", "alg", "kid", "secret", "private", "public"}
    if extra:
        raise KeyFileError(f"{source}: unknown field(s) {sorted(extra)}")
    try:
        if alg == "hmac-sha256":
            return FleetKey(alg=alg, kid=kid, secret=field("secret", True))
        priv, pub = field("private", False), field("public", False)
        key = FleetKey(alg=alg, kid=kid, private=priv, public=pub)
        if priv is not None and pub is not None and FleetKey(alg=alg, kid=kid, private=priv).public_bytes() != pub:
            raise KeyFileError(f"{source}: field 'public' does not match field 'private'")
        return key
    except ValueError as e:
        if isinstance(e, KeyFileError):
            raise
        raise KeyFileError(f"{source}: {e}") from None


MAX_KEY_FILE_BYTES = 16384


def load_key(path: str | Path) -> FleetKey:
    """Read a key file written by ``tclfleet keys new`` (or its ``.pub`` companion).

    A file holding secret material (an HMAC secret or an Ed25519 private key) is refused with
    :class:`KeyFileError` when its mode lets group or others read or write it: a key that has
    been readable by others has to be treated as leaked. Public ``.pub`` files may be 0644."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            mode = os.fstat(f.fileno()).st_mode
            data = f.read(MAX_KEY_FILE_BYTES + 1)
    except OSError as e:
        raise KeyFileError(f"{path}: cannot read: {e.strerror}") from None
    if len(data) > MAX_KEY_FILE_BYTES:
        raise KeyFileError(f"{path}: not a tclfleet key file (larger than {MAX_KEY_FILE_BYTES} bytes)")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise KeyFileError(f"{path}: not a tclfleet key file (not UTF-8 text)") from None
    key = key_from_json(text, str(path))
    if key.can_sign and mode & 0o077:
        raise KeyFileError(f"{path}: secret key file is accessible by group or others (mode {oct(mode & 0o777)}); "
                           f"refusing to use it — run `chmod 600 {path}` (and rotate the key if others could read it)")
    return key


def atomic_write(path: str | Path, data: bytes, mode: int = 0o600, overwrite: bool = False) -> None:
    """Write ``data`` to ``path`` atomically with permissions ``mode``.

    The bytes go to a temporary sibling created with ``mode`` (never world-readable in between),
    are fsync'ed, then renamed over ``path`` (``overwrite``) or hard-linked to it (which fails if
    ``path`` exists, so nothing is clobbered even in a race).
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}-{secrets.token_hex(4)}")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, mode)
        if overwrite:
            os.replace(tmp, path)
        else:
            os.link(tmp, path)
            os.unlink(tmp)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    try:
        dfd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except OSError:
        pass


def save_key(key: FleetKey, path: str | Path, overwrite: bool = False) -> list[Path]:
    """Write a key file (0600) and, for Ed25519, its public ``.pub`` companion (0644)."""
    path = Path(path)
    written = [path]
    pub = path.with_name(path.name + ".pub")
    if not overwrite:
        for p in ([path, pub] if key.alg == "ed25519" else [path]):
            if p.exists():
                raise FileExistsError(f"{p} exists (use --force to overwrite)")
    atomic_write(path, key_to_json(key).encode(), 0o600, overwrite)
    if key.alg == "ed25519":
        atomic_write(pub, key_to_json(key, public_only=True).encode(), 0o644, overwrite)
        written.append(pub)
    return written


def make_keyring(keys: FleetKey | Iterable[FleetKey] | Mapping[str, FleetKey]) -> dict[str, FleetKey]:
    """A ``{kid: FleetKey}`` mapping from a key, a list of keys or a mapping."""
    if isinstance(keys, FleetKey):
        keys = [keys]
    if isinstance(keys, Mapping):
        ring = dict(keys)
        for kid, k in ring.items():
            if not isinstance(k, FleetKey) or k.kid != kid:
                raise ValueError(f"keyring entry {kid!r} must be a FleetKey with that kid")
        return ring
    ring = {}
    for k in keys:
        if not isinstance(k, FleetKey):
            raise TypeError(f"expected FleetKey, got {type(k).__name__}")
        if k.kid in ring:
            raise ValueError(f"duplicate kid {k.kid!r} in keyring")
        ring[k.kid] = k
    return ring


def _as_key(key: FleetKey | bytes | str | Path, kid: str | None) -> FleetKey:
    if isinstance(key, FleetKey):
        return key
    if isinstance(key, (str, Path)):
        return load_key(key)
    if isinstance(key, (bytes, bytearray)):
        return FleetKey(alg="hmac-sha256", kid=kid or "default", secret=bytes(key))
    raise TypeError("key must be a FleetKey, a key-file path or HMAC secret bytes")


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


_BODY_CHECKS = {"cmd": validate_body, "sig": validate_signal_body, "ctl": validate_ctl_body}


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


# ------------------------------------------------------------------------------------- signing

class CommandSigner:
    """Signs command bodies for one fleet with one key, issuing strictly increasing ``seq``.

    Parameters
    ----------
    key : FleetKey, bytes or path
        A signing key (HMAC secret bytes, a :class:`FleetKey`, or a key-file path).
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
        k = _as_key(key, kid)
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
            clean = _BODY_CHECKS[kind](dict(body) if isinstance(body, Mapping) else body)
        except CommandRejected as e:
            raise ValueError(f"invalid command body: {e}") from None
        if not (_is_num(ttl) and math.isfinite(ttl) and ttl > 0):
            raise ValueError(f"ttl must be a positive finite number of seconds, got {ttl!r}")
        issued = time.time() if now is None else float(now)
        payload = {"kind": kind, "fleet": self.fleet, "seq": self.next_seq(), "issued": issued,
                   "expires": issued + float(ttl), "body": clean}
        p = msgpack.packb(payload, use_bin_type=True)
        env = {"v": ENVELOPE_VERSION, "alg": self.key.alg, "kid": self.kid, "p": p, "sig": self.key.sign(p)}
        return msgpack.packb(env, use_bin_type=True)


# ----------------------------------------------------------------------------------- verifying

class SeqStore:
    """The highest accepted ``seq`` per kind, persisted in one JSON file (the agent's state dir).

    ``{"tclfleet_seq": 1, "last_seq": {"cmd": int, "sig": int, ...}}``, rewritten atomically
    (temporary file, fsync, rename) whenever a kind's maximum grows. Verifiers of many agents in
    one worker share one store: a command accepted by 1,000 hosted agents is written once. A
    file that cannot be read is an error naming it (a reset to −1 would re-open every replay).

    Verifiers start from :meth:`initial` — what the file held when this process opened it — not
    from the running maximum: the agents of one worker each accept a command once, and the first
    one to do so must not make it a "replay" for the others."""

    VERSION = 1

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._lock = threading.Lock()
        self.writes = 0
        self._seq: dict[str, int] = {}
        if self.path.exists():
            try:
                doc = json.loads(self.path.read_text(encoding="utf-8"))
                if not isinstance(doc, dict) or doc.get("tclfleet_seq") != self.VERSION:
                    raise ValueError("field 'tclfleet_seq' missing or not 1")
                seqs = doc.get("last_seq")
                if not isinstance(seqs, dict) or not all(
                        isinstance(k, str) and type(v) is int and -1 <= v <= MAX_SEQ for k, v in seqs.items()):
                    raise ValueError("field 'last_seq' must map kinds to integers")
            except (OSError, ValueError) as e:   # JSONDecodeError and UnicodeDecodeError are ValueErrors
                raise ValueError(f"{self.path}: unreadable sequence state ({e}); refusing to start "
                                 "without replay protection (move the file away to reset it)") from None
            self._seq = dict(seqs)
        self._boot = dict(self._seq)

    def initial(self, kind: str) -> int:
        """The highest ``seq`` of ``kind`` accepted before this process started (−1 if none)."""
        return self._boot.get(kind, -1)

    def get(self, kind: str) -> int:
        with self._lock:
            return self._seq.get(kind, -1)

    def advance(self, kind: str, seq: int) -> None:
        """Raise ``kind``'s maximum to ``seq`` and persist it before returning (no-op if not higher)."""
        with self._lock:
            if seq <= self._seq.get(kind, -1):
                return
            new = dict(self._seq, **{kind: int(seq)})
            doc = {"tclfleet_seq": self.VERSION, "last_seq": new}
            self.path.parent.mkdir(parents=True, exist_ok=True)
            atomic_write(self.path, (json.dumps(doc, sort_keys=True) + "\n").encode(), 0o600, overwrite=True)
            self._seq = new
            self.writes += 1


class AuthCache:
    """Results of the stateless checks for the last few envelopes, shared by verifiers of one profile.

    Keyed by the exact envelope bytes, so a cached result is what re-checking those bytes under
    the same keyring would give: a forged or altered envelope is different bytes and is checked
    in full. Thread-safe; holds at most ``size`` entries **and** ``max_bytes`` (each entry costs
    its envelope's length, three times that when it holds an accepted payload, whose decoded
    slot map is about twice the packed one; plus a small constant), evicting oldest first. A
    fleet has one command in force, plus the forgeries an attacker sends, which are cached as
    rejections; an entry larger than the whole budget is not cached (``oversize``)."""

    ENTRY_OVERHEAD = 256

    def __init__(self, profile: tuple, size: int = 16, max_bytes: int = AUTH_CACHE_BYTES) -> None:
        from collections import OrderedDict

        self.profile = profile
        self.size = int(size)
        self.max_bytes = int(max_bytes)
        self._d: OrderedDict[bytes, tuple[Any, int]] = OrderedDict()
        self._lock = threading.Lock()
        self.bytes = 0
        self.hits = self.misses = self.evicted = self.oversize = 0

    def _cost(self, raw: bytes, result: Any) -> int:
        return self.ENTRY_OVERHEAD + len(raw) * (1 if isinstance(result, CommandRejected) else 3)

    def get(self, raw: bytes) -> Any:
        with self._lock:
            v = self._d.get(raw)
            if v is None:
                self.misses += 1
                return None
            self.hits += 1
            self._d.move_to_end(raw)
            return v[0]

    def put(self, raw: bytes, result: Any) -> None:
        cost = self._cost(raw, result)
        with self._lock:
            old = self._d.pop(raw, None)
            if old is not None:
                self.bytes -= old[1]
            if cost > self.max_bytes:
                self.oversize += 1
                return
            self._d[raw] = (result, cost)
            self.bytes += cost
            while len(self._d) > self.size or self.bytes > self.max_bytes:
                _, (_, c) = self._d.popitem(last=False)
                self.bytes -= c
                self.evicted += 1


class CommandVerifier:
    """Verifies command envelopes for one fleet against a keyring.

    Parameters
    ----------
    keyring : FleetKey, list of FleetKey, or {kid: FleetKey}
        Keys accepted (public-only Ed25519 keys suffice).
    fleet : str
        Only commands for this fleet are accepted (``wrong_fleet`` otherwise).
    max_skew : float
        Seconds a command's ``issued`` may lie in the future of the verifier's clock (``future``
        beyond). Expiry is checked strictly: ``now > expires`` is ``expired``.
    max_ttl : float
        Longest validity window ``expires − issued`` accepted, s (``out_of_range`` beyond).
    max_bytes : int, optional
        Largest envelope accepted (``malformed`` beyond), before any parsing; default by kind
        (:data:`ENVELOPE_LIMITS`: a command of a fleet of :data:`MAX_FLEET_AGENTS`, or 1 KiB).
    state_file : path, optional
        Persists the last accepted ``seq`` so a restarted agent still rejects replays.
    seq_store : SeqStore, optional
        The same, shared by the verifiers of one process (one file, one write per new ``seq``
        for all the agents a worker hosts). Either way the new ``seq`` is on disk (atomic
        rename, fsync'ed) before :meth:`verify` returns, so before the command takes effect.
    cache : AuthCache, optional
        Shares the stateless part of verification (envelope, signature, payload and body shape)
        with other verifiers of the same :attr:`profile`: a worker hosting 1,000 agents
        authenticates each command once instead of 1,000 times (its body lists a slot per agent,
        so per-agent checks cost O(N²) per command fleet-wide). Time window and replay are still
        judged by every verifier against its own clock and ``last_seq``.

    Attributes
    ----------
    counters : dict
        ``{"accepted": int, <reason>: int, ...}`` for every call of :meth:`verify`.
    last_seq : int
        Highest accepted sequence number (−1 before any).
    """

    def __init__(self, keyring: FleetKey | Iterable[FleetKey] | Mapping[str, FleetKey], fleet: str,
                 max_skew: float = 5.0, max_ttl: float = 24 * 3600.0, max_bytes: int | None = None,
                 state_file: str | Path | None = None, cache: AuthCache | None = None, kind: str = "cmd",
                 seq_store: SeqStore | None = None) -> None:
        if kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
        self.kind = kind
        self.keyring = make_keyring(keyring)
        if not self.keyring:
            raise ValueError("keyring is empty")
        self.fleet = fleet
        if max_bytes is None:
            max_bytes = ENVELOPE_LIMITS.get(kind, MAX_ENVELOPE_BYTES)
        self.max_skew, self.max_ttl, self.max_bytes = float(max_skew), float(max_ttl), int(max_bytes)
        self.counters: dict[str, int] = {"accepted": 0, **{r: 0 for r in REASONS}}
        self.last_seq = -1
        self.state_file = Path(state_file) if state_file is not None else None
        if self.state_file is not None and self.state_file.exists():
            try:
                self.last_seq = int(self.state_file.read_text().strip())
            except ValueError:
                raise ValueError(f"{self.state_file}: expected an integer sequence number") from None
        self.seq_store = seq_store
        if seq_store is not None:
            self.last_seq = max(self.last_seq, seq_store.initial(kind))
        self._lock = threading.Lock()
        self.cache = None
        if cache is not None:
            self.use_cache(cache)

    @property
    def profile(self) -> tuple:
        """What the stateless checks depend on: fleet, size and ttl limits, and the keyring."""
        ring = tuple(sorted((kid, k.alg, k.fingerprint()) for kid, k in self.keyring.items()))
        return (self.fleet, self.max_bytes, self.max_ttl, ring, self.kind)

    def use_cache(self, cache: AuthCache) -> None:
        """Share authentication results through ``cache`` (made for this verifier's profile)."""
        if cache.profile != self.profile:
            raise ValueError("this AuthCache was made for another keyring, fleet or limits")
        self.cache = cache

    def verify(self, raw: Any, now: float) -> dict[str, Any]:
        """Check an envelope and return its payload ``{"kind", "fleet", "seq", "issued", "expires", "body"}``.

        Order: size and shape of the envelope → key → signature → payload shape → fleet →
        ranges → time window → replay. State (``last_seq``) changes only on acceptance.
        ``now`` (the verifier's Unix time, s) must be finite: a NaN clock would disable the time
        checks, so it raises ``ValueError`` (a caller bug, not a property of the message).
        """
        if isinstance(now, bool) or not isinstance(now, (int, float)) or not math.isfinite(now):
            raise ValueError(f"now must be a finite Unix time in seconds, got {now!r}")
        with self._lock:
            try:
                payload = self._verify(raw, float(now))
            except CommandRejected as e:
                self.counters[e.reason] += 1
                raise
            except Exception as e:  # pragma: no cover - a bug; still never leak another type
                self.counters["malformed"] += 1
                raise CommandRejected("malformed", f"internal: {type(e).__name__}") from None
            if self.seq_store is not None:
                self.seq_store.advance(self.kind, payload["seq"])
            self.last_seq = payload["seq"]
            if self.state_file is not None:
                atomic_write(self.state_file, f"{self.last_seq}\n".encode(), 0o600, overwrite=True)
            self.counters["accepted"] += 1
            return payload

    def _verify(self, raw: Any, now: float) -> dict[str, Any]:
        if not isinstance(raw, (bytes, bytearray, memoryview)):
            raise CommandRejected("malformed", f"expected bytes, got {type(raw).__name__}")
        raw = bytes(raw)
        cache = self.cache
        hit = cache.get(raw) if cache is not None else None
        if hit is None:
            try:
                hit = self._authenticate(raw)
            except CommandRejected as e:
                hit = e
            if cache is not None:
                cache.put(raw, hit)
        if isinstance(hit, CommandRejected):
            raise CommandRejected(hit.reason, hit.detail)
        seq, issued, expires = hit["seq"], hit["issued"], hit["expires"]
        if issued > now + self.max_skew:
            raise CommandRejected("future", f"issued {issued - now:.3f} s ahead of the local clock")
        if now > expires:
            raise CommandRejected("expired", f"expired {now - expires:.3f} s ago")
        if seq <= self.last_seq:
            raise CommandRejected("replayed", f"seq {seq} <= last accepted {self.last_seq}")
        return dict(hit)

    def _authenticate(self, raw: bytes) -> dict[str, Any]:
        """The checks that depend on the bytes alone (not on the clock or on ``last_seq``)."""
        if len(raw) > self.max_bytes:
            raise CommandRejected("malformed", f"envelope of {len(raw)} bytes exceeds {self.max_bytes}")
        env = _unpack(raw, "envelope", envelope_unpack_limits(self.max_bytes))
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
        key = self.keyring.get(kid)
        if key is None:
            raise CommandRejected("unknown_key", f"kid {kid[:MAX_KID_LEN]!r} not in keyring")
        if key.alg != alg:
            raise CommandRejected("bad_signature", f"key {kid!r} is {key.alg}, envelope says {alg}")
        if not key.check(p, sig):
            raise CommandRejected("bad_signature", "signature does not verify")
        limits = PAYLOAD_UNPACK_LIMITS.get(self.kind, PAYLOAD_UNPACK_LIMITS["cmd"])
        payload = _exact_keys(_unpack(p, "payload", limits), {"kind", "fleet", "seq", "issued", "expires", "body"},
                              "payload")
        if payload["kind"] != self.kind:
            raise CommandRejected("malformed", f"payload kind must be {self.kind!r}")
        if not isinstance(payload["fleet"], str):
            raise CommandRejected("malformed", "payload.fleet must be a string")
        if payload["fleet"] != self.fleet:
            raise CommandRejected("wrong_fleet", f"command for fleet {payload['fleet'][:MAX_FLEET_LEN]!r}")
        seq = _int(payload["seq"], "payload.seq")
        if not (0 <= seq <= MAX_SEQ):
            raise CommandRejected("out_of_range", f"seq = {seq} outside [0, 2^63)")
        issued = _finite(payload["issued"], "payload.issued")
        expires = _finite(payload["expires"], "payload.expires")
        if expires < issued:
            raise CommandRejected("out_of_range", "expires < issued")
        if expires - issued > self.max_ttl:
            raise CommandRejected("out_of_range",
                                  f"validity window {expires - issued:g} s > max_ttl {self.max_ttl:g} s")
        body = _BODY_CHECKS[self.kind](payload["body"])
        return {"kind": self.kind, "fleet": payload["fleet"], "seq": seq, "issued": issued, "expires": expires,
                "body": body}
