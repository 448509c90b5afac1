"""OpenADR 2.0b events as the coordinator's VEN receives them: parsed into set points, and whether the
fleet can take them. No I/O here: :mod:`coordinator.openadr_ven` is the client that calls it.

Signal mapping (``r`` is the regulation signal, a fraction of the committed capacity ``cap``;
negative sheds load; the baseline is Σ P d of the live agents, kW):

=============  ==============================  ============================================
signal name    signal type                     set point
=============  ==============================  ============================================
SIMPLE         level 0 / 1 / 2 / 3             r = 0 / −shed[0] / −shed[1] / −shed[2]
                                               (``shed_levels``, default 1/3, 2/3, 1)
LOAD_DISPATCH  setpoint (kW)                   fleet mean power → target: r = (x − base) / cap
LOAD_DISPATCH  delta (kW)                      r = x / cap
LOAD_CONTROL   x-loadControlCapacity (0…1)     fleet at x · base: r = (x − 1) base / cap
LOAD_CONTROL   x-loadControlPercentOffset (%)  r = (x / 100) base / cap
LOAD_CONTROL   x-loadControlLevelOffset        like SIMPLE: +k sheds shed[k−1], −k adds it
=============  ==============================  ============================================

A LOAD_DISPATCH signal with a measurement must be real power in W (scale none, k or M); without
one it is kW. ``r`` is clamped to [−1, 1] when the frame is signed.

**Opt in / out** (:func:`decide`, at reception, on the fleet as the coordinator sees it): optIn
only if every non-zero request ``Δ`` (kW) fits the committed capacity (``|Δ| ≤ cap``) *and* the
capacity the agents say the fleet can hold in that direction (median telemetry ``offer``, up or
down), and no continuous stretch of requests lasts longer (in fleet seconds: wall × speed-up) than
the agents' holding time ``hold_s`` (their ``[law] reg_hold``: the offer is promised for that long).
An event the fleet cannot hold is opted out and not played. An event that asks nothing (level 0)
is opted in. A **budget** bounds chained events: the regulated time already accepted (played or
to come, any event) plus this event's must not exceed ``budget_s`` in any window of
``budget_window_s`` fleet seconds (default 1,200 s per hour): ten 600-s sheds 2 s apart cannot
keep the fleet regulating for 1.7 h.

**Refused** (:func:`parse_event` raises :class:`EventError`, its ``reason`` the counter suffix):
expired (ended before it arrived; openleadr sends no reply for those), unsupported signal name or
type, payload out of range or not a number, malformed or overlapping intervals, an open-ended
interval, more than ``max_intervals`` intervals.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Any

from .dispatch import SetPoint

SHED_LEVELS = (1 / 3, 2 / 3, 1.0)
W_SCALE = {"none": 1e-3, "k": 1.0, "M": 1e3}      # OpenADR SI scale of a W measurement -> kW

class EventError(ValueError):
    """An event the VEN refuses; ``reason`` is the counter suffix (``openadr_refused_<reason>``)."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


@dataclass
class EventPlan:
    """A validated event: its set points (wall clock) and what it is."""

    event_id: str
    modification: int
    status: str
    signal: str                       # "SIMPLE/level", ...
    points: list[SetPoint]
    start: float                      # Unix s of the first interval
    end: float                        # Unix s the last interval ends
    cancelled: bool = False


PREFERENCE = ("LOAD_DISPATCH", "LOAD_CONTROL", "SIMPLE")   # the most specific supported signal wins


def _unix(dt: Any, what: str) -> float:
    if not isinstance(dt, datetime):
        raise EventError("malformed", f"{what} is not a date-time: {dt!r}")
    if dt.tzinfo is None:
        raise EventError("malformed", f"{what} has no time zone: {dt!r}")
    return dt.timestamp()


def _seconds(td: Any, what: str) -> float:
    if not isinstance(td, timedelta):
        raise EventError("malformed", f"{what} is not a duration: {td!r}")
    return td.total_seconds()


def _number(x: Any, what: str) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
        raise EventError("payload", f"{what} is not a finite number: {x!r}")
    return float(x)


def _level(x: float, what: str, lo: int, hi: int) -> int:
    if x != int(x) or not lo <= x <= hi:
        raise EventError("payload", f"{what} must be an integer level in [{lo}, {hi}], got {x:g}")
    return int(x)


