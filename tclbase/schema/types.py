"""The field types every declaration shares: names, counters, clocks, physical quantities.

Each is an ``Annotated`` msgspec type: the limit is part of the type, stated once here."""

from __future__ import annotations

import re
from typing import Annotated

from msgspec import Meta

# A fleet or agent name: 1–64 characters of [A-Za-z0-9_.-], ASCII, not "." or ".." (the key
# expressions of tclbase.keyexpr are built from names, so a name can never be a wildcard).
NAME_PATTERN = r"(?a)\A(?!\.\.?\Z)[A-Za-z0-9_.\-]{1,64}\Z"
Name = Annotated[str, Meta(pattern=NAME_PATTERN)]
# A map keyed by names that can be as long as a fleet (a command's slots): its keys are held to
# the Name pattern by one scan over them all (:func:`first_bad_name`) instead of one regex match
# per key, which was 80 % of decoding a 2,000-agent command (1.2 ms of 1.45 in each agent)
NAME_RULE = "expected a name: 1-64 characters from [A-Za-z0-9_.-], not '.' or '..'"   # said in errors
KeyName = Annotated[str, Meta(min_length=1, max_length=64, description=NAME_RULE.removeprefix("expected "))]
_NAMES = re.compile(r"(?a)(?:(?!\.\.?\n)[A-Za-z0-9_.\-]{1,64}\n)*\Z")
NAME_RE = re.compile(NAME_PATTERN)   # (?a): ASCII only, no look-alike letters; \A…\Z: whole names, no trailing newline


def check_name(name: str, what: str = "name") -> str:
    """Return ``name`` if it is a fleet/agent/host name (:data:`NAME_PATTERN`), else raise ``ValueError``
    saying the rule (:data:`NAME_RULE`)."""
    if not isinstance(name, str) or not NAME_RE.match(name):
        raise ValueError(f"invalid {what} {name!r}: {NAME_RULE}")
    return name


def first_bad_name(names) -> str | None:
    """The first of ``names`` (strings) that is not a Name (:data:`NAME_PATTERN`), or ``None``.

    One regex over the names joined by newlines (a character no name holds: a name with one in it
    adds a separator, which the count catches); only when that fails are the names tried one by one
    to say which."""
    names = list(names)
    joined = "\n".join(names) + "\n"
    if joined.count("\n") == len(names) and _NAMES.match(joined):
        return None
    return next((n for n in names if not NAME_RE.match(n)), None)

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

