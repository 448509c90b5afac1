"""Wire protocol of the edge agent: msgpack payloads, one versioned schema per message kind.

Every payload is a msgpack **map** with string keys; ``"k"`` names the kind and ``"v"`` its
schema version. Decoders here are strict — exact key set, exact types (``bool`` is not an
integer), finite numbers within documented ranges, bounded sizes, known version — and raise
:class:`Drop` with a short reason instead of returning anything partial. Receivers count the
reason and discard the frame: a bad frame never crashes an agent and never touches its state.
The schemas are documented field by field in ``edge_agent/PROTOCOL.md``.

Kinds (``k``), version 1:

* ``"g"`` gossip — running sums of ratio consensus (Hadjicostis et al., IEEE TAC 2016) or the
  value of plain Laplacian averaging (eq. (10)), from one agent to its neighbours.
* ``"tm"`` telemetry — switch state, temperature, frequency, power, consensus state, counters.
* ``"hello"`` — an agent announcing itself (its natural cycle and neighbours) on start.
* ``"ctl"`` — emulator/harness control: fault injection and neighbour lists at run time (obeyed
  only as the agent's ``[harness] control`` allows: off by default, open, or harness-signed).

Coordinator commands are signed envelopes verified by ``edge_agent.auth`` (not decoded here).
"""

from __future__ import annotations

import math
from typing import Any

import msgpack

from edge_agent.modes import MODES

from .keys import NAME_RE

VERSION = 1
KIND_GOSSIP, KIND_TELEMETRY, KIND_HELLO, KIND_CTL = "g", "tm", "hello", "ctl"

MAX_GOSSIP_BYTES = 256
MAX_GOSSIP_TOTALS_BYTES = 768   # a gossip frame that also carries the regulation totals' sums
MAX_TOTALS = 48                 # length of that vector (regulation uses 2 grids of 10 + 3)
MAX_TELEMETRY_BYTES = 4096
MAX_HELLO_BYTES = 16384
MAX_CTL_BYTES = 65536
MAX_NEIGHBOURS = 1024
MAX_INT = 2**62
MAX_SUM = 1e15          # running sums of frequencies (Hz · rounds) stay far below this
MAX_FREQ = 1e3          # Hz: covers LED "TCLs" (~1 Hz) and real ones (~3 mHz) with room
TS_MIN, TS_MAX = 0.0, 1e11   # unix seconds (year ~5000); the fleet clock may start anywhere ≥ 0

GOSSIP_RATIO, GOSSIP_LAPLACE = 0, 1

_UNPACK_LIMITS = dict(raw=False, strict_map_key=True, use_list=True,
                      max_str_len=4096, max_bin_len=MAX_CTL_BYTES, max_array_len=4096, max_map_len=256,
                      max_ext_len=0)