def _kw_factor(sig: dict) -> float:
    m = sig.get("measurement")
    if not m:
        return 1.0
    unit, scale = m.get("unit"), m.get("scale") or "none"
    if unit != "W" or scale not in W_SCALE:
        raise EventError("unit", f"LOAD_DISPATCH measurement must be real power in W (scale none, k or M), "
                                 f"got unit {unit!r} scale {scale!r}")
    return W_SCALE[scale]


def _setpoint(name: str, typ: str, x: float, kw: float, shed: Sequence[float], start: float, end: float,
              eid: str) -> SetPoint:
    """One interval's set point (see the module's table)."""
    what = f"{name} {typ} payload"
    if name == "SIMPLE":
        if typ != "level":
            raise EventError("signal_type", f"SIMPLE signals must be of type level, got {typ!r}")
        k = _level(x, what, 0, 3)
        return SetPoint(start, end, "r", -shed[k - 1] if k else 0.0, eid)
    if name == "LOAD_DISPATCH":
        if typ == "setpoint":
            if x * kw < 0:
                raise EventError("payload", f"{what} must be a power >= 0 kW, got {x * kw:g} kW")
            return SetPoint(start, end, "target_kw", x * kw, eid)
        if typ == "delta":
            return SetPoint(start, end, "delta_kw", x * kw, eid)
        raise EventError("signal_type", f"LOAD_DISPATCH signal type {typ!r} not supported (setpoint, delta)")
    if typ == "x-loadControlCapacity":
        if not 0 <= x <= 1:
            raise EventError("payload", f"{what} must be a fraction in [0, 1], got {x:g}")
        return SetPoint(start, end, "delta_frac", x - 1.0, eid)
    if typ == "x-loadControlPercentOffset":
        if not -100 <= x <= 100:
            raise EventError("payload", f"{what} must be a percentage in [-100, 100], got {x:g}")
        return SetPoint(start, end, "delta_frac", x / 100.0, eid)
    if typ == "x-loadControlLevelOffset":
        k = _level(x, what, -3, 3)
        return SetPoint(start, end, "r", -math.copysign(shed[abs(k) - 1], k) if k else 0.0, eid)
    raise EventError("signal_type", f"LOAD_CONTROL signal type {typ!r} not supported (x-loadControlCapacity, "
                                    "x-loadControlPercentOffset, x-loadControlLevelOffset)")


