"""Records, the one format every writer of the store takes, and the rows they become.

A record is ``(kind, map)`` (the coordinator's sink format; kinds :data:`RECORD_KINDS`).
:func:`record_rows` turns one into the rows it is stored as, or refuses it with :class:`BadFrame`.

Telemetry has one validator, :func:`edge_agent.wire.decode_telemetry`: a frame is stored only as it
accepts it (a decoded map is re-encoded and checked again).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from typing import Any

import msgpack

from edge_agent import wire

from .store_schema import (
    FRAME_FIELDS_IN_COLUMNS,
    INSERT_COMMAND,
    INSERT_EVENT,
    INSERT_P_AGG,
    INSERT_TELEMETRY,
    UPSERT_META,
)

MEMBERSHIP_EVENTS = ("join", "leave", "fault", "slot", "recover")
RECORD_KINDS = ("telemetry", "sample", "command", "signal", "membership", "event", "meta")


class BadFrame(ValueError):
    """A record was refused; ``reason`` is the drop counter it is tallied under (for telemetry, the
    reason :func:`edge_agent.wire.decode_telemetry` gave)."""

    def __init__(self, reason: str, detail: str = "") -> None:
        self.reason, self.detail = reason, detail
        super().__init__(f"{reason}: {detail}" if detail else reason)


def validate_telemetry(frame: Any) -> dict[str, Any]:
    """``frame`` (msgpack bytes, or a map) as :func:`edge_agent.wire.decode_telemetry` accepts it;
    raises :class:`BadFrame` with the wire's drop reason."""
    if not isinstance(frame, (bytes, bytearray, memoryview)):
        try:
            frame = msgpack.packb(frame, use_bin_type=True)
        except (TypeError, ValueError, OverflowError) as e:
            raise BadFrame("malformed", type(e).__name__) from None
    try:
        return wire.decode_telemetry(bytes(frame))
    except wire.Drop as e:
        raise BadFrame(e.reason, str(e)) from None


def _num(rec: Mapping[str, Any], key: str, required: bool = False) -> float | None:
    """``rec[key]`` as a finite float (None when absent, or not finite and not required)."""
    v = rec.get(key)
    if v is None:
        if required:
            raise BadFrame("schema", f"missing {key}")
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        try:
            v = float(v)          # numpy scalars
        except (TypeError, ValueError):
            raise BadFrame("type", f"{key} is {type(v).__name__}") from None
    v = float(v)
    if not math.isfinite(v):
        if required:
            raise BadFrame("range", f"{key} is not finite")
        return None
    return v


def _int(rec: Mapping[str, Any], key: str) -> int | None:
    v = rec.get(key)
    if v is None:
        return None
    try:
        if isinstance(v, bool) or int(v) != v:
            raise ValueError
    except (TypeError, ValueError, OverflowError):
        raise BadFrame("type", f"{key} is not an integer") from None
    return int(v)


def to_json(obj: Any) -> str:
    """``obj`` as JSON text, numpy values and bytes included (:func:`json_default`)."""
    return json.dumps(obj, default=json_default)


def record_rows(run_id: int, kind: str, rec: Mapping[str, Any]) -> list[tuple[str, tuple]]:
    """The rows one record becomes (see :data:`RECORD_KINDS`); raises :class:`BadFrame`."""
    if kind == "telemetry":
        tm = validate_telemetry(rec.get("frame"))
        cons = tm["cons"]
        extra = {k: v for k, v in tm.items() if k not in FRAME_FIELDS_IN_COLUMNS}
        extra["cons"] = {k: v for k, v in cons.items() if k not in ("r", "D")}
        return [(INSERT_TELEMETRY, (run_id, _num(rec, "ts"), tm["src"], tm["t"], tm["ts"], tm["s"], tm["T"], tm["f"],
                                    tm["fnat"], tm["P"], tm["mode"], tm["alpha"], tm["slot"], tm["guard"], tm["ovr"],
                                    cons["r"], cons["D"], tm["E"], tm["duty"], tm["lock"], json.dumps(tm["cnt"]),
                                    to_json(extra)))]
    if kind == "sample":
        ts, t = _num(rec, "ts"), _num(rec, "t")
        if ts is None and t is None:
            raise BadFrame("schema", "a sample needs ts or t")
        return [(INSERT_P_AGG, (run_id, ts, t, _num(rec, "p_agg", required=True), _int(rec, "n_live"),
                                _int(rec, "n_reporting"), _num(rec, "alpha"), _num(rec, "p_ref")))]
    if kind == "command":
        detail = {k: v for k, v in rec.items() if k not in ("ts", "t", "seq", "alpha", "mode", "n", "p_norm_target",
                                                             "expires", "envelope")}
        env = rec.get("envelope")
        return [(INSERT_COMMAND, (run_id, _num(rec, "ts"), _num(rec, "t"), _int(rec, "seq"),
                                  _num(rec, "alpha", required=True), rec.get("mode"), _int(rec, "n"),
                                  _num(rec, "p_norm_target"), _num(rec, "expires"),
                                  None if env is None else bytes(env), to_json(detail)))]
    if kind == "signal":     # the regulation signal frame the coordinator signed (or the observer verified)
        return [(INSERT_EVENT, (run_id, _num(rec, "ts"), "signal", None,
                                to_json({k: v for k, v in rec.items() if k != "ts"})))]
    if kind == "membership":
        ev = rec.get("event")
        if ev not in MEMBERSHIP_EVENTS or not isinstance(rec.get("agent"), str):
            raise BadFrame("schema", "membership needs an agent and an event in " + "/".join(MEMBERSHIP_EVENTS))
        detail = {k: v for k, v in rec.items() if k not in ("ts", "agent", "event") and v not in (None, "")}
        return [(INSERT_EVENT, (run_id, _num(rec, "ts"), ev, rec["agent"], to_json(detail)))]
    if kind == "event":
        if not isinstance(rec.get("kind"), str):
            raise BadFrame("schema", "an event needs a kind")
        return [(INSERT_EVENT, (run_id, _num(rec, "ts"), rec["kind"], rec.get("agent"),
                                to_json(rec.get("detail", {}))))]
    if kind == "meta":
        if not isinstance(rec.get("key"), str):
            raise BadFrame("schema", "meta needs a key")
        return [(UPSERT_META, (run_id, rec["key"], to_json(rec.get("value"))))]
    raise BadFrame("unknown_kind", repr(kind)[:40])


def record_nbytes(kind: str, rec: Mapping[str, Any]) -> int:
    """What a queued record costs against a write-behind queue's byte bound (an estimate)."""
    if kind == "telemetry":
        fr = rec["frame"]
        return len(fr) if isinstance(fr, (bytes, bytearray, memoryview)) else 400 + 32 * len(fr.get("cnt", ()))
    return 100 + 32 * len(rec) + 32 * len(rec.get("detail", ()))


def json_default(o: Any) -> Any:
    """``json.dumps(default=...)`` for what the records carry: numpy scalars and arrays, bytes (hex), else str."""
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (bytes, bytearray)):
        return o.hex()
    return str(o)
