"""Operator requests: the one way into the coordinator's control API from outside its process.

A request is a signed envelope of :mod:`edge_agent.envelope` with ``kind = "req"`` and the body
:class:`tclbase.schema.frames.RequestBody` (``op`` = ``mode`` | ``alpha`` | ``regulate``), signed
by an **operator key** (Ed25519, ``tclfleet keys new``) whose public half the coordinator was given
(``--operator-key FILE`` or ``[coordinator] operators``). It arrives as the payload of a Zenoh query
on ``tclfleet/<fleet>/coord/request`` (:func:`tclbase.keyexpr.coord_request`), and the reply is a
plain :class:`~tclbase.schema.frames.Reply` frame: ``ok`` with the request's ``seq``, or the
reason it was refused.

Why requests and not a second signer: the gateway that turns MQTT commands into requests
(:mod:`tclfleet.gateway`) holds an operator key, never the fleet's command key. Only the
coordinator signs what agents obey, so it stays the single writer of ``cmd/state`` and of its
sequence, and an operator request can do nothing the coordinator's own control API
(:meth:`coordinator.service.Coordinator.set_mode`) would not do. Agents verify only kind ``cmd``
and ``sig`` envelopes from the fleet key: a request put on a command key is rejected there.

Checks, in order: size → envelope shape (``unsigned``, ``malformed``) → the key id is a trusted
operator (``unknown_key``) → signature, payload, fleet, ranges, time window, replay (the
verifier's reasons; each operator key has its own ``last_seq``, kept in a file next to the
coordinator's sequence file when it has one, so a captured request stays refused across a
restart) → what the request asks is possible here (``no_regulator``: regulation without a
regulation signal). Every outcome is counted in the coordinator's counters (``req_accepted``,
``req_rejected_<reason>``), logged, and recorded as an ``operator_request`` event in the
coordinator's history (its store's ``events`` table).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import msgpack

from edge_agent.envelope import ENVELOPE_LIMITS, CommandRejected, unpack_envelope
from edge_agent.fleetkeys import FleetKey
from edge_agent.verifier import CommandVerifier
from tclbase.schema.frames import MAX_REPLY_BYTES, VERSION

__all__ = ["OperatorRequests", "REQUEST_MAX_TTL_S", "Refused", "load_operator_keys", "reply_frame"]

log = logging.getLogger("coordinator.requests")

REQUEST_MAX_TTL_S = 300.0      # a request is an instruction for now: a long-lived one is suspicious
REQUEST_MAX_SKEW_S = 5.0       # issued at most this far in the coordinator's future


class Refused(Exception):
    """A verified request that this coordinator cannot carry out (``reason``: ``no_regulator``)."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(detail)
        self.reason, self.detail = reason, detail


def reply_frame(ok: bool, seq: int, reason: str = "", detail: str = "") -> bytes:
    """A :class:`~tclbase.schema.frames.Reply` frame, bounded to its declared sizes."""
    frame = {"v": VERSION, "k": "rep", "ok": bool(ok), "seq": int(seq), "reason": reason[:64], "detail": detail[:512]}
    raw = msgpack.packb(frame, use_bin_type=True)
    assert len(raw) <= MAX_REPLY_BYTES
    return raw


