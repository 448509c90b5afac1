"""Pin what every shipped scenario means: the runtime object each ``tclfleet/scenarios/*.toml``
loads to, field by field (types included: ``4`` is not ``4.0``).

    python tests/golden/make_scenarios_golden.py      # rewrites tests/golden/scenarios.json

Run it after changing a shipped scenario on purpose (``tests/test_scenario_schema.py`` names the
file that differs). The first version was written by the hand-written readers that the
declarations of ``tclbase.schema.scenarios`` replaced: the declarations load every shipped
file to the very same objects.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path
from typing import Any

import msgspec

HERE = Path(__file__).parent
SCENARIOS = HERE.parent.parent / "tclfleet" / "scenarios"
GOLDEN = HERE / "scenarios.json"
LOCATION = ("source", "weather_dir")   # where a scenario was read from, not what it means


def canon(o: Any) -> Any:
    """A runtime scenario object as JSON: dataclasses tagged with their class, ``source`` (the
    raw file) and ``weather_dir`` (where the file was read from: a checkout's path) left out. Compare :func:`dumps` texts, not objects: JSON keeps ``4.0`` apart
    from ``4``, Python's ``==`` does not."""
    if dataclasses.is_dataclass(o):
        return {"__class__": type(o).__name__,
                **{f.name: canon(getattr(o, f.name)) for f in dataclasses.fields(o) if f.name not in LOCATION}}
    if isinstance(o, msgspec.Struct):
        return {"__class__": type(o).__name__, **{f: canon(getattr(o, f)) for f in o.__struct_fields__}}
    if o is msgspec.UNSET:
        return None
    if isinstance(o, dict):
        return {str(k): canon(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [canon(x) for x in o]
    if isinstance(o, frozenset):
        return sorted(canon(x) for x in o)
    return o


def dumps(o: Any) -> str:
    return json.dumps(o, sort_keys=True, ensure_ascii=False)


def load(path: Path) -> Any:
    """A shipped scenario with its reader: ``fleet_*.toml`` are fleet-harness scenarios."""
    if path.name.startswith("fleet_"):
        from tclfleet.fleet.scenario import load_fleet_scenario
        return load_fleet_scenario(path)
    from tclfleet.sim.scenario import load_scenario
    return load_scenario(path)


def entry(path: Path) -> dict[str, Any]:
    return {"sha256": hashlib.sha256(path.read_bytes()).hexdigest(), "object": canon(load(path))}


def main() -> None:
    out = {p.name: entry(p) for p in sorted(SCENARIOS.glob("*.toml"))}
    GOLDEN.write_text("{\n" + ",\n".join(f"{json.dumps(k)}: {dumps(v)}" for k, v in out.items()) + "\n}\n")
    print(f"wrote {GOLDEN} ({len(out)} scenarios)")


if __name__ == "__main__":
    main()