def parse_event(event: dict, now: float, shed_levels: Sequence[float] = SHED_LEVELS,
                max_intervals: int = 96) -> EventPlan:
    """Validate one event as openleadr parses it and turn it into set points.

    Parameters
    ----------
    event : dict
        An ``oadrEvent`` as openleadr hands it to ``on_event`` (``event_descriptor``,
        ``active_period``, ``event_signals`` with ``intervals`` of ``dtstart``, ``duration`` and
        ``signal_payload``).
    now : float
        Unix s, to refuse events that have already ended.
    shed_levels : sequence of float
        Fractions of the committed capacity shed at SIMPLE levels 1–3.

    Returns
    -------
    EventPlan
        ``cancelled = True`` (and no points) for a cancellation.

    Raises
    ------
    EventError
        Naming the field and the reason (``expired``, ``malformed``, ``unsupported_signal``,
        ``signal_type``, ``payload``, ``unit``, ``open_ended``, ``too_many_intervals``).
    """
    try:
        desc = event["event_descriptor"]
        eid = desc["event_id"]
        if not (isinstance(eid, str) and eid):
            raise EventError("malformed", f"event_id must be a non-empty string, got {eid!r}")
        mod = desc.get("modification_number", 0)
        status = str(desc.get("event_status", ""))
        if status == "cancelled":
            return EventPlan(eid, int(mod), status, "", [], now, now, cancelled=True)
        signals = event["event_signals"]
        if isinstance(signals, dict):
            signals = signals.get("event_signals", [])
        if not isinstance(signals, list) or not signals:
            raise EventError("malformed", "event_signals must be a non-empty list")
        if len(signals) > 16:
            raise EventError("malformed", f"{len(signals)} event signals (at most 16)")
        by_name = {str(s.get("signal_name", "")).upper(): s for s in signals if isinstance(s, dict)}
        name = next((n for n in PREFERENCE if n in by_name), None)
        if name is None:
            raise EventError("unsupported_signal", f"no supported signal (SIMPLE, LOAD_DISPATCH, LOAD_CONTROL) in "
                                                   f"{sorted(by_name)}")
        sig = by_name[name]
        typ = str(sig.get("signal_type", ""))
        kw = _kw_factor(sig) if name == "LOAD_DISPATCH" else 1.0
        intervals = sig.get("intervals")
        if not isinstance(intervals, list) or not intervals:
            raise EventError("malformed", f"{name} signal has no intervals")
        if len(intervals) > max_intervals:
            raise EventError("too_many_intervals", f"{name} signal has {len(intervals)} intervals (at most "
                                                   f"max_intervals = {max_intervals})")
        points: list[SetPoint] = []
        prev_end = -math.inf
        for i, iv in enumerate(sorted(intervals, key=lambda iv: _unix(iv.get("dtstart"), "interval dtstart"))):
            start = _unix(iv.get("dtstart"), f"interval {i} dtstart")
            dur = _seconds(iv.get("duration"), f"interval {i} duration")
            if dur == 0:
                raise EventError("open_ended", f"interval {i} is open-ended (duration 0): the fleet's offer holds "
                                               "for a finite time only")
            if dur < 0:
                raise EventError("malformed", f"interval {i} duration must be positive, got {dur:g} s")
            if start < prev_end - 1e-6:
                raise EventError("malformed", f"interval {i} overlaps the one before it")
            x = _number(iv.get("signal_payload"), f"interval {i} signal_payload")
            points.append(_setpoint(name, typ, x, kw, shed_levels, start, start + dur, eid))
            prev_end = start + dur
    except EventError:
        raise
    except (KeyError, TypeError, AttributeError, ValueError, OverflowError) as e:
        raise EventError("malformed", f"event not understood: {e.__class__.__name__}: {e}") from None
    end = max(p.end for p in points)
    if status == "completed" or end <= now:
        raise EventError("expired", f"event ended {now - end:.0f} s ago")
    return EventPlan(eid, int(mod), status, f"{name}/{typ}", points, min(p.start for p in points), end)


@dataclass(frozen=True)
class FleetStatus:
    """What the opt-in rule looks at (kW unless stated).

    ``offer_up`` / ``offer_down``: median of the agents' telemetry ``offer`` (``None`` while no
    agent reports one); ``speedup``: fleet seconds per wall second."""

    n_live: int
    baseline_kW: float
    capacity_kW: float
    offer_up: float | None
    offer_down: float | None
    speedup: float


def fleet_status(coord: Any) -> FleetStatus:
    """A consistent snapshot of the coordinator's view (taken under its lock, from any thread)."""
    from .regulate import LiveRegulator

    base = coord.baseline_kW()
    with coord.lock:
        n = len(coord.view.live)
        offers = [tm["offer"] for a, tm in coord.view.latest.items() if a in coord.view.live and "offer" in tm]
    off = LiveRegulator.offer(offers)
    reg = coord.regulator
    cap = 0.0 if reg is None else (reg.capacity_kW if reg.capacity_kW is not None else reg.capacity_frac * base)
    return FleetStatus(n, base, cap, None if off is None else off[0], None if off is None else off[1],
                       coord.cfg.speedup)