class Drop(Exception):
    """A received frame is invalid; ``reason`` is the counter name it is tallied under."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


def _unpack(raw: bytes, limit: int) -> dict:
    if not isinstance(raw, (bytes, bytearray, memoryview)):
        raise Drop("malformed", "payload is not bytes")
    if len(raw) > limit:
        raise Drop("size", f"{len(raw)} > {limit} bytes")
    try:
        obj = msgpack.unpackb(raw, **_UNPACK_LIMITS)
    except Exception as e:  # msgpack raises ValueError, ExtraData, FormatError, StackError, TypeError...
        raise Drop("malformed", type(e).__name__) from None
    if not isinstance(obj, dict):
        raise Drop("schema", "payload is not a map")
    return obj


def _header(obj: dict, kind: str, keys: frozenset[str]) -> None:
    k = obj.get("k")
    if k != kind:
        raise Drop("kind", f"kind {k!r}, expected {kind!r}")
    v = obj.get("v")
    if type(v) is not int:
        raise Drop("schema", "version is not an int")
    if v != VERSION:
        raise Drop("version", f"unknown version {v}")
    if obj.keys() != keys:
        raise Drop("schema", f"keys {sorted(map(str, obj.keys()))}")


def _int(obj: dict, key: str, lo: int = 0, hi: int = MAX_INT) -> int:
    x = obj[key]
    if type(x) is not int:
        raise Drop("schema", f"{key} is not an int")
    if not lo <= x <= hi:
        raise Drop("range", f"{key}={x}")
    return x


def _num(obj: dict, key: str, lo: float, hi: float) -> float:
    x = obj[key]
    if type(x) is int:
        x = float(x)
    elif type(x) is not float:
        raise Drop("schema", f"{key} is not a number")
    if not math.isfinite(x):
        raise Drop("nonfinite", key)
    if not lo <= x <= hi:
        raise Drop("range", f"{key}={x}")
    return x


def _name(obj: dict, key: str) -> str:
    x = obj[key]
    if type(x) is not str or not NAME_RE.match(x):
        raise Drop("schema", f"{key} is not a valid name")
    return x


def _names(x: Any, key: str) -> list[str]:
    if type(x) is not list or len(x) > MAX_NEIGHBOURS:
        raise Drop("schema", f"{key} is not a list of at most {MAX_NEIGHBOURS} names")
    for n in x:
        if type(n) is not str or not NAME_RE.match(n):
            raise Drop("schema", f"{key} holds an invalid name")
    if len(set(x)) != len(x):
        raise Drop("schema", f"{key} has duplicates")
    return list(x)


def _pack(obj: dict) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


# ---------------------------------------------------------------- gossip
_GOSSIP_KEYS = frozenset(("k", "v", "src", "r", "q", "m", "y", "z", "ts"))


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


_name_match = NAME_RE.match
_unpackb = msgpack.unpackb


def decode_gossip(raw: bytes) -> tuple:
    """Validate a gossip frame; returns ``(src, round, seq, mode, y, z, ts, w)`` or raises :class:`Drop`
    (``w`` the totals' running sums, ``None`` when the frame has none).

    The common case — a valid ratio-consensus frame with float sums — is checked inline (the
    receive path's hot spot); anything else takes the field-by-field path, which also names the
    reason. Both accept exactly the same frames (the fast path only returns when every check of
    the slow path would pass; NaN fails every comparison and falls through)."""
    if type(raw) is bytes and len(raw) <= MAX_GOSSIP_BYTES:
        try:
            o = _unpackb(raw, **_UNPACK_LIMITS)
        except Exception as e:
            raise Drop("malformed", type(e).__name__) from None
        if type(o) is dict and o.keys() == _GOSSIP_KEYS:
            v, src, r, q, m, y, z, ts = o["v"], o["src"], o["r"], o["q"], o["m"], o["y"], o["z"], o["ts"]
            if (o["k"] == KIND_GOSSIP and type(v) is int and v == VERSION and type(src) is str and _name_match(src)
                    and type(r) is int and 0 <= r <= MAX_INT and type(q) is int and 0 <= q <= MAX_INT
                    and type(m) is int and m == GOSSIP_RATIO and type(y) is float and 0.0 <= y <= MAX_SUM
                    and type(z) is float and 0.0 <= z <= MAX_SUM and type(ts) is float and TS_MIN <= ts <= TS_MAX):
                return src, r, q, m, y, z, ts, None
    return _decode_gossip_checked(raw)


_GOSSIP_W_KEYS = _GOSSIP_KEYS | {"w"}


def _decode_gossip_checked(raw: bytes) -> tuple:
    o = _unpack(raw, MAX_GOSSIP_TOTALS_BYTES)
    w = None
    if "w" in o:
        _header(o, KIND_GOSSIP, _GOSSIP_W_KEYS)
        w = o["w"]
        if type(w) is not list or not 1 <= len(w) <= MAX_TOTALS:
            raise Drop("schema", f"w must be a list of 1..{MAX_TOTALS} numbers")
        for x in w:
            if type(x) is not float or not -MAX_SUM <= x <= MAX_SUM:
                raise Drop("range", "w")
        if o.get("m") != GOSSIP_RATIO:
            raise Drop("schema", "w only in ratio mode")
    else:
        if len(raw) > MAX_GOSSIP_BYTES:
            raise Drop("size", f"{len(raw)} > {MAX_GOSSIP_BYTES} bytes without totals")
        _header(o, KIND_GOSSIP, _GOSSIP_KEYS)
    src = _name(o, "src")
    r = _int(o, "r")
    q = _int(o, "q")
    m = _int(o, "m", 0, 1)
    if m == GOSSIP_RATIO:
        y = _num(o, "y", 0.0, MAX_SUM)
        z = _num(o, "z", 0.0, MAX_SUM)
    else:
        y = _num(o, "y", 0.0, MAX_FREQ)
        z = _num(o, "z", 1.0, 1.0)
    ts = _num(o, "ts", TS_MIN, TS_MAX)
    return src, r, q, m, y, z, ts, w


# ---------------------------------------------------------------- telemetry
_TM_KEYS = frozenset(("k", "v", "src", "ts", "t", "s", "T", "f", "fnat", "P", "mode", "alpha", "slot", "guard",
                      "ovr", "cons", "cnt", "duty", "dnat", "Prated", "lock", "offer", "E"))
_TM_CONS_KEYS = frozenset(("y", "z", "r", "D", "est"))


def encode_telemetry(d: dict) -> bytes:
    """Telemetry v1 from a dict holding the fields of :data:`_TM_KEYS` except ``k``/``v``."""
    return _pack({"k": KIND_TELEMETRY, "v": VERSION, **d})


def decode_telemetry(raw: bytes) -> dict:
    """Validate a telemetry frame (for the coordinator and the harness); returns the map."""
    o = _unpack(raw, MAX_TELEMETRY_BYTES)
    _header(o, KIND_TELEMETRY, _TM_KEYS)
    _name(o, "src")
    _num(o, "ts", TS_MIN, TS_MAX)
    _num(o, "t", -1e12, 1e12)
    _int(o, "s", 0, 1)
    _num(o, "T", -100.0, 200.0)
    _num(o, "f", 0.0, MAX_FREQ)
    _num(o, "fnat", 0.0, MAX_FREQ)
    _num(o, "P", 0.0, 1e4)
    if o["mode"] not in MODES:
        raise Drop("range", "mode")
    _num(o, "alpha", -1e3, 1e3)
    _int(o, "slot", -MAX_INT, MAX_INT)
    _int(o, "guard", -1, 1)
    _int(o, "ovr")
    _num(o, "duty", 0.0, 1.0)
    _num(o, "dnat", 0.0, 1.0)
    _num(o, "Prated", 0.0, 1e4)
    _int(o, "lock")
    _num(o, "E", 0.0, MAX_SUM)
    off = o["offer"]
    if type(off) is not list or len(off) != 2 or any(type(x) is not float or not -1.0 <= x <= MAX_SUM for x in off):
        raise Drop("schema", "offer")
    c = o["cons"]
    if type(c) is not dict or c.keys() != _TM_CONS_KEYS:
        raise Drop("schema", "cons")
    for key in ("y", "z", "est"):
        _num(c, key, -MAX_SUM, MAX_SUM)
    _int(c, "r")
    _int(c, "D", 0, MAX_NEIGHBOURS)
    cnt = o["cnt"]
    if type(cnt) is not dict or len(cnt) > 128:
        raise Drop("schema", "cnt")
    for key in cnt:
        if type(key) is not str or len(key) > 64:
            raise Drop("schema", "cnt key")
        _int(cnt, key)
    return o


# ---------------------------------------------------------------- hello
_HELLO_KEYS = frozenset(("k", "v", "src", "ts", "fnat", "d", "P", "nbrs", "ver"))


def encode_hello(src: str, ts: float, fnat: float, d: float, P: float, nbrs: list[str], ver: str) -> bytes:
    return _pack({"k": KIND_HELLO, "v": VERSION, "src": src, "ts": float(ts), "fnat": float(fnat), "d": float(d),
                  "P": float(P), "nbrs": list(nbrs), "ver": ver})


def decode_hello(raw: bytes) -> dict:
    o = _unpack(raw, MAX_HELLO_BYTES)
    _header(o, KIND_HELLO, _HELLO_KEYS)
    _name(o, "src")
    _num(o, "ts", TS_MIN, TS_MAX)
    _num(o, "fnat", 0.0, MAX_FREQ)
    _num(o, "d", 0.0, 1.0)
    _num(o, "P", 0.0, 1e4)
    _names(o["nbrs"], "nbrs")
    if type(o["ver"]) is not str or len(o["ver"]) > 32:
        raise Drop("schema", "ver")
    return o


# ---------------------------------------------------------------- ctl
CTL_OPS = ("faults", "neighbours")
_CTL_KEYS = {"faults": frozenset(("k", "v", "op", "seq", "faults")),
             "neighbours": frozenset(("k", "v", "op", "seq", "nbrs"))}


def encode_ctl(op: str, seq: int, **fields: Any) -> bytes:
    """Ctl v1: ``op = "faults"`` with ``faults`` (a fault spec map, see ``faults.py``), or
    ``op = "neighbours"`` with ``nbrs`` (list of agent names)."""
    return _pack({"k": KIND_CTL, "v": VERSION, "op": op, "seq": int(seq), **fields})


def decode_ctl(raw: bytes) -> dict:
    """Validate the envelope of a ctl frame; the fault spec itself is checked by ``FaultSpec.from_dict``."""
    o = _unpack(raw, MAX_CTL_BYTES)
    op = o.get("op")
    if op not in CTL_OPS:
        if o.get("k") == KIND_CTL and o.get("v") == VERSION:
            raise Drop("schema", f"unknown op {op!r}")
        _header(o, KIND_CTL, frozenset())
    _header(o, KIND_CTL, _CTL_KEYS[op])
    _int(o, "seq")
    if op == "neighbours":
        _names(o["nbrs"], "nbrs")
    elif type(o["faults"]) is not dict:
        raise Drop("schema", "faults is not a map")
    return o
