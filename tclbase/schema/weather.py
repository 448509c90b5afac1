"""The ``[weather]`` table: the outdoor temperature a fleet sees, declared once for the simulator's
and the live fleet's scenarios (and an agent's own file).

A scenario without ``[weather]`` keeps the constant ambient of its ``Ta`` (the paper's Table I).
With it, each building ``i`` sees an effective ambient

``Ta_i(t) = Ta_mean + scale_i (Ta_out(t) − Ta_mean) + offset_i + solar_i · GHI(t)``

(°C): ``Ta_out`` from the file (linearly interpolated between its records), ``Ta_mean`` its mean
over the first day from the run's start (or the whole file if shorter), ``offset_i`` the building's internal gains, ``scale_i`` how much of the outdoor swing
reaches it (insulation, shading), ``solar_i`` its solar gain per W/m² of global horizontal
irradiance (R·A·SHGC lumped, °C per W/m²). The three are drawn per building from the scenario's
seed (:mod:`tclbase.weather` reads the files, :mod:`edge_agent.law.ambient` is the physics).
"""

from __future__ import annotations

import re
from typing import Annotated, Literal

from msgspec import UNSET, Meta, Struct, UnsetType

from .core import invalid

WeatherFormat = Literal["auto", "tmy2", "tmy3", "epw", "csv"]
#: "MM-DDTHH:MM" in the file's (typical) year: TMY files mix years, so a date has no year
START_RE = re.compile(r"(\d{2})-(\d{2})T(\d{2}):(\d{2})")
_Pair = Annotated[list[float], Meta(min_length=2, max_length=2)]


def _dist(lo: float, hi: float, unit: str):
    item = Annotated[float, Meta(ge=lo, le=hi, description=unit)]
    return item | Annotated[list[item], Meta(min_length=2, max_length=2)]


class WeatherTable(Struct, forbid_unknown_fields=True, kw_only=True):
    """``[weather]``: an outdoor-temperature file and how each building sees it (module docstring)."""

    file: Annotated[str, Meta(min_length=1, max_length=4096, description="a TMY2 (.tm2), TMY3 (.csv), EPW (.epw) file read with pvlib.iotools, or a CSV with columns t_s, Ta[, ghi]; 'pvlib:<name>' is a file pvlib ships (e.g. pvlib:12839.tm2, Miami)")]
    format: Annotated[WeatherFormat, Meta(description="the file's format (auto: from its name)")] = "auto"
    start: Annotated[Annotated[str, Meta(max_length=16)] | UnsetType, Meta(description="the file's local time at the run's t = 0, 'MM-DDTHH:MM' (TMY/EPW files; a CSV's t_s is already run time)")] = UNSET
    offset: Annotated[_dist(-20.0, 20.0, "°C"), Meta(description="per-building offset added to the outdoor temperature (internal gains), °C: a number or [lo, hi] drawn per building")] = 0.0
    scale: Annotated[_dist(0.0, 2.0, "dimensionless"), Meta(description="per-building share of the outdoor swing about its mean: a number or [lo, hi]")] = 1.0
    solar: Annotated[_dist(0.0, 0.05, "°C per W/m²"), Meta(description="per-building solar gain, °C of effective ambient per W/m² of GHI: a number or [lo, hi] (0: none)")] = 0.0

    def __post_init__(self) -> None:
        for name in ("offset", "scale", "solar"):
            v = getattr(self, name)
            if isinstance(v, list) and v[0] > v[1]:
                raise invalid("range", name, "inverted range: lo > hi")
        fmt = self.format if self.format != "auto" else guess_format(self.file)
        if fmt is None:
            raise invalid("schema", "format", f"cannot tell the format of {self.file!r} from its name: "
                          "give format = tmy2, tmy3, epw or csv")
        if fmt != "csv" and self.start is UNSET:
            raise invalid("schema", "start", f"required for a {fmt} file: the file's local time at t = 0, "
                          "'MM-DDTHH:MM' (e.g. '07-04T14:00')")
        if self.start is not UNSET:
            m = START_RE.fullmatch(self.start)
            if m is None or not (1 <= int(m[1]) <= 12 and 1 <= int(m[2]) <= 31 and int(m[3]) <= 23
                                 and int(m[4]) <= 59):
                raise invalid("range", "start", f"{self.start!r}: expected 'MM-DDTHH:MM' (e.g. '07-04T14:00')")
            if fmt == "csv":
                raise invalid("schema", "start", "a CSV's t_s is run time already: leave start out")


def guess_format(name: str) -> str | None:
    """The weather format a file name suggests (None: cannot tell)."""
    low = name.lower().removeprefix("pvlib:")
    if low.endswith(".tm2"):
        return "tmy2"
    if low.endswith(".epw"):
        return "epw"
    if re.search(r"\d{6}ty[a]?\.csv$", low):     # NREL's TMY3 names: 723170TYA.CSV, 703165TY.csv
        return "tmy3"
    if low.endswith(".csv"):
        return "csv"
    return None


__all__ = ["START_RE", "WeatherFormat", "WeatherTable", "guess_format"]
