"""Fleet keys: the key material that signs and verifies envelopes (:mod:`edge_agent.envelope`), and
the key files that hold it.

A :class:`FleetKey` is an HMAC-SHA256 fleet secret, or an Ed25519 key (``cryptography``) whose
public half is all an agent needs. Key files (JSON, written 0600 by ``tclfleet keys new``)::

    {"tclfleet_key": 1, "alg": "hmac-sha256", "kid": "...", "secret": "<base64, 32 bytes>"}
    {"tclfleet_key": 1, "alg": "ed25519", "kid": "...", "private": "<base64>", "public": "<base64>"}

An Ed25519 key (the default of ``tclfleet keys new``) also gets a ``<file>.pub`` companion with
only ``public`` — the file to give to agents. :func:`load_key` refuses a secret key file that
group or others may access.
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import json
import os
import secrets
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tclbase.atomic import atomic_write
from tclbase.jsondoc import json_object, one_of

ALGS = ("hmac-sha256", "ed25519")
MAX_KID_LEN = 64
KEY_FILE_VERSION = 1
MAX_KEY_FILE_BYTES = 16384


class KeyFileError(ValueError):
    """A key file cannot be read or is invalid; the message names the file and the field."""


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
    doc = json_object(text, source, KeyFileError, "tclfleet key file")
    one_of(doc, "tclfleet_key", (KEY_FILE_VERSION,), source, KeyFileError)
    alg = one_of(doc, "alg", ALGS, source, KeyFileError)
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


def secret_mode_problem(st: os.stat_result) -> str | None:
    """Why a file holding a secret must not be used with these permissions, or None.

    Allowed: readable by its owner and, at most, by its group when that group is one of this
    process's groups (the service's group: ``root:tclfleet`` 0640, what ``tclfleet deploy install
    --group`` writes and deploy/README.md's ``chmod -R g+rX`` gives). Refused: anything for others,
    write or execute for the group, and read for a group this process is not in."""
    mode = st.st_mode & 0o777
    if mode & 0o007:
        return f"accessible by group or others (others may use it: mode {oct(mode)})"
    if mode & 0o030:
        return f"accessible by group or others (its group may write it: mode {oct(mode)})"
    if mode & 0o040 and st.st_gid != os.getegid() and st.st_gid not in os.getgroups():
        return (f"accessible by group or others (group {_group_name(st.st_gid)} may read it, mode {oct(mode)}, and "
                "this service is not in that group: only the service's own group may)")
    return None


def _group_name(gid: int) -> str:
    try:
        import grp

        return repr(grp.getgrgid(gid).gr_name)
    except (ImportError, KeyError):
        return str(gid)


def load_key(path: str | Path) -> FleetKey:
    """Read a key file written by ``tclfleet keys new`` (or its ``.pub`` companion).

    A file holding secret material (an HMAC secret or an Ed25519 private key) is refused with
    :class:`KeyFileError` when others may read or write it, its group may write it, or a group this
    process is not in may read it (:func:`secret_mode_problem`; 0600, or ``root:<service group>``
    0640 as deploy/README.md sets up, are fine): a key that has been readable by others has to be
    treated as leaked. A public key (``.pub``, 0644) is refused when group or others may write it:
    whoever can write it can replace the key the fleet trusts."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            st = os.fstat(f.fileno())
            mode = st.st_mode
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
    if key.can_sign:
        why = secret_mode_problem(st)
        if why is not None:
            raise KeyFileError(f"{path}: secret key file is {why}; refusing to use it — run `chmod 600 {path}` "
                               f"(or 640 with the service's group) and rotate the key if others could read it")
    elif mode & 0o022:
        raise KeyFileError(f"{path}: public key file is writable by group or others (mode {oct(mode & 0o777)}): "
                           f"anyone who can write it can replace the key the fleet trusts — run `chmod 644 {path}`")
    return key


def save_key(key: FleetKey, path: str | Path, overwrite: bool = False) -> list[Path]:
    """Write a key file (0600) and, for Ed25519, its public ``.pub`` companion (0644)."""
    path = Path(path)
    written = [path]
    pub = path.with_name(path.name + ".pub")
    if not overwrite:
        for p in ([path, pub] if key.alg == "ed25519" else [path]):
            if p.exists():
                raise FileExistsError(f"{p} exists (use --overwrite to replace it)")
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


def as_key(key: FleetKey | bytes | str | Path, kid: str | None) -> FleetKey:
    """A :class:`FleetKey` from a key, a key-file path (:func:`load_key`) or HMAC secret bytes
    (with key id ``kid``, default ``"default"``)."""
    if isinstance(key, FleetKey):
        return key
    if isinstance(key, (str, Path)):
        return load_key(key)
    if isinstance(key, (bytes, bytearray)):
        return FleetKey(alg="hmac-sha256", kid=kid or "default", secret=bytes(key))
    raise TypeError("key must be a FleetKey, a key-file path or HMAC secret bytes")
