"""Wire protocol of the edge agent: msgpack payloads, one versioned schema per message kind.

Every payload is a msgpack **map** with string keys; ``"k"`` names the kind and ``"v"`` its
schema version. The schemas are declared once, as msgspec Structs, in
:mod:`tclbase.schema.frames` (types, ranges, sizes; ``edge_agent/PROTOCOL.md`` shows them field
by field). Decoding is strict — exact key set, exact types (``bool`` is not an integer), finite
numbers within range, bounded sizes, known version — and a bad frame raises :class:`Drop` with a
short reason instead of returning anything partial. Receivers count the reason and discard the
frame: a bad frame never crashes an agent and never touches its state.

Kinds (``k``), version 1:

* ``"g"`` gossip — running sums of ratio consensus (Hadjicostis et al., IEEE TAC 2016) or the
  value of plain Laplacian averaging (eq. (10)), from one agent to its neighbours.
* ``"tm"`` telemetry — switch state, temperature, frequency, power, consensus state, counters.
* ``"hello"`` — an agent announcing itself (its natural cycle and neighbours) on start.
* ``"gb"`` gossip batch — the gossip frames of the agents of one host (host transport).
* ``"roster"`` — the agents one host carries (host transport membership).
* ``"ctl"`` — emulator/harness control: fault injection and neighbour lists at run time (obeyed
  only as the agent's ``[harness] control`` allows: off by default, open, or harness-signed).

Coordinator commands are signed envelopes, verified by the agent (declared in the same module).
"""

from __future__ import annotations

from typing import Any

import msgpack
from msgspec import UNSET

from tclbase.schema import SchemaError, decode_msgpack, to_plain
from tclbase.schema.frames import (
    GOSSIP_LAPLACE,
    GOSSIP_RATIO,
    MAX_BATCH_BYTES,
    MAX_CTL_BYTES,
    MAX_GOSSIP_BYTES,
    MAX_GOSSIP_TOTALS_BYTES,
    MAX_HELLO_BYTES,
    MAX_ROSTER_BYTES,
    MAX_TELEMETRY_BYTES,
    MAX_TOTALS,
    VERSION,
    Ctl,
    Gossip,
    GossipBatch,
    Hello,
    Roster,
    Telemetry,
)
from tclbase.schema.types import MAX_FREQ, MAX_INT, MAX_NEIGHBOURS, MAX_SUM, TS_MAX, TS_MIN

KIND_GOSSIP, KIND_TELEMETRY, KIND_HELLO, KIND_CTL = "g", "tm", "hello", "ctl"
KIND_BATCH, KIND_ROSTER = "gb", "roster"
CTL_OPS = ("faults", "neighbours")

__all__ = ["Drop", "VERSION", "GOSSIP_RATIO", "GOSSIP_LAPLACE", "MAX_GOSSIP_BYTES", "MAX_GOSSIP_TOTALS_BYTES",
           "MAX_TOTALS", "MAX_TELEMETRY_BYTES", "MAX_HELLO_BYTES", "MAX_CTL_BYTES", "MAX_NEIGHBOURS", "MAX_INT",
           "MAX_SUM", "MAX_FREQ", "TS_MIN", "TS_MAX", "encode_gossip", "decode_gossip", "encode_telemetry",
           "decode_telemetry", "encode_hello", "decode_hello", "encode_ctl", "decode_ctl", "encode_batch", "decode_batch",
           "encode_roster", "decode_roster"]


