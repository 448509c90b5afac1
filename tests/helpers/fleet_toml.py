"""Fleet scenarios for the tests: a base (a small live fleet, a regulating one, or a shipped scenario) with
overrides, as the dict ``parse_fleet_scenario`` takes or as TOML text for ``tclfleet fleet run``.

A test writes only what makes its scenario its own::

    sc = parse_fleet_scenario(fleet_scenario('''
    name = "t_shared"
    duration_s = 52
    [fleet]
    n = 60
    ''', telemetry={"rate_hz": 4}))

The TOML text and then the keyword tables are merged over the base: a table merges key by key, ``None``
removes a key, any other value (arrays of tables such as ``phases`` included) replaces it."""

from __future__ import annotations

import copy
import math
import tomllib
from pathlib import Path
from typing import Any

SCENARIOS = Path(__file__).resolve().parents[2] / "tclfleet" / "scenarios"

# What most live-fleet tests share: Case 1's TCLs, a locking law, 20x time, telemetry at 5 Hz and a
# coordinator re-signing every second (commands live 8 s).
SMALL: dict[str, Any] = {
    "tcl": {"P": 1.66, "Ts": 27.0, "delta": 3.0, "Ta": 32.0, "f": [0.0029, 0.0033], "d": [0.422, 0.482]},
    "law": {"lock_gain": 0.05, "max_rate_dev": 0.5},
    "clock": {"speedup": 20},
    "telemetry": {"rate_hz": 5},
    "coordinator": {"ttl_s": 8, "resign_every_s": 1},
}

# A small fleet following PJM RegD: a 2-s control tick, balanced slots and energy counters every 10 fleet s,
# synchronised, desynchronised, then regulating (the live settings of tclfleet/scenarios/fleet_regulation.toml).
REGULATING: dict[str, Any] = {
    **copy.deepcopy(SMALL),
    "fleet": {"hosting": "shared", "topology": "ring_chords", "chords": 2},
    "law": {"samples_per_tick": 2, "lock_gain": 0.05, "max_rate_dev": 0.5, "arc_anchor": "start",
            "arc_edges": "centred", "cycle_factor": 1.25},
    "consensus": {"gossip_period_s": 0.05},
    "telemetry": {"rate_hz": 2},
    "phases": [{"t_s": 0, "mode": "sync"}, {"t_s": 12, "mode": "desync"}, {"t_s": 25, "mode": "regulate"}],
    "regulation": {"signal": "pjm:2017-08-01:20", "capacity": 0.15},
}

BASES = {"small": SMALL, "regulating": REGULATING}


def fleet_scenario(text: str = "", *, base: str | None = "small", **tables: Any) -> dict[str, Any]:
    """The scenario ``base`` with ``text`` (TOML) and then ``tables`` merged over it.

    ``base``: ``"small"``, ``"regulating"``, the name of a shipped scenario (``tclfleet/scenarios/<name>.toml``)
    or ``None`` for nothing."""
    if base is None:
        out: dict[str, Any] = {}
    elif base in BASES:
        out = copy.deepcopy(BASES[base])
    else:
        out = tomllib.loads((SCENARIOS / f"{base}.toml").read_text())
    return merge(merge(out, tomllib.loads(text)), tables)


def fleet_toml(text: str = "", *, base: str | None = "small", **tables: Any) -> str:
    """:func:`fleet_scenario` as TOML text (for a scenario file)."""
    return dumps(fleet_scenario(text, base=base, **tables))


def merge(into: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """``over`` merged into ``into`` (changed in place and returned): tables key by key, ``None`` removes."""
    for k, v in over.items():
        if v is None:
            into.pop(k, None)
        elif isinstance(v, dict) and isinstance(into.get(k), dict):
            merge(into[k], v)
        else:
            into[k] = copy.deepcopy(v)
    return into


def dumps(doc: dict[str, Any]) -> str:
    """TOML text of a scenario dict (scalars, arrays, tables, arrays of tables), read back equal by tomllib."""
    lines: list[str] = []
    _table(doc, [], lines)
    return "\n".join(lines).lstrip("\n") + "\n"


def _is_table_array(v: Any) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)


def _table(doc: dict[str, Any], path: list[str], lines: list[str]) -> None:
    for k, v in doc.items():
        if not isinstance(v, dict) and not _is_table_array(v):
            lines.append(f"{_key(k)} = {_value(v)}")
    for k, v in doc.items():
        if isinstance(v, dict):
            lines.append(f"\n[{'.'.join(_key(p) for p in [*path, k])}]")
            _table(v, [*path, k], lines)
        elif _is_table_array(v):
            for item in v:
                lines.append(f"\n[[{'.'.join(_key(p) for p in [*path, k])}]]")
                _table(item, [*path, k], lines)


def _key(k: str) -> str:
    return k if k and all(c.isalnum() or c in "_-" for c in k) else _string(k)


def _string(s: str) -> str:
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return _string(v)
    if isinstance(v, list):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_key(k)} = {_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"no TOML value for {type(v).__name__}")
