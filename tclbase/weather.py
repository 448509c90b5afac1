"""Weather files for the fleets: a TMY2/TMY3/EPW file (read with pvlib's readers) or a CSV
``t_s, Ta[, ghi]``, as a :class:`WeatherSeries` on the run's clock, and each building's view of it.

The simulator, the live fleet's harness and an agent read the same ``[weather]`` table
(:class:`tclbase.schema.weather.WeatherTable`) through :func:`load_weather`; the physics of what a
building makes of it is :mod:`edge_agent.law.ambient`. pvlib is imported only for TMY/EPW files
(the ``[sim]`` extra brings it).

Time. TMY records are hourly; pvlib stamps each record at the start of its hour. The series keeps
the file's records from the one at ``start`` on (by month, day and hour: TMY files mix years, so a
run may not cross a record gap), on run time ``t_s = 0, 3600, …``, and :meth:`WeatherSeries.at`
interpolates linearly between them. A consumer holds the value over each control tick, so eq. (1)
keeps its exact update (Ta piecewise constant).

References
----------
.. [1] S. Wilcox, W. Marion, "Users manual for TMY3 data sets", NREL/TP-581-43156 (2008).
.. [2] W. F. Holmgren, C. W. Hansen, M. A. Mikofski, "pvlib python: a python package for modeling
   solar energy systems", J. Open Source Software 3(29), 884 (2018).
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .schema.weather import START_RE, WeatherTable, guess_format

MAX_RECORDS = 1_000_000


class WeatherError(ValueError):
    """A weather file cannot be read or does not cover the run; the message names the file and field."""


@dataclass(frozen=True)
class WeatherSeries:
    """Outdoor temperature (°C) and global horizontal irradiance (W/m²) at run times ``t_s`` (s)."""

    t_s: NDArray[np.float64]
    Ta: NDArray[np.float64]
    ghi: NDArray[np.float64]
    label: str

    def at(self, t: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``(Ta, GHI)`` at run time(s) ``t`` (s), linearly interpolated; held at the ends."""
        t = np.asarray(t, dtype=float)
        return np.interp(t, self.t_s, self.Ta), np.interp(t, self.t_s, self.ghi)

    def mean_Ta(self, t0: float, t1: float) -> float:
        """Mean outdoor temperature over ``[t0, t1]`` s (°C), from the interpolated series."""
        t = np.linspace(t0, t1, max(2, int((t1 - t0) / 60.0) + 1))
        return float(np.mean(self.at(t)[0]))

    def covers(self, duration: float) -> bool:
        return self.t_s[-1] >= duration - 1e-9

    def as_table(self) -> dict[str, list[float] | str]:
        """The series as plain lists (a worker spec or an agent file carries it so)."""
        return {"t_s": self.t_s.tolist(), "Ta": self.Ta.tolist(), "ghi": self.ghi.tolist(), "label": self.label}

    @classmethod
    def from_table(cls, tab: dict) -> WeatherSeries:
        t, Ta = np.asarray(tab["t_s"], dtype=float), np.asarray(tab["Ta"], dtype=float)
        ghi = np.asarray(tab.get("ghi") or np.zeros(t.size), dtype=float)
        return _checked(t, Ta, ghi, str(tab.get("label", "weather")))


def resolve_path(name: str) -> Path:
    """A weather file's path; ``pvlib:<name>`` is a file pvlib ships in its ``data/`` folder."""
    if name.startswith("pvlib:"):
        try:
            import pvlib
        except ImportError:
            raise WeatherError(f"weather.file {name!r}: needs pvlib (pip install 'tclfleet[sim]')") from None
        return Path(pvlib.__file__).parent / "data" / name.removeprefix("pvlib:")
    return Path(name).expanduser()


def load_weather(tab: WeatherTable, base_dir: Path | None = None) -> WeatherSeries:
    """The series of a ``[weather]`` table (relative paths are taken from ``base_dir``)."""
    path = resolve_path(tab.file)
    if not path.is_absolute() and base_dir is not None and not tab.file.startswith("pvlib:"):
        path = base_dir / path
    fmt = tab.format if tab.format != "auto" else guess_format(tab.file)
    if not path.is_file():
        raise WeatherError(f"weather.file {tab.file!r}: no such file ({path})")
    if fmt == "csv":
        return read_weather_csv(path)
    return read_tmy(path, fmt, tab.start)