class Drop(Exception):
    """A received frame is invalid; ``reason`` is the counter name it is tallied under, ``path``
    the field at fault."""

    def __init__(self, reason: str, detail: str = "", path: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason, self.path = reason, path


def _decode(raw: Any, type_: Any, limit: int, kind: str) -> Any:
    try:
        return decode_msgpack(raw, type_, limit, kind)
    except SchemaError as e:
        raise Drop(e.reason, str(e), e.path) from None


def _pack(obj: dict) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


# ---------------------------------------------------------------- gossip
def encode_gossip(src: str, round_: int, seq: int, mode: int, y: float, z: float, ts: float,
                  w: list[float] | None = None) -> bytes:
    """Gossip v1. Ratio mode (``m = 0``): ``y``, ``z`` are the sender's running sums σ, τ.
    Laplace mode (``m = 1``): ``y`` is the sender's current frequency, ``z = 1``. Optional ``w``
    (ratio mode only): running sums of the regulation totals, sharing ``z`` (key ``"w"``)."""
    o = {"k": KIND_GOSSIP, "v": VERSION, "src": src, "r": round_, "q": seq, "m": mode,
         "y": float(y), "z": float(z), "ts": float(ts)}
    if w is not None:
        o["w"] = [float(x) for x in w]
    return _pack(o)


def decode_gossip(raw: bytes) -> tuple:
    """Validate a gossip frame (:class:`tclbase.schema.frames.Gossip`); returns
    ``(src, round, seq, mode, y, z, ts, w)`` (``w`` the totals' running sums, ``None`` when the
    frame has none) or raises :class:`Drop`. A frame without totals is at most
    :data:`MAX_GOSSIP_BYTES`; with them, :data:`MAX_GOSSIP_TOTALS_BYTES`."""
    g = _decode(raw, Gossip, MAX_GOSSIP_TOTALS_BYTES, "gossip")
    w = g.w
    if w is UNSET:
        if len(raw) > MAX_GOSSIP_BYTES:
            raise Drop("size", f"{len(raw)} > {MAX_GOSSIP_BYTES} bytes without totals")
        w = None
    return g.src, g.r, g.q, g.m, float(g.y), float(g.z), float(g.ts), w


# ---------------------------------------------------------------- host transport
def encode_batch(host: str, frames: list[tuple[str, bytes]]) -> bytes:
    """Gossip batch v1: ``frames`` are ``(sender id, gossip v1 frame)`` pairs (at most
    :data:`tclbase.schema.frames.MAX_BATCH_FRAMES`)."""
    return _pack({"k": KIND_BATCH, "v": VERSION, "host": host, "f": [[a, g] for a, g in frames]})


def decode_batch(raw: bytes) -> tuple[str, list[tuple[str, bytes]]]:
    """Validate a gossip batch (:class:`tclbase.schema.frames.GossipBatch`); returns
    ``(host, [(sender, frame bytes), ...])`` or raises :class:`Drop`. The inner frames are left
    encoded: a receiver decodes (:func:`decode_gossip`) only those its agents listen to."""
    b = _decode(raw, GossipBatch, MAX_BATCH_BYTES, "gossip batch")
    return b.host, b.f


def encode_roster(host: str, ids: list[str], n: int, grant: bytes | None = None) -> bytes:
    o = {"k": KIND_ROSTER, "v": VERSION, "host": host, "ids": list(ids), "n": int(n)}
    if grant is not None:
        o["grant"] = bytes(grant)
    return _pack(o)


def decode_roster(raw: bytes) -> tuple[str, list[str], int, bytes | None]:
    """Validate a roster (:class:`tclbase.schema.frames.Roster`); returns ``(host, ids, n,
    grant)`` (``grant`` None when the roster carries none)."""
    r = _decode(raw, Roster, MAX_ROSTER_BYTES, "roster")
    return r.host, list(r.ids), r.n, (None if r.grant is UNSET else bytes(r.grant))


# ---------------------------------------------------------------- telemetry
def encode_telemetry(d: dict) -> bytes:
    """Telemetry v1 from a dict holding the fields of :class:`~tclbase.schema.frames.Telemetry`."""
    return _pack({"k": KIND_TELEMETRY, "v": VERSION, **d})


def decode_telemetry(raw: bytes) -> dict:
    """Validate a telemetry frame (for the coordinator and the harness); returns it as a map
    (numbers as sent, ``offer`` as a list)."""
    return to_plain(_decode(raw, Telemetry, MAX_TELEMETRY_BYTES, "telemetry"))


# ---------------------------------------------------------------- hello
def encode_hello(src: str, ts: float, fnat: float, d: float, P: float, nbrs: list[str], ver: str) -> bytes:
    return _pack({"k": KIND_HELLO, "v": VERSION, "src": src, "ts": float(ts), "fnat": float(fnat), "d": float(d),
                  "P": float(P), "nbrs": list(nbrs), "ver": ver})


def decode_hello(raw: bytes) -> dict:
    return to_plain(_decode(raw, Hello, MAX_HELLO_BYTES, "hello"))


# ---------------------------------------------------------------- ctl
def encode_ctl(op: str, seq: int, **fields: Any) -> bytes:
    """Ctl v1: ``op = "faults"`` with ``faults`` (a fault spec map, see ``faults.py``), or
    ``op = "neighbours"`` with ``nbrs`` (list of agent names). Raises ``ValueError`` for a frame
    larger than the agents accept (``MAX_CTL_BYTES``): they would drop it as ``size``."""
    raw = _pack({"k": KIND_CTL, "v": VERSION, "op": op, "seq": int(seq), **fields})
    if len(raw) > MAX_CTL_BYTES:
        raise ValueError(f"ctl frame op={op!r} is {len(raw)} B, above the {MAX_CTL_BYTES} B agents accept "
                         "(they would drop it as 'size')")
    return raw


def decode_ctl(raw: bytes) -> dict:
    """Validate a ctl frame, fault spec included; returns ``{"k", "v", "op", "seq", ...}`` where
    ``faults`` is the validated :class:`tclbase.schema.faults.FaultsTable` (for
    ``FaultSpec.from_dict``) and ``nbrs`` a list of names."""
    o = _decode(raw, Ctl, MAX_CTL_BYTES, "ctl")
    out = {"k": KIND_CTL, "v": o.v, "op": o.op, "seq": o.seq}
    if o.op == "faults":
        out["faults"] = o.faults
    elif o.op == "byzantine":
        out["attack"] = o.attack
    else:
        out["nbrs"] = list(o.nbrs)
    return out
