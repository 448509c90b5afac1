"""Regulation signals ``r(t) ∈ [−1, 1]``: the shipped PJM RegD hours or a CSV file.

``parse_signal("pjm")``, ``parse_signal("pjm:2017-08-01:17")`` or ``parse_signal("file.csv")``
(rows ``t_s, r``, header optional). Used by the simulator (``tclfleet regulate``) and by the live
coordinator (``tclfleet coordinator --regulate``); a bad spec or file raises :class:`SignalError`
naming the file, line and field.
"""

from __future__ import annotations

import csv
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np


class SignalError(ValueError):
    """A regulation signal spec or file is invalid (names the file, line and field)."""


@dataclass
class Signal:
    """A regulation signal: ``r`` (normalised, in [−1, 1]) at times ``t`` (s from its start)."""

    t: np.ndarray
    r: np.ndarray
    label: str

    @property
    def duration(self) -> float:
        return float(self.t[-1] + (self.t[1] - self.t[0] if self.t.size > 1 else 0.0))

    def at(self, t: np.ndarray | float) -> np.ndarray:
        """Sample-and-hold value at ``t`` (s); 0 outside the signal."""
        t = np.asarray(t, dtype=float)
        i = np.searchsorted(self.t, t, side="right") - 1
        inside = (i >= 0) & (t < self.duration)
        return np.where(inside, self.r[np.clip(i, 0, self.r.size - 1)], 0.0)

    def window(self, start: float, duration: float) -> Signal:
        m = (self.t >= start - 1e-9) & (self.t < start + duration - 1e-9)
        if not m.any():
            raise SignalError(f"{self.label}: no samples in [{start}, {start + duration}) s")
        return Signal(self.t[m] - start, self.r[m], self.label)


def pjm_signal(day: str | None = None, hour: int | None = None, end: int | None = None) -> Signal:
    """One hour of the shipped PJM RegD signal (August 2017, 16:00–24:00, 2-s samples), or the
    span of whole hours ``[hour, end)`` (an afternoon: ``hour=16, end=24``).

    ``day`` is ``YYYY-MM-DD`` (default the first day), ``hour`` the hour of day (16…23, default 17).
    """
    from coordinator.reference import load_pjm

    t, cols = load_pjm()
    days = list(cols)
    iso = {_iso(d): d for d in days}
    if day is None:
        col = days[0]
    elif day in iso:
        col = iso[day]
    else:
        raise SignalError(f"PJM day {day!r} not shipped; choose from {sorted(iso)}")
    hour = 17 if hour is None else int(hour)
    first, n = 16, _whole_hours(t)  # the file starts at 16:00:00 (its last sample, 24:00:00, starts no hour)
    if not first <= hour < first + n:
        raise SignalError(f"PJM hour {hour} not shipped; choose from {first}..{first + n - 1}")
    if end is None:
        sig = Signal(t, cols[col], f"pjm:{_iso(col)}:{hour:02d}")
        return sig.window((hour - first) * 3600.0, 3600.0)
    if not hour < end <= first + n:
        raise SignalError(f"PJM span {hour}-{end}: the end hour must be after {hour} and at most {first + n}")
    sig = Signal(t, cols[col], f"pjm:{_iso(col)}:{hour:02d}-{end:02d}")
    return sig.window((hour - first) * 3600.0, (end - hour) * 3600.0)


def pjm_hours() -> list[tuple[str, int]]:
    """Every whole hour shipped: ``[(YYYY-MM-DD, hour), ...]``."""
    from coordinator.reference import load_pjm

    t, cols = load_pjm()
    return [(_iso(d), 16 + h) for d in cols for h in range(_whole_hours(t))]


def _whole_hours(t: np.ndarray) -> int:
    """How many whole hours samples at times ``t`` (s, evenly spaced from 0) cover."""
    dt = float(t[1] - t[0]) if t.size > 1 else 0.0
    return int((float(t[-1]) + dt + 1e-9) // 3600)


def _iso(day: str) -> str:
    mo, dd, yy = (int(x) for x in day.split("/"))
    return f"{yy:04d}-{mo:02d}-{dd:02d}"


def read_signal_csv(path: str | Path) -> Signal:
    """A CSV of ``t_s, r`` rows (header optional), times increasing, ``r`` in [−1, 1]."""
    path = Path(path)
    try:
        rows = list(csv.reader(path.read_text(encoding="utf-8").splitlines()))
    except OSError as e:
        raise SignalError(f"{path}: cannot read: {e.strerror}") from None
    ts, rs = [], []
    for lineno, row in enumerate(rows, start=1):
        if not row or not "".join(row).strip():
            continue
        if len(row) != 2:
            raise SignalError(f"{path}, line {lineno}: expected 2 columns 't_s, r', got {len(row)}")
        try:
            t, r = float(row[0]), float(row[1])
        except ValueError:
            if lineno == 1 and not ts:
                continue  # header
            raise SignalError(f"{path}, line {lineno}: not numbers: {row!r}") from None
        if not (math.isfinite(t) and math.isfinite(r)):
            raise SignalError(f"{path}, line {lineno}, field 't_s'/'r': must be finite")
        if not -1.0 <= r <= 1.0:
            raise SignalError(f"{path}, line {lineno}, field 'r': regulation signal {r!r} outside [-1, 1]")
        if ts and t <= ts[-1]:
            raise SignalError(f"{path}, line {lineno}, field 't_s': time does not increase")
        ts.append(t)
        rs.append(r)
    if len(ts) < 2:
        raise SignalError(f"{path}: need at least two data rows")
    t0 = ts[0]
    return Signal(np.array(ts) - t0, np.array(rs), str(path))


def parse_signal(spec: str) -> Signal:
    """``pjm``, ``pjm:YYYY-MM-DD:HH``, a span of hours ``pjm:YYYY-MM-DD:HH-HH`` (end hour
    excluded: ``pjm:2017-08-01:16-24`` is the whole shipped afternoon) or a CSV path."""
    if spec == "pjm":
        return pjm_signal()
    m = re.fullmatch(r"pjm:(\d{4}-\d{2}-\d{2}):(\d{1,2})(?:-(\d{1,2}))?", spec)
    if m:
        return pjm_signal(m.group(1), int(m.group(2)), None if m.group(3) is None else int(m.group(3)))
    if spec.startswith("pjm:"):
        raise SignalError(f"signal {spec!r}: expected pjm, pjm:YYYY-MM-DD:HH or pjm:YYYY-MM-DD:HH-HH")
    return read_signal_csv(spec)