def decide(plan: EventPlan, st: FleetStatus, hold_s: float, now: float,
           committed: Sequence[tuple[float, float]] = (), budget_s: float = math.inf,
           budget_window_s: float = 3600.0) -> tuple[str, str]:
    """``("optIn" | "optOut", reason)`` for an event (see the module's opt-in rule).

    Parameters
    ----------
    plan : EventPlan
    st : FleetStatus
    hold_s : float
        Fleet seconds the agents promise their offer for.
    now : float
        Unix s; what is left of a running event is judged.
    committed : sequence of (start, end)
        Unix s: the regulated stretches already accepted for other events (played or to come).
    budget_s, budget_window_s : float
        Fleet seconds: at most ``budget_s`` regulated in any window of ``budget_window_s``.
    """
    # what is left of the event, without the intervals that are "normal operation" whatever the fleet
    left = [p for p in plan.points if p.end > now and not (p.kind != "target_kw" and p.value == 0)]
    if not left:
        return "optIn", "asks no change of power"
    if st.n_live == 0 or st.baseline_kW <= 0 or st.capacity_kW <= 0:
        return "optOut", "no live agents with a known baseline and capacity"
    asks = [(p, p.delta_kw(st.baseline_kW, st.capacity_kW)) for p in left]
    asks = [(p, d) for p, d in asks if abs(d) > 1e-9]
    if not asks:
        return "optIn", "asks no change of power"
    for _, d in asks:
        if abs(d) > st.capacity_kW * (1 + 1e-9):
            return "optOut", (f"asks {d:+.2f} kW, beyond the committed capacity {st.capacity_kW:.2f} kW "
                              f"(baseline {st.baseline_kW:.2f} kW)")
        offer = st.offer_up if d > 0 else st.offer_down
        if offer is None:
            return "optOut", "the agents report no offer yet (they gossip their totals in desync/regulate)"
        if abs(d) > offer:
            return "optOut", (f"asks {d:+.2f} kW; the fleet can {'add' if d > 0 else 'shed'} and hold only "
                              f"{offer:.2f} kW")
    # the longest run of consecutive requests, from now on, in fleet seconds
    longest = run = 0.0
    last_end = None
    for p, _ in asks:
        a = max(p.start, now)
        run = (run if last_end is not None and a - last_end <= 1.0 else 0.0) + (p.end - a)
        last_end = p.end
        longest = max(longest, run)
    if longest * st.speedup > hold_s:
        return "optOut", (f"lasts {longest:.0f} s ({longest * st.speedup:.0f} fleet s), longer than the agents hold "
                          f"their offer ({hold_s:.0f} fleet s)")
    if math.isfinite(budget_s):
        mine = [(max(p.start, now), p.end) for p, _ in asks]
        used = max_in_window(list(committed) + mine, budget_window_s / st.speedup, mine)
        if used * st.speedup > budget_s * (1 + 1e-9):
            return "optOut", (f"with the events accepted before it the fleet would regulate {used * st.speedup:.0f} "
                              f"fleet s within {budget_window_s:.0f} fleet s, beyond the budget of {budget_s:.0f} s")
    return "optIn", f"fits capacity {st.capacity_kW:.2f} kW and offer, {longest * st.speedup:.0f} fleet s"


def _merge(spans: Sequence[tuple[float, float]]) -> list[list[float]]:
    out: list[list[float]] = []
    for a, b in sorted((a, b) for a, b in spans if b > a):
        if out and a <= out[-1][1]:
            out[-1][1] = max(out[-1][1], b)
        else:
            out.append([a, b])
    return out


def max_in_window(spans: Sequence[tuple[float, float]], window: float,
                  touching: Sequence[tuple[float, float]] | None = None) -> float:
    """The longest time covered by ``spans`` (their union) within any window of length ``window``
    (only windows that overlap one of ``touching``, when given). O(n log n)."""
    import bisect

    m = _merge(spans)
    if not m:
        return 0.0
    starts = [a for a, _ in m]
    cum = [0.0]
    for a, b in m:
        cum.append(cum[-1] + (b - a))

    def covered(t0: float, t1: float) -> float:
        # union length within [t0, t1]
        i = bisect.bisect_right(starts, t0) - 1     # the last span starting at or before t0 (-1: none)
        j = bisect.bisect_left(starts, t1)          # spans before j start before t1
        if j == 0:
            return 0.0
        total = cum[j] - cum[max(i, 0)]
        if i >= 0:
            total -= max(0.0, min(m[i][1], t0) - m[i][0])       # the part of span i before t0
        total -= max(0.0, m[j - 1][1] - max(t1, m[j - 1][0]))    # the part of the last span after t1
        return max(0.0, total)

    best = 0.0
    lo = min(a for a, _ in touching) - window if touching else -math.inf
    hi = max(b for _, b in touching) + window if touching else math.inf
    for a, b in m:               # the maximum is reached by a window starting at a span's start or ending at its end
        for t0 in (a, b - window):
            if t0 + window >= lo and t0 <= hi:
                best = max(best, covered(t0, t0 + window))
    return best