def read_tmy(path: Path, fmt: str, start: str) -> WeatherSeries:
    """A TMY2 / TMY3 / EPW file from its record at ``start`` (``MM-DDTHH:MM``) on."""
    try:
        from pvlib import iotools
    except ImportError:
        raise WeatherError(f"weather.file {str(path)!r}: reading {fmt} needs pvlib "
                           "(pip install 'tclfleet[sim]')") from None
    reader = {"tmy2": iotools.read_tmy2, "tmy3": iotools.read_tmy3, "epw": iotools.read_epw}[fmt]
    try:
        df, _meta = reader(str(path))
    except Exception as e:   # pvlib raises what pandas raises: a bad file is the user's error
        raise WeatherError(f"weather.file {str(path)!r}: not a readable {fmt} file: {e}") from None
    col_T = next((c for c in ("temp_air", "DryBulb", "Dry-bulb (C)") if c in df.columns), None)
    col_G = next((c for c in ("ghi", "GHI", "GHI (W/m^2)") if c in df.columns), None)
    if col_T is None:
        raise WeatherError(f"weather.file {str(path)!r}: no dry-bulb temperature column")
    Ta = df[col_T].to_numpy(dtype=float)
    if fmt == "tmy2" and col_T == "DryBulb":
        Ta = Ta / 10.0            # TMY2 stores tenths of °C (pvlib passes them through)
    ghi = df[col_G].to_numpy(dtype=float) if col_G else np.zeros(Ta.size)
    m = START_RE.fullmatch(start)
    assert m is not None        # the schema checked it
    mo, dy, hr, mi = (int(x) for x in m.groups())
    idx = df.index
    hit = np.nonzero((idx.month == mo) & (idx.day == dy) & (idx.hour == hr))[0]
    if hit.size == 0:
        raise WeatherError(f"weather.start {start!r}: no record of {path.name} at that month, day and hour")
    i0 = int(hit[0])
    t_s = (np.arange(Ta.size - i0) * 3600.0) - mi * 60.0
    return _checked(t_s, Ta[i0:], np.maximum(ghi[i0:], 0.0), f"{path.name} from {start}")


def read_weather_csv(path: Path) -> WeatherSeries:
    """A CSV with a header ``t_s, Ta[, ghi]`` (run seconds, °C, W/m²)."""
    try:
        with path.open(newline="") as fh:
            rows = list(csv.reader(fh))
    except (OSError, UnicodeDecodeError) as e:
        raise WeatherError(f"weather.file {str(path)!r}: cannot read: {e}") from None
    if not rows:
        raise WeatherError(f"weather.file {str(path)!r}: empty")
    head = [h.strip() for h in rows[0]]
    if head[:2] != ["t_s", "Ta"] or (len(head) > 2 and head[2] != "ghi"):
        raise WeatherError(f"weather.file {str(path)!r}: header must be 't_s,Ta' or 't_s,Ta,ghi', got {rows[0]!r}")
    if len(rows) - 1 > MAX_RECORDS:
        raise WeatherError(f"weather.file {str(path)!r}: more than {MAX_RECORDS} records")
    vals = np.zeros((len(rows) - 1, 3))
    for i, row in enumerate(rows[1:], start=2):
        if len(row) != len(head):
            raise WeatherError(f"weather.file {str(path)!r} line {i}: {len(row)} fields, expected {len(head)}")
        try:
            vals[i - 2, :len(head)] = [float(x) for x in row]
        except ValueError:
            raise WeatherError(f"weather.file {str(path)!r} line {i}: not a number in {row!r}") from None
    return _checked(vals[:, 0], vals[:, 1], vals[:, 2], path.name, str(path))


