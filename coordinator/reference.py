"""Utility reference signals ``P_ref(t)`` for load following (kW, t in s from the start of the run).

* :class:`Constant` — one value.
* :class:`Steps` — piecewise constant ``[(t0, p0), (t1, p1), …]`` (value ``p_i`` from ``t_i`` on).
* :class:`CsvReference` — a two-column CSV ``t_s, p_kW`` (header optional), linearly interpolated
  (or held, ``hold=True``).
* :class:`PJMRegulation` — the real PJM regulation signal ``r(t) ∈ [−1, 1]`` shipped in
  ``coordinator/data/pjm-regulation/`` (August 2017, 2-s resolution, MIT licence, see its README):
  ``P_ref(t) = P_base + A · r(t)``.

Every reference is a callable ``ref(t) -> ndarray`` (vectorised) with a ``duration`` (s, ``inf``
when unbounded) and :meth:`window_mean` for control windows. A bad file raises
:class:`ReferenceFileError` naming the file, the line and the field.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

PJM_DIR = Path(__file__).parent / "data" / "pjm-regulation"
PJM_FILE = PJM_DIR / "pjm-reg-2017-08.csv"


class ReferenceFileError(ValueError):
    """A reference file is unreadable or invalid; names ``file``, ``line`` (1-based) and ``field``."""

    def __init__(self, file: str | Path, line: int | None, fieldname: str | None, why: str) -> None:
        self.file, self.line, self.field, self.why = str(file), line, fieldname, why
        where = f"{file}" + (f", line {line}" if line is not None else "") + (f", field '{fieldname}'" if fieldname else "")
        super().__init__(f"{where}: {why}")


class Reference:
    """Base class: ``P_ref(t)`` in kW."""

    duration: float = math.inf

    def __call__(self, t: ArrayLike) -> NDArray[np.float64]:
        raise NotImplementedError

    def window_mean(self, t0: float, t1: float, samples: int = 512) -> float:
        """Mean of ``P_ref`` over ``[t0, t1)``, kW (midpoint rule on ``samples`` points)."""
        ts = t0 + (np.arange(samples) + 0.5) * (t1 - t0) / samples
        return float(np.mean(self(ts)))


@dataclass
class Constant(Reference):
    value: float

    def __post_init__(self) -> None:
        if not math.isfinite(self.value):
            raise ValueError("constant reference must be finite")

    def __call__(self, t: ArrayLike) -> NDArray[np.float64]:
        return np.full(np.shape(t), float(self.value))


@dataclass
class Steps(Reference):
    """Piecewise-constant reference: ``p_i`` from ``t_i`` on (``t_0`` must be 0, times increasing)."""

    points: list[tuple[float, float]]

    def __post_init__(self) -> None:
        if not self.points:
            raise ValueError("steps: need at least one (t, p) point")
        ts = [float(t) for t, _ in self.points]
        ps = [float(p) for _, p in self.points]
        if ts[0] != 0.0:
            raise ValueError("steps: the first step must be at t = 0")
        if any(b <= a for a, b in zip(ts, ts[1:])):
            raise ValueError("steps: times must increase")
        if not all(math.isfinite(x) for x in ts + ps):
            raise ValueError("steps: values must be finite")
        self._t, self._p = np.array(ts), np.array(ps)

    def __call__(self, t: ArrayLike) -> NDArray[np.float64]:
        i = np.searchsorted(self._t, np.asarray(t, dtype=float), side="right") - 1
        return self._p[np.clip(i, 0, self._p.size - 1)]

    @classmethod
    def parse(cls, text: str) -> Steps:
        """From ``"0:700,3600:650,7200:720"`` (t in s : P in kW)."""
        pts = []
        for i, item in enumerate(text.split(",")):
            try:
                t, p = item.split(":")
                pts.append((float(t), float(p)))
            except ValueError:
                raise ValueError(f"steps item {i + 1} {item!r}: expected t:p") from None
        return cls(pts)


@dataclass
class CsvReference(Reference):
    """Two-column CSV ``t_s, p_kW``; a first line that is not numeric is taken as a header."""

    path: Path
    hold: bool = False
    _t: NDArray[np.float64] = field(init=False, repr=False)
    _p: NDArray[np.float64] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.path = Path(self.path)
        try:
            text = self.path.read_text(encoding="utf-8")
        except OSError as e:
            raise ReferenceFileError(self.path, None, None, f"cannot read: {e.strerror}") from None
        except UnicodeDecodeError:
            raise ReferenceFileError(self.path, None, None, "not UTF-8 text") from None
        ts, ps = [], []
        names = ("t_s", "p_kW")
        seen_content = False
        for lineno, row in enumerate(csv.reader(text.splitlines()), start=1):
            if not row or all(not c.strip() for c in row) or row[0].lstrip().startswith("#"):
                continue
            first_content, seen_content = not seen_content, True
            if len(row) != 2:
                raise ReferenceFileError(self.path, lineno, None, f"expected 2 columns (t_s, p_kW), got {len(row)}")
            if first_content and all(_not_number(c) for c in row):
                names = (row[0].strip() or "t_s", row[1].strip() or "p_kW")   # header line
                continue
            vals = []
            for name, cell in zip(names, row):
                if _not_number(cell):
                    raise ReferenceFileError(self.path, lineno, name, f"not a number: {cell.strip()!r}")
                vals.append(float(cell))
            t, p = vals
            if not (math.isfinite(t) and math.isfinite(p)):
                raise ReferenceFileError(self.path, lineno, names[0] if not math.isfinite(t) else names[1],
                                         "must be finite")
            if ts and t <= ts[-1]:
                raise ReferenceFileError(self.path, lineno, names[0], f"time {t:g} s does not increase (previous {ts[-1]:g})")
            ts.append(t)
            ps.append(p)
        if len(ts) < 1:
            raise ReferenceFileError(self.path, None, None, "no data rows")
        if ts[0] != 0.0:
            raise ReferenceFileError(self.path, 1, names[0], f"the first time must be 0 s, got {ts[0]:g}")
        self._t, self._p = np.array(ts), np.array(ps)
        self.duration = float(ts[-1])

    def __call__(self, t: ArrayLike) -> NDArray[np.float64]:
        t = np.asarray(t, dtype=float)
        if self.hold:
            i = np.clip(np.searchsorted(self._t, t, side="right") - 1, 0, self._p.size - 1)
            return self._p[i]
        return np.interp(t, self._t, self._p)


def _not_number(s: str) -> bool:
    try:
        float(s)
        return False
    except ValueError:
        return True


def _parse_clock(s: str) -> int:
    h, m, sec = s.strip().split(":")
    h, m, sec = int(h), int(m), int(sec)
    if not (0 <= h < 24 and 0 <= m < 60 and 0 <= sec < 60):
        raise ValueError
    return h * 3600 + m * 60 + sec


def load_pjm(path: str | Path = PJM_FILE) -> tuple[NDArray[np.float64], dict[str, NDArray[np.float64]]]:
    """Read the PJM regulation CSV: ``(t, {day: r})`` with t in s from the first row (2-s steps).

    The first column is the time of day; it wraps at midnight (``0:00:00`` follows
    ``23:59:58``), handled as the next day. Values must lie in [−1, 1].
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise ReferenceFileError(path, None, None, f"cannot read: {e.strerror}") from None
    rows = list(csv.reader(text.splitlines()))
    if not rows or len(rows[0]) < 2:
        raise ReferenceFileError(path, 1, None, "expected a header ',<day>,<day>,...'")
    days = [d.strip() for d in rows[0][1:]]
    if any(not d for d in days) or len(set(days)) != len(days):
        raise ReferenceFileError(path, 1, None, "day columns must be named and unique")
    t: list[float] = []
    cols: list[list[float]] = [[] for _ in days]
    offset, prev = 0, None
    for lineno, row in enumerate(rows[1:], start=2):
        if not row:
            continue
        if len(row) != len(days) + 1:
            raise ReferenceFileError(path, lineno, None, f"expected {len(days) + 1} columns, got {len(row)}")
        try:
            sec = _parse_clock(row[0])
        except ValueError:
            raise ReferenceFileError(path, lineno, "time", f"not a time of day H:MM:SS: {row[0]!r}") from None
        if prev is not None and sec + offset <= prev:
            offset += 86400
        if prev is not None and sec + offset <= prev:
            raise ReferenceFileError(path, lineno, "time", "time does not increase")
        prev = sec + offset
        t.append(float(prev))
        for j, (day, cell) in enumerate(zip(days, row[1:])):
            try:
                v = float(cell)
            except ValueError:
                raise ReferenceFileError(path, lineno, day, f"not a number: {cell!r}") from None
            if not (math.isfinite(v) and -1.0 <= v <= 1.0):
                raise ReferenceFileError(path, lineno, day, f"regulation signal {v!r} outside [-1, 1]")
            cols[j].append(v)
    if not t:
        raise ReferenceFileError(path, None, None, "no data rows")
    ta = np.array(t) - t[0]
    return ta, {d: np.array(c) for d, c in zip(days, cols)}