class OperatorRequests:
    """Verifies operator requests and applies them through a coordinator's control API.

    Parameters
    ----------
    coord : coordinator.service.Coordinator
        Whose ``set_mode``, ``mode``, ``regulator`` and ``count`` the requests use.
    operators : iterable of FleetKey
        The trusted operator keys (public halves suffice); at least one, Ed25519, distinct kids.
    state_dir_prefix : str, optional
        Path prefix of the per-operator ``last_seq`` files (``<prefix>.req-<fingerprint>``); the
        coordinator passes its ``seq_file``. Without it, replay protection lasts the process.
    """

    def __init__(self, coord: Any, operators: Iterable[FleetKey], state_dir_prefix: str | None = None) -> None:
        self.coord = coord
        self.verifiers: dict[str, CommandVerifier] = {}
        for key in operators:
            if key.alg != "ed25519":
                raise ValueError(f"operator key {key.kid!r} is {key.alg}: operator keys must be Ed25519 "
                                 "(the coordinator holds only their public halves)")
            if key.kid in self.verifiers:
                raise ValueError(f"two operator keys share the kid {key.kid!r}")
            pub = key.public_only()
            state = None if state_dir_prefix is None else f"{state_dir_prefix}.req-{pub.fingerprint()}"
            self.verifiers[key.kid] = CommandVerifier(pub, coord.cfg.fleet, max_skew=REQUEST_MAX_SKEW_S,
                                                      max_ttl=REQUEST_MAX_TTL_S, state_file=state, kind="req")
        if not self.verifiers:
            raise ValueError("no operator keys given")

    # ------------------------------------------------------------------ Zenoh side
    def declare(self, session: Any) -> Any:
        """Serve the request queryable on ``session``; returns the declaration.

        The callback runs on its own thread (``indirect=True``): a verification persists the new
        ``seq`` (fsync) before the request takes effect, which must not stall Zenoh's receive
        threads."""
        import zenoh

        from tclbase import keyexpr

        key = keyexpr.coord_request(self.coord.cfg.fleet)

        def on_query(query: Any) -> None:
            try:
                raw = query.payload.to_bytes() if query.payload is not None else b""
                query.reply(key, self.handle(raw))
            except Exception:  # a reply that cannot be sent (querier gone) must not kill the thread
                self.coord.count("req_reply_errors")
                log.exception("operator request: reply failed")

        return session.declare_queryable(key, zenoh.handlers.Callback(on_query))

    # ------------------------------------------------------------------ checking and applying
    def handle(self, raw: bytes, now: float | None = None) -> bytes:
        """Judge one request and apply it; returns the reply frame (never raises on bad input)."""
        now = time.time() if now is None else now
        seq, kid, body = -1, None, None
        try:
            if len(raw) > ENVELOPE_LIMITS["req"]:
                raise CommandRejected("malformed", f"request of {len(raw)} bytes exceeds {ENVELOPE_LIMITS['req']}")
            _alg, kid, _p, _sig = unpack_envelope(raw, ENVELOPE_LIMITS["req"])
            verifier = self.verifiers.get(kid)
            if verifier is None:
                raise CommandRejected("unknown_key", f"kid {kid[:64]!r} is not a trusted operator key")
            payload = verifier.verify(raw, now)
            seq, body = payload["seq"], payload["body"]
            self._apply(body)
        except (CommandRejected, Refused) as e:
            self.coord.count("req_rejected_" + e.reason)
            log.warning("operator request refused (%s): %s", e.reason, e.detail)
            self._record(now, False, seq, kid, body, e.reason, e.detail)
            return reply_frame(False, seq, e.reason, e.detail)
        self.coord.count("req_accepted")
        log.info("operator request %s accepted: %s", seq, body)
        self._record(now, True, seq, kid, body, "", "")
        return reply_frame(True, seq)

    def _record(self, ts: float, ok: bool, seq: int, kid: str | None, body: dict | None, reason: str,
                detail: str) -> None:
        """An ``operator_request`` event in the coordinator's history (its store's ``events``): the
        audit trail of who asked for what, accepted or not (the kid of a refused request is what
        the envelope claimed, not proven)."""
        self.coord._emit("event", {"ts": ts, "kind": "operator_request", "agent": None,
                                   "detail": {"ok": ok, "seq": seq, "kid": None if kid is None else kid[:64],
                                              "body": body, "reason": reason, "detail": detail[:200]}})

    def _apply(self, body: dict[str, Any]) -> None:
        """Turn a verified body into one call of the control API (raises :class:`Refused`)."""
        coord, op = self.coord, body["op"]
        if op == "mode":
            if body["mode"] == "regulate" and coord.regulator is None:
                raise Refused("no_regulator", "this coordinator has no regulation signal (--regulate)")
            coord.set_mode(body["mode"], body.get("alpha"))
        elif op == "alpha":
            alpha = body["alpha"]
            # α alone keeps the mode the coordinator is in; -1 hands α back to its policy
            coord.set_mode(coord.mode, None if alpha < 0 else float(alpha))
        elif op == "regulate":
            if coord.regulator is None:
                raise Refused("no_regulator", "this coordinator has no regulation signal (--regulate)")
            coord.set_mode("regulate" if body["on"] else "desync", None)
        else:  # pragma: no cover - the declaration admits no other op
            raise Refused("malformed", f"unknown op {op!r}")


def load_operator_keys(paths: Iterable[str | Path], fleet_key: FleetKey | None = None) -> list[FleetKey]:
    """Operator public keys from files (``.pub`` of ``tclfleet keys new``; a private key file is
    reduced to its public half). Refuses HMAC keys and the fleet's own command key: an operator
    holding the key agents obey could bypass the coordinator.

    Raises
    ------
    ValueError
        Naming the file.
    """
    from edge_agent.fleetkeys import KeyFileError, load_key

    out = []
    for p in paths:
        try:
            key = load_key(p)
        except (KeyFileError, OSError) as e:
            raise ValueError(f"operator key {p}: {e}") from None
        if key.alg != "ed25519":
            raise ValueError(f"operator key {p}: must be Ed25519 (`tclfleet keys new`), not {key.alg}")
        if fleet_key is not None and fleet_key.alg == "ed25519" and key.fingerprint() == fleet_key.fingerprint():
            raise ValueError(f"operator key {p} is the fleet's command key: give operators their own key")
        out.append(key.public_only())
    return out



def ask(session: Any, fleet: str, raw: bytes, timeout: float = 5.0) -> dict[str, Any] | None:
    """Send one signed request to the coordinator of ``fleet`` and return its reply
    (``{"ok", "seq", "reason", "detail"}``), or ``None`` when no coordinator answered in ``timeout``
    s or the answer was not a valid reply frame (so a caller can say "no reply" and count it)."""
    from tclbase import keyexpr
    from tclbase.schema import SchemaError, decode_msgpack
    from tclbase.schema.frames import Reply

    try:
        replies = session.get(keyexpr.coord_request(fleet), payload=raw, timeout=timeout)
        for reply in replies:
            if reply.ok is None:
                continue
            try:
                rep = decode_msgpack(reply.ok.payload.to_bytes(), Reply, MAX_REPLY_BYTES, "reply")
            except SchemaError:
                continue
            return {"ok": rep.ok, "seq": rep.seq, "reason": rep.reason, "detail": rep.detail}
    except Exception:  # a closed or failing session is "no reply", never a crash of the caller
        log.exception("operator request: query failed")
    return None
