"""Verifying signed envelopes (:mod:`edge_agent.envelope`) on the agents: :class:`CommandVerifier`,
the cache that lets the agents of one worker authenticate a command once (:class:`AuthCache`) and
the persisted last sequence numbers that keep replays out across restarts (:class:`SeqStore`).

:meth:`CommandVerifier.verify` checks, in order: size and shape of the envelope → key → signature
→ payload shape → fleet → ranges → time window → replay; it raises only
:class:`~edge_agent.envelope.CommandRejected` (reason in :data:`~edge_agent.envelope.REASONS`)
whatever bytes it is given, and counts every outcome in ``counters``. A command is accepted only
while ``issued - max_skew <= now <= expires`` and only with a ``seq`` above the last accepted one.

:class:`AuthCache` is bounded in entries and bytes. Across restarts, :class:`SeqStore` keeps the
last accepted ``seq`` per kind on disk.
"""

from __future__ import annotations

import json
import math
import threading
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from edge_agent.envelope import (
    ENVELOPE_LIMITS,
    KINDS,
    MAX_ENVELOPE_BYTES,
    MAX_SEQ,
    REASONS,
    SEQ_AHEAD_S,
    CommandRejected,
    open_payload,
    unpack_envelope,
)
from edge_agent.fleetkeys import MAX_KID_LEN, FleetKey, make_keyring
from tclbase.atomic import atomic_write

AUTH_CACHE_BYTES = 4 << 20        # envelope bytes an AuthCache may hold (besides its entry count)


class SeqStore:
    """The highest accepted ``seq`` per kind **and key id**, persisted in one JSON file (the agent's state dir).

    ``{"tclfleet_seq": 2, "last_seq": {"cmd:<kid>": int, "sig:<kid>": int, ...}}``, rewritten
    atomically (temporary file, fsync, rename) whenever one maximum grows. Keeping the maximum per
    key id is what lets a key rotation recover a fleet: an envelope signed with an old (perhaps
    leaked) key can raise only that key's maximum, never the new key's. A version-1 file
    (``{"cmd": int, ...}``, one maximum per kind) is read as a floor for every key id. Verifiers of
    many agents in one worker share one store: a command accepted by 1,000 hosted agents is written
    once. A file that cannot be read is an error naming it (a reset to −1 would re-open every replay).

    Verifiers start from :meth:`initial` — what the file held when this process opened it — not
    from the running maximum: the agents of one worker each accept a command once, and the first
    one to do so must not make it a "replay" for the others."""

    VERSION = 2

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._lock = threading.Lock()
        self.writes = 0
        self.errors = 0
        self._seq: dict[str, int] = {}
        self._legacy: dict[str, int] = {}
        if self.path.exists():
            try:
                doc = json.loads(self.path.read_text(encoding="utf-8"))
                if not isinstance(doc, dict) or doc.get("tclfleet_seq") not in (1, self.VERSION):
                    raise ValueError("field 'tclfleet_seq' missing or not 1 or 2")
                seqs = doc.get("last_seq")
                if not isinstance(seqs, dict) or not all(
                        isinstance(k, str) and type(v) is int and -1 <= v <= MAX_SEQ for k, v in seqs.items()):
                    raise ValueError("field 'last_seq' must map kinds to integers")
            except (OSError, ValueError) as e:   # JSONDecodeError and UnicodeDecodeError are ValueErrors
                raise ValueError(f"{self.path}: unreadable sequence state ({e}); refusing to start "
                                 "without replay protection (move the file away to reset it)") from None
            if doc["tclfleet_seq"] == 1:
                self._legacy = dict(seqs)
            else:
                self._seq = {k: v for k, v in seqs.items() if ":" in k}
                self._legacy = {k: v for k, v in seqs.items() if ":" not in k}
        self._boot = dict(self._seq)

    @staticmethod
    def _key(kind: str, kid: str | None) -> str:
        return f"{kind}:{kid}" if kid is not None else kind

    def initial(self, kind: str, kid: str | None = None) -> int:
        """The highest ``seq`` of ``kind`` signed by ``kid`` accepted before this process started
        (−1 if none; a version-1 file's per-kind value counts for every kid)."""
        return max(self._boot.get(self._key(kind, kid), -1), self._legacy.get(kind, -1))

    def get(self, kind: str, kid: str | None = None) -> int:
        with self._lock:
            return max(self._seq.get(self._key(kind, kid), -1), self._legacy.get(kind, -1))

    def advance(self, kind: str, seq: int, kid: str | None = None) -> None:
        """Raise ``(kind, kid)``'s maximum to ``seq`` and persist it before returning (no-op if not
        higher). An ``OSError`` (a full disk, a read-only state dir) leaves the maximum unchanged
        and propagates: the caller must not act on what it could not record."""
        key = self._key(kind, kid)
        with self._lock:
            if seq <= self._seq.get(key, -1):
                return
            new = dict(self._seq, **{key: int(seq)})
            doc = {"tclfleet_seq": self.VERSION, "last_seq": {**self._legacy, **new}}
            try:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                atomic_write(self.path, (json.dumps(doc, sort_keys=True) + "\n").encode(), 0o600, overwrite=True)
            except OSError:
                self.errors += 1
                raise
            self._seq = new
            self.writes += 1