def _checked(t: NDArray, Ta: NDArray, ghi: NDArray, label: str, name: str = "") -> WeatherSeries:
    name = name or label
    if t.size < 1:
        raise WeatherError(f"weather {name!r}: no records")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(Ta)) and np.all(np.isfinite(ghi))):
        raise WeatherError(f"weather {name!r}: a value is not finite")
    if np.any(np.diff(t) <= 0):
        raise WeatherError(f"weather {name!r}: t_s must increase")
    if np.any((Ta < -90.0) | (Ta > 70.0)):
        raise WeatherError(f"weather {name!r}: Ta outside [-90, 70] °C")
    if np.any((ghi < 0.0) | (ghi > 1500.0)):
        raise WeatherError(f"weather {name!r}: ghi outside [0, 1500] W/m²")
    return WeatherSeries(np.asarray(t, float), np.asarray(Ta, float), np.asarray(ghi, float), label)


def building_ambient(Ta_out: ArrayLike, ghi: ArrayLike, Ta_mean: float, offset: ArrayLike, scale: ArrayLike,
                     solar: ArrayLike) -> NDArray[np.float64]:
    """Effective ambient of each building, °C: ``Ta_mean + scale (Ta_out − Ta_mean) + offset + solar GHI``.

    A solar gain ``q = A SHGC GHI`` (kW) into a room of resistance ``R`` enters eq. (1) as
    ``Ta + R q``: an ambient offset, so the exact update of eq. (1) holds unchanged.

    Parameters
    ----------
    Ta_out : array_like
        Outdoor dry-bulb temperature, °C.
    ghi : array_like
        Global horizontal irradiance, W/m².
    Ta_mean : float
        The outdoor mean the swing is taken about, °C.
    offset, scale, solar : array_like
        Per building: internal-gain offset (°C), share of the outdoor swing (dimensionless), solar
        gain (°C per W/m², ``R A SHGC`` lumped).
    """
    Ta_out = np.asarray(Ta_out, dtype=float)
    return (Ta_mean + np.asarray(scale, dtype=float) * (Ta_out - Ta_mean) + np.asarray(offset, dtype=float)
            + np.asarray(solar, dtype=float) * np.asarray(ghi, dtype=float))


def draw(v: float | list[float], rng: np.random.Generator, n: int) -> NDArray[np.float64]:
    """A per-building value: fixed, or uniform in ``[lo, hi]``."""
    lo, hi = (v[0], v[1]) if isinstance(v, list) else (v, v)
    return np.full(n, float(lo)) if lo == hi else rng.uniform(lo, hi, n)


@dataclass(frozen=True)
class BuildingWeather:
    """The weather a fleet of ``n`` buildings sees: the series and each building's coefficients."""

    series: WeatherSeries
    Ta_mean: float
    offset: NDArray[np.float64]
    scale: NDArray[np.float64]
    solar: NDArray[np.float64]

    @classmethod
    def draw(cls, series: WeatherSeries, tab: WeatherTable, n: int, seed: int, duration: float) -> BuildingWeather:
        """Coefficients drawn from their own stream of ``seed`` (the fleet's own draws are unchanged)."""
        if not series.covers(duration):
            raise WeatherError(f"weather {series.label!r}: covers {series.t_s[-1]:g} s of run time, the run "
                               f"needs {duration:g} s (an earlier weather.start, or a longer file)")
        rng = np.random.default_rng([int(seed), 28])
        # the swing is taken about the first day's mean (not the run's): a building sees the same
        # weather whatever span a run covers
        day = min(86400.0, float(series.t_s[-1]))
        return cls(series, series.mean_Ta(0.0, day), draw(tab.offset, rng, n), draw(tab.scale, rng, n),
                   draw(tab.solar, rng, n))

    def ambient(self, t: float) -> NDArray[np.float64]:
        """Each building's effective ambient at run time ``t``, °C (:func:`building_ambient`)."""
        Ta, ghi = self.series.at(t)
        return building_ambient(float(Ta), float(ghi), self.Ta_mean, self.offset, self.scale, self.solar)

    def outdoor(self, t: ArrayLike) -> NDArray[np.float64]:
        return self.series.at(t)[0]


__all__ = ["BuildingWeather", "building_ambient", "WeatherError", "WeatherSeries", "load_weather", "read_tmy", "read_weather_csv",
           "resolve_path"]