@dataclass
class PJMRegulation(Reference):
    """``P_ref(t) = P_base + A · r(t)`` with the PJM regulation signal ``r`` (linear interpolation).

    Parameters
    ----------
    p_base : float
        Base power, kW.
    amplitude : float
        Regulation capacity A, kW.
    day : str or int
        Column of the file (e.g. ``"8/1/2017"``) or its index.
    time_scale : float
        Signal seconds per simulated second (> 1 plays the signal faster, e.g. to fit an 8-h
        signal into a shorter emulation).
    path : path
        The CSV (default: the shipped file).
    """

    p_base: float
    amplitude: float
    day: str | int = 0
    time_scale: float = 1.0
    path: Path = PJM_FILE

    def __post_init__(self) -> None:
        if not (math.isfinite(self.p_base) and math.isfinite(self.amplitude) and self.time_scale > 0):
            raise ValueError("p_base and amplitude must be finite, time_scale > 0")
        t, cols = load_pjm(self.path)
        days = list(cols)
        if isinstance(self.day, int):
            if not 0 <= self.day < len(days):
                raise ValueError(f"PJM day index {self.day} out of range 0..{len(days) - 1}")
            self.day = days[self.day]
        if self.day not in cols:
            raise ValueError(f"PJM day {self.day!r} not in {days}")
        self._t, self._r = t, cols[self.day]
        self.duration = float(t[-1]) / self.time_scale

    def signal(self, t: ArrayLike) -> NDArray[np.float64]:
        """The normalised regulation signal r at run time t (s), in [−1, 1]."""
        return np.interp(np.asarray(t, dtype=float) * self.time_scale, self._t, self._r)

    def __call__(self, t: ArrayLike) -> NDArray[np.float64]:
        return self.p_base + self.amplitude * self.signal(t)
