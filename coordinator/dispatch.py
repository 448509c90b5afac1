"""A utility's set points for the regulation channel: a thread-safe schedule the coordinator plays.

A demand-response program (OpenADR, :mod:`coordinator.openadr_ven`) asks the fleet for a change of
its mean power over wall-clock intervals. The coordinator turns each request into the ``r`` of
its signed signal frame (:mod:`coordinator.regulate`), so an external program never bypasses
signing: it only chooses ``r`` while one of its set points is active.

A :class:`SetPoint` keeps the request in the utility's terms — a fraction of the committed
capacity, a kW offset from the baseline, or a kW target for the whole fleet — and
:meth:`SetPoint.r` converts it with the baseline (Σ P d, kW) and the capacity (kW) in force when
the frame is signed, so a baseline that moves (agents joining, leaving) keeps the target right.

:class:`Dispatch` is written by the protocol thread and read by the coordinator thread; every
method takes its lock and returns copies. When no set point is active the coordinator goes back
to the mode (and regulation signal) it was configured with.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from typing import Literal

import numpy as np

from .regsignal import Signal

__all__ = ["IDLE", "Dispatch", "SetPoint", "idle_signal"]

IDLE = "<idle>"     # the label of idle_signal(): no signal spec or CSV path looks like it

Kind = Literal["r", "delta_kw", "delta_frac", "target_kw"]
KINDS = ("r", "delta_kw", "delta_frac", "target_kw")


@dataclass(frozen=True)
class SetPoint:
    """One request over ``[start, end)`` (Unix seconds, wall clock).

    Parameters
    ----------
    start, end : float
        Wall-clock interval, Unix s (``end > start``).
    kind : {"r", "delta_kw", "delta_frac", "target_kw"}
        ``"r"``: ``value`` is the signal itself, a fraction of the committed capacity in [−1, 1]
        (negative sheds load); ``"delta_kw"``: ``value`` kW above (negative: below) the baseline;
        ``"delta_frac"``: ``value`` times the baseline above it (−0.1: 10 % less);
        ``"target_kw"``: the fleet's mean power should be ``value`` kW.
    value : float
        See ``kind``.
    source : str
        Who asked (the event id), for logs and records.
    """

    start: float
    end: float
    kind: Kind
    value: float
    source: str = ""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.start) and math.isfinite(self.end) and self.end > self.start):
            raise ValueError(f"set point interval must be finite with end > start, got [{self.start}, {self.end})")
        if self.kind not in KINDS:
            raise ValueError(f"set point kind must be one of {KINDS}, got {self.kind!r}")
        if not math.isfinite(self.value):
            raise ValueError(f"set point value must be finite, got {self.value!r}")
        if self.kind == "r" and not -1.0 <= self.value <= 1.0:
            raise ValueError(f"set point r must lie in [-1, 1], got {self.value!r}")

    def delta_kw(self, baseline_kW: float, capacity_kW: float) -> float:
        """The requested change of the fleet's mean power, kW (unclamped)."""
        if self.kind == "r":
            return self.value * capacity_kW
        if self.kind == "delta_kw":
            return self.value
        if self.kind == "delta_frac":
            return self.value * baseline_kW
        return self.value - baseline_kW

    def r(self, baseline_kW: float, capacity_kW: float) -> float:
        """The signal ``r = Δ / capacity`` clamped to [−1, 1] (dimensionless)."""
        if capacity_kW <= 0:
            return 0.0
        return max(-1.0, min(1.0, self.delta_kw(baseline_kW, capacity_kW) / capacity_kW))


class Dispatch:
    """The set points of every accepted event, by event id (thread-safe).

    Overlapping events: the one accepted last wins while it is active (an OpenADR VTN that
    overlaps events of one program usually means the newer one to supersede the older).
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._events: dict[str, tuple[int, list[SetPoint]]] = {}   # id -> (order accepted, points)
        self._order = 0

    def put(self, event_id: str, points: list[SetPoint]) -> None:
        """Install (or replace) the set points of ``event_id``."""
        pts = sorted(points, key=lambda p: p.start)
        with self._lock:
            self._order += 1
            self._events[event_id] = (self._order, pts)

    def remove(self, event_id: str) -> bool:
        """Withdraw ``event_id``; True if it was there."""
        with self._lock:
            return self._events.pop(event_id, None) is not None

    def has(self, event_id: str) -> bool:
        with self._lock:
            return event_id in self._events

    def active(self, now: float) -> SetPoint | None:
        """The set point in force at ``now`` (Unix s), or ``None``."""
        best: tuple[int, SetPoint] | None = None
        with self._lock:
            for order, pts in self._events.values():
                for p in pts:
                    if p.start <= now < p.end and (best is None or order > best[0]):
                        best = (order, p)
        return None if best is None else best[1]

    def prune(self, now: float) -> list[str]:
        """Forget events whose every set point has ended; returns their ids."""
        with self._lock:
            done = [k for k, (_, pts) in self._events.items() if all(p.end <= now for p in pts)]
            for k in done:
                del self._events[k]
        return done

    def events(self) -> dict[str, list[SetPoint]]:
        with self._lock:
            return {k: list(pts) for k, (_, pts) in self._events.items()}


def idle_signal() -> Signal:
    """r = 0 at every time: the signal of a coordinator that regulates only for dispatches
    (``tclfleet coordinator --openadr-vtn`` without ``--regulate``)."""
    return Signal(np.zeros(1), np.zeros(1), IDLE)