def check_state_file(state_dir: str | Path, fleet: str) -> Path:
    """The sequence-state file of ``fleet`` in ``state_dir``, checked readable now (``ValueError``
    naming the file otherwise): a worker calls it before it starts any agent, so a torn file
    stops it at once instead of leaving its agents rejecting every command."""
    path = Path(state_dir) / f"{fleet}.lastseq.json"
    SeqStore(path)
    return path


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
        (:data:`~edge_agent.envelope.ENVELOPE_LIMITS`: a command of a fleet of
        :data:`~edge_agent.envelope.MAX_FLEET_AGENTS`, or 1 KiB).
    state_file : path, optional
        Persists the last accepted ``seq`` so a restarted agent still rejects replays.
    seq_store : SeqStore, optional
        The same, shared by the verifiers of one process (one file, one write per new ``seq``
        for all the agents a worker hosts). Either way the new ``seq`` is on disk (atomic
        rename, fsync'ed) before :meth:`verify` returns, so before the command takes effect.
    seq_ahead_s : float
        A ``seq`` is the signer's Unix time in µs (or a small counter); one further than this ahead
        of ``now`` is rejected (``future``), so no single envelope can hold the fleet back for
        longer than this.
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
        Highest accepted sequence number over all key ids (−1 before any); per key id:
        :meth:`last_seq_of`.
    """

    def __init__(self, keyring: FleetKey | Iterable[FleetKey] | Mapping[str, FleetKey], fleet: str,
                 max_skew: float = 5.0, max_ttl: float = 24 * 3600.0, max_bytes: int | None = None,
                 state_file: str | Path | None = None, cache: AuthCache | None = None, kind: str = "cmd",
                 seq_store: SeqStore | None = None, seq_ahead_s: float = SEQ_AHEAD_S) -> None:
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
        self.seq_ahead_s = float(seq_ahead_s)
        # the last accepted seq per key id: a far-future seq signed with one key (leaked, or a
        # signer's clock excursion) cannot lock out another, so rotating the key recovers
        self._last: dict[str, int] = {}
        self.state_file = Path(state_file) if state_file is not None else None
        floor = -1
        if self.state_file is not None and self.state_file.exists():
            text = self.state_file.read_text().strip()
            try:
                doc = json.loads(text)
            except ValueError:
                raise ValueError(f"{self.state_file}: expected a sequence number or a JSON map of them") from None
            if type(doc) is int:          # the old format: one number, a floor for every key
                floor = doc
            elif isinstance(doc, dict) and all(isinstance(k, str) and type(v) is int for k, v in doc.items()):
                self._last.update(doc)
            else:
                raise ValueError(f"{self.state_file}: expected a sequence number or a JSON map of them")
        self.seq_store = seq_store
        for kid in self.keyring:
            start = max(floor, self._last.get(kid, -1),
                        seq_store.initial(kind, kid) if seq_store is not None else -1)
            if start >= 0:
                self._last[kid] = start
        self._lock = threading.Lock()
        self.last_kid: str | None = None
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
            kid = payload.pop("_kid")
            try:
                # on disk before it takes effect: what cannot be recorded is not obeyed
                if self.seq_store is not None:
                    self.seq_store.advance(self.kind, payload["seq"], kid)
                if self.state_file is not None:
                    doc = dict(self._last, **{kid: payload["seq"]})
                    atomic_write(self.state_file, (json.dumps(doc, sort_keys=True) + "\n").encode(), 0o600,
                                 overwrite=True)
            except OSError as e:
                self.counters["state_io"] += 1
                raise CommandRejected("state_io", f"cannot record seq {payload['seq']}: {e.strerror or e}") from None
            self._last[kid] = payload["seq"]
            self.counters["accepted"] += 1
            self.last_kid = kid      # which key of the ring verified it (a rotation is judged by it)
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
        seq, issued, expires, kid = hit["seq"], hit["issued"], hit["expires"], hit["_kid"]
        if issued > now + self.max_skew:
            raise CommandRejected("future", f"issued {issued - now:.3f} s ahead of the local clock")
        if now > expires:
            raise CommandRejected("expired", f"expired {now - expires:.3f} s ago")
        if seq > (now + self.seq_ahead_s) * 1e6:
            raise CommandRejected("future", f"seq {seq} lies more than {self.seq_ahead_s:g} s ahead of the local "
                                            "clock (a signer numbers by Unix µs)")
        last = self._last.get(kid, -1)
        if seq <= last:
            raise CommandRejected("replayed", f"seq {seq} <= last accepted {last} of key {kid!r}")
        return dict(hit)

    @property
    def last_seq(self) -> int:
        return max(self._last.values(), default=-1)

    def last_seq_of(self, kid: str) -> int:
        """Highest sequence number accepted from key ``kid`` (−1 before any)."""
        return self._last.get(kid, -1)

    def _authenticate(self, raw: bytes) -> dict[str, Any]:
        """The checks that depend on the bytes alone (not on the clock or on ``last_seq``)."""
        alg, kid, p, sig = unpack_envelope(raw, self.max_bytes)
        key = self.keyring.get(kid)
        if key is None:
            raise CommandRejected("unknown_key", f"kid {kid[:MAX_KID_LEN]!r} not in keyring")
        if key.alg != alg:
            raise CommandRejected("bad_signature", f"key {kid!r} is {key.alg}, envelope says {alg}")
        if not key.check(p, sig):
            raise CommandRejected("bad_signature", "signature does not verify")
        return {**open_payload(p, self.kind, self.fleet, self.max_ttl), "_kid": kid}
