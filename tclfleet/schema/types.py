"""The field types every declaration shares: names, counters, clocks, physical quantities.

Each is an ``Annotated`` msgspec type: the limit is part of the type, stated once here."""

from __future__ import annotations

from typing import Annotated

from msgspec import Meta

# A fleet or agent name: 1–64 characters of [A-Za-z0-9_.-], ASCII, not "." or ".." (the key
# expressions of edge_agent.keys are built from names, so a name can never be a wildcard).
NAME_PATTERN = r"(?a)\A(?!\.\.?\Z)[A-Za-z0-9_.\-]{1,64}\Z"
Name = Annotated[str, Meta(pattern=NAME_PATTERN)]

MAX_INT = 2**62          # counters, rounds and sequence numbers stay far below this
MAX_SUM = 1e15           # running sums of frequencies (Hz · rounds)
MAX_FREQ = 1e3           # Hz: LED "TCLs" (~1 Hz) and real ones (~3 mHz) with room
MAX_POWER = 1e4          # kW per TCL
MAX_NEIGHBOURS = 1024
TS_MIN, TS_MAX = 0.0, 1e11   # unix seconds (year ~5000)

MAX_FINITE = 1e12        # the bound of a quantity with no physical one: it keeps inf out
Positive = Annotated[float, Meta(gt=0.0, le=MAX_FINITE)]
NonNegative = Annotated[float, Meta(ge=0.0, le=MAX_FINITE)]
Count = Annotated[int, Meta(ge=0, le=MAX_INT)]
SignedInt = Annotated[int, Meta(ge=-MAX_INT, le=MAX_INT)]
UnixTime = Annotated[float, Meta(ge=TS_MIN, le=TS_MAX, description="unix time, s")]
FleetTime = Annotated[float, Meta(ge=-1e12, le=1e12, description="fleet clock, s")]
Hz = Annotated[float, Meta(ge=0.0, le=MAX_FREQ, description="frequency, Hz")]
PositiveHz = Annotated[float, Meta(gt=0.0, le=MAX_FREQ, description="frequency, Hz")]
KW = Annotated[float, Meta(ge=0.0, le=MAX_POWER, description="power, kW")]
Celsius = Annotated[float, Meta(ge=-100.0, le=200.0, description="temperature, °C")]
Fraction = Annotated[float, Meta(ge=0.0, le=1.0)]
Probability = Annotated[float, Meta(ge=0.0, le=1.0, description="probability")]
Sum = Annotated[float, Meta(ge=0.0, le=MAX_SUM)]
SignedSum = Annotated[float, Meta(ge=-MAX_SUM, le=MAX_SUM)]
Rad = Annotated[float, Meta(ge=-1e3, le=1e3, description="angle, rad")]
Names = Annotated[list[Name], Meta(max_length=MAX_NEIGHBOURS)]
Seconds = Annotated[float, Meta(ge=0.0, le=1e9, description="duration, s")]
PositiveSeconds = Annotated[float, Meta(gt=0.0, le=1e9, description="duration, s")]

