"""tclfleet's one schema layer: every wire frame, config file and scenario, declared once.

* :mod:`.core` — decode/convert against a declaration; :class:`SchemaError` names the field;
* :mod:`.types` — the shared field types (names, counters, clocks, quantities) with their limits;
* :mod:`.frames` — the agent's msgpack frames and the signed command envelope;
* :mod:`.faults` — the fault spec (TOML ``[faults]`` and ctl frames);
* :mod:`.law` — the switching law's settings (``[law]``, every ``LawConfig``);
* :mod:`.configs` — the agent's TOML file;
* :mod:`.scenarios` — simulator and fleet scenarios.

This package sits at the bottom of the import graph, beside ``tclbase.errors``: it imports
nothing of tclfleet but ``tclbase.modes``, so the edge agent, the coordinator and the tools
all validate with the same declarations.
"""

from .core import (
    SchemaError,
    convert,
    decode_msgpack,
    fields_table,
    invalid,
    load_toml,
    read_toml,
    to_plain,
    to_python,
)

__all__ = ["SchemaError", "convert", "decode_msgpack", "fields_table", "invalid", "load_toml", "read_toml",
           "to_plain", "to_python"]
