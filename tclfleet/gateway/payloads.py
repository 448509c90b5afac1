"""The gateway's pure mapping between tclfleet frames and MQTT payloads (topics:
:class:`tclfleet.gateway.ha.Topics`, under ``<base>/<fleet>/``).

**State**: per agent a JSON state ``{hvac, mode, T, Ts, action, P}`` from its telemetry frame
(temperatures rounded to 0.1 °C, power to 0.01 kW, so that noise does not count as a change); for
the fleet ``{live, reporting, p_agg, cap_up, cap_down, mode, alpha}`` (``mode``/``alpha``: what
most live agents report running; ``cap_*``: the median capacity the agents offer,
:meth:`coordinator.regulate.LiveRegulator.offer`; ``null`` while unknown).

**Commands**: ``set/mode``, ``set/alpha``, ``set/regulate`` (payloads declared in
:mod:`tclbase.schema.gateway`) become operator request bodies (:mod:`coordinator.requests`); a
malformed payload raises ``ValueError`` naming the field.
"""

from __future__ import annotations

import json
import math
import statistics
from collections import Counter
from typing import Any

from . import ha


def json_bytes(obj: Any) -> bytes:
    """``obj`` as compact, key-sorted JSON (equal states give equal payloads)."""
    return json.dumps(obj, separators=(",", ":"), sort_keys=True, allow_nan=False).encode()


def _r(x: float, nd: int) -> float:
    return round(float(x), nd)


def agent_state(tm: dict) -> dict[str, Any]:
    """The JSON state of one agent from its telemetry frame."""
    st = {"hvac": ha.hvac_mode(tm["mode"]), "mode": tm["mode"], "T": _r(tm["T"], 1),
          "action": "cooling" if tm["s"] == 1 else "idle", "P": _r(tm["P"], 2)}
    if "Ts" in tm:
        st["Ts"] = _r(tm["Ts"], 1)
    return st


def fleet_state(sample: dict[str, Any], frames: list[dict]) -> dict[str, Any]:
    """The fleet sensors' JSON state from the intake's P_agg ``sample`` and live agents' latest
    telemetry ``frames``."""
    from coordinator.regulate import LiveRegulator

    offer = LiveRegulator.offer([list(tm["offer"]) for tm in frames])
    modes = Counter(tm["mode"] for tm in frames)
    mode = modes.most_common(1)[0][0] if modes else None
    alphas = [tm["alpha"] for tm in frames if tm["mode"] == mode]
    return {"live": sample["n_live"], "reporting": sample["n_reporting"], "p_agg": _r(sample["p_agg"], 2),
            "cap_up": None if offer is None else _r(offer[0], 2),
            "cap_down": None if offer is None else _r(offer[1], 2),
            "mode": mode, "alpha": _r(statistics.median(alphas), 4) if alphas else None}


def parse_command(t: ha.Topics, topic: str, payload: bytes) -> dict[str, Any]:
    """The operator request body for an MQTT command on ``topic`` (one of ``t``'s command topics);
    ``ValueError`` naming the field if it is malformed."""
    import msgspec

    from tclbase.schema import SchemaError, convert
    from tclbase.schema.gateway import AlphaCommand, ModeCommand, RegulateCommand

    if len(payload) > 256:
        raise ValueError(f"payload of {len(payload)} bytes (at most 256)")
    try:
        text = bytes(payload).decode("utf-8").strip()
    except UnicodeDecodeError:
        raise ValueError("payload is not UTF-8 text") from None
    via = f"mqtt:{topic}"[:128]
    try:
        if topic == t.set_mode:
            doc = msgspec.json.decode(text) if text.startswith("{") else {"mode": text}
            m = convert(doc, ModeCommand, "set/mode")
            body = {"op": "mode", "mode": m.mode, "via": via}
            if m.alpha is not msgspec.UNSET:
                body["alpha"] = float(m.alpha)
            return body
        if topic == t.set_alpha:
            val: Any = text if text == "auto" else _number(text)
            a = convert({"alpha": val}, AlphaCommand, "set/alpha")
            return {"op": "alpha", "alpha": -1.0 if a.alpha == "auto" else float(a.alpha), "via": via}
        if topic == t.set_regulate:
            on = {"ON": True, "OFF": False}.get(text.upper(), text)
            r = convert({"on": on}, RegulateCommand, "set/regulate")
            return {"op": "regulate", "on": r.on, "via": via}
    except (SchemaError, msgspec.DecodeError) as e:
        raise ValueError(str(e)) from None
    raise ValueError(f"no command topic {topic!r}")


def _number(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise ValueError(f"alpha: expected a number of radians or 'auto', got {text[:40]!r}") from None
    if not math.isfinite(v):
        raise ValueError("alpha: must be finite")
    return v
