"""OpenADR 2.0b VEN inside the coordinator: a utility's events become regulation set points.

``tclfleet coordinator --openadr-vtn URL --ven-name NAME`` runs an `openleadr
<https://openleadr.org>`_ client (the ``[openadr]`` extra) in its own thread with its own asyncio
loop. It registers with the VTN, polls it for events, answers each with ``optIn`` or ``optOut``
and reports the fleet's telemetry back. It never commands the fleet itself: an accepted event
becomes :class:`coordinator.dispatch.SetPoint` s in the coordinator's :class:`~coordinator.dispatch.Dispatch`,
and the coordinator thread, which still signs every command and signal frame, regulates at
their ``r`` while one is active and returns to its configured mode after.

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
``budget_window_s`` fleet seconds (default 1,200 s per hour): ten 600-s sheds 2 s apart no longer
keep the fleet regulating for 1.7 h. At most ``max_events`` events are held at once and an event
has at most ``max_intervals`` intervals (refused ``too_many_events`` / ``too_many_intervals``).
While the coordinator cannot publish commands (e.g. a full disk) every event is opted out.

**Transport**: a plain ``http://`` VTN URL or no ``vtn_fingerprint`` (then anyone who answers the
URL commands the fleet) is refused unless ``insecure = true``; ``vtn_ca`` alone (no VEN client
certificate) is honoured: the VTN's TLS certificate is checked against that bundle only, never the
system's CAs.

**Refused** (optOut, logged, counted ``openadr_refused_<reason>``; the dispatch is not touched,
so the fleet keeps its last valid mode): expired (ended before it arrived; openleadr sends no
reply for those), unsupported signal name or type, payload out of range or not a number,
malformed or overlapping intervals, an open-ended interval, a cancellation of an event never
accepted. A cancellation of an accepted event withdraws it, and so does an optOut to a
modification of one (the VTN no longer counts on it; counted ``openadr_withdrawn``).

Reports (one ``TELEMETRY_USAGE`` report, real power in kW, every ``report_s``): ``p_agg`` (Direct
Read: eq. (2), the live agents that are ON), ``offer_down`` / ``offer_up`` (Projected: the
capacity the fleet can shed / add and hold, 0 while unknown), ``baseline`` (Derived: Σ P d).
"""

from __future__ import annotations

import asyncio
import logging
import math
import threading
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

from .dispatch import Dispatch, SetPoint

__all__ = ["VEN", "EventError", "EventPlan", "FleetStatus", "VenConfig", "decide", "fleet_status", "parse_event"]

log = logging.getLogger("coordinator.openadr")

SHED_LEVELS = (1 / 3, 2 / 3, 1.0)
W_SCALE = {"none": 1e-3, "k": 1.0, "M": 1e3}      # OpenADR SI scale of a W measurement -> kW


@dataclass
class VenConfig:
    """What the VEN needs (``[openadr]`` of the coordinator's TOML file).

    Parameters
    ----------
    vtn_url : str
        The VTN's base URL, e.g. ``https://vtn.example.com/OpenADR2/Simple/2.0b``.
    ven_name : str
        The name this VEN registers under.
    ven_id : str, optional
        A venID the utility assigned (else the VTN assigns one at registration).
    ven_cert, ven_key : str, optional
        PEM certificate and private key: TLS client authentication and XML signatures.
    vtn_ca : str, optional
        PEM CA bundle the VTN's TLS certificate is checked against (required with a certificate).
    vtn_fingerprint : str, optional
        The VTN certificate's fingerprint: incoming messages whose signature does not match are ignored.
    hold_s : float
        Fleet seconds the agents promise their offer for (their ``[law] reg_hold``).
    report_s : int
        Seconds between telemetry reports (a whole number of seconds dividing 60, or a multiple of 60).
    retry_s : float
        Seconds between registration attempts while the VTN is unreachable.
    shed_levels : sequence of float
        Fractions of the committed capacity shed at SIMPLE levels 1, 2, 3 (non-decreasing, in (0, 1]).
    """

    vtn_url: str
    ven_name: str
    ven_id: str | None = None
    ven_cert: str | None = None
    ven_key: str | None = None
    vtn_ca: str | None = None
    vtn_fingerprint: str | None = None
    hold_s: float | None = 600.0      # None: the default (as from an unset flag)
    report_s: int | None = 10
    retry_s: float = 10.0
    shed_levels: Sequence[float] = SHED_LEVELS
    insecure: bool = False            # allow plain http:// and no vtn_fingerprint (a test VTN)
    budget_s: float = 1200.0          # regulated fleet s accepted in any window of budget_window_s
    budget_window_s: float = 3600.0
    max_events: int = 32
    max_intervals: int = 96

    def __post_init__(self) -> None:
        # messages name the flag and the [openadr] field
        if not (isinstance(self.vtn_url, str) and self.vtn_url.startswith(("http://", "https://"))):
            raise ValueError(f"--openadr-vtn (vtn_url) must be an http:// or https:// URL, got {self.vtn_url!r}")
        if not (isinstance(self.ven_name, str) and self.ven_name.strip()):
            raise ValueError("--ven-name (ven_name) must be a non-empty name")
        if (self.ven_cert is None) != (self.ven_key is None):
            raise ValueError("--ven-cert and --ven-key (ven_cert, ven_key) go together: give both or neither")
        if self.ven_cert is not None and self.vtn_ca is None:
            raise ValueError("--ven-cert needs --vtn-ca (vtn_ca): the CA bundle the VTN's TLS certificate is checked against")
        for name in ("ven_cert", "ven_key", "vtn_ca"):
            v = getattr(self, name)
            if v is not None and not Path(v).is_file():
                raise ValueError(f"--{name.replace('_', '-')} ({name}): no such file {v!r}")
        if self.hold_s is None:
            self.hold_s = 600.0
        if self.report_s is None:
            self.report_s = 10
        if not (isinstance(self.hold_s, (int, float)) and self.hold_s > 0 and not math.isnan(self.hold_s)):
            raise ValueError(f"--openadr-hold (hold_s) must be a positive number of fleet seconds, got {self.hold_s!r}")
        r = self.report_s
        if not (isinstance(r, int) and r > 0 and (60 % r == 0 if r < 60 else r % 60 == 0)):
            raise ValueError(f"--openadr-report (report_s) must be whole seconds dividing 60 (or a multiple of 60), "
                             f"got {r!r}")
        if not (math.isfinite(self.retry_s) and self.retry_s > 0):
            raise ValueError(f"retry_s must be positive, got {self.retry_s!r}")
        for name in ("budget_s", "budget_window_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number of fleet seconds, got {v!r}")
        if self.budget_s > self.budget_window_s:
            raise ValueError(f"budget_s ({self.budget_s:g}) must not exceed budget_window_s ({self.budget_window_s:g})")
        for name in ("max_events", "max_intervals"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        lv = tuple(float(x) for x in self.shed_levels)
        if len(lv) != 3 or not all(0 < x <= 1 for x in lv) or list(lv) != sorted(lv):
            raise ValueError(f"shed_levels must be 3 non-decreasing fractions in (0, 1], got {self.shed_levels!r}")
        self.shed_levels = lv
        if not self.insecure:
            if self.vtn_url.startswith("http://"):
                raise ValueError(f"--openadr-vtn (vtn_url) {self.vtn_url!r} is plain HTTP: events and reports would "
                                 "travel unauthenticated; use https:// with --vtn-fingerprint, or set [openadr] "
                                 "insecure = true for a test VTN")
            if self.vtn_fingerprint is None:
                raise ValueError("--vtn-fingerprint (vtn_fingerprint) is required: without it any server that answers "
                                 "the VTN URL commands the fleet; or set [openadr] insecure = true for a test VTN")


def ven_settings(args: Any) -> VenConfig:
    """The VEN's settings from ``tclfleet coordinator``'s effective settings (flags over ``[openadr]``).

    Raises :class:`tclbase.errors.UsageError` (exit 2) naming the flag or field, or
    :class:`~tclbase.errors.MissingExtra` naming the ``[openadr]`` extra when openleadr is absent.
    Also sends this module's log (every event decision) to stderr when nothing else handles it."""
    from tclbase.errors import EXTRAS, UsageError, require

    require("coordinator", EXTRAS["openadr"])
    if not args.ven_name:
        raise UsageError("--openadr-vtn needs --ven-name NAME (or [openadr] ven_name)")
    shed = getattr(args, "openadr_shed", None)
    extra = _file_only_settings(args)
    try:
        cfg = VenConfig(vtn_url=args.openadr_vtn, ven_name=args.ven_name, ven_id=args.ven_id, ven_cert=args.ven_cert,
                        ven_key=args.ven_key, vtn_ca=args.vtn_ca, vtn_fingerprint=args.vtn_fingerprint,
                        hold_s=args.openadr_hold, report_s=args.openadr_report,
                        retry_s=getattr(args, "openadr_retry", None) or 10.0,
                        shed_levels=SHED_LEVELS if shed is None else tuple(shed), **extra)
    except ValueError as e:
        raise UsageError(str(e)) from None
    if not log.handlers and not logging.getLogger().handlers:
        h = logging.StreamHandler()
        h.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
        log.addHandler(h)
        log.setLevel(logging.INFO)
    return cfg


FILE_ONLY = ("insecure", "budget_s", "budget_window_s", "max_events", "max_intervals")


def _file_only_settings(args: Any) -> dict[str, Any]:
    """``[openadr]`` fields without a flag (:data:`FILE_ONLY`): from ``args.openadr_<field>`` when a
    caller sets one, else from the ``--config`` file, else the defaults."""
    out: dict[str, Any] = {}
    table = None
    if getattr(args, "config", None):
        import msgspec

        from tclbase.errors import UsageError
        from tclbase.schema import SchemaError, load_toml
        from tclbase.schema.coordinator import CoordinatorFile

        try:
            doc = load_toml(args.config, CoordinatorFile)
        except SchemaError as e:
            raise UsageError(str(e)) from None
        table = None if doc.openadr is msgspec.UNSET else doc.openadr
    for name in FILE_ONLY:
        v = getattr(args, f"openadr_{name}", None)
        if v is None and table is not None:
            v = getattr(table, name)
        if v is not None:
            out[name] = v
    return out


# ---------------------------------------------------------------------------- parsing events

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


# ---------------------------------------------------------------------------- opting in or out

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


# ---------------------------------------------------------------------------- the VEN

@dataclass
class Decision:
    """One event answered: kept in :attr:`VEN.decisions` (newest last)."""

    ts: float
    event_id: str
    modification: int
    opt: str
    reason: str
    signal: str = ""
    refused: str | None = None        # the refusal reason, for a bad event


class VEN:
    """The openleadr client of one coordinator (run with :meth:`start` / :meth:`stop`).

    Parameters
    ----------
    coord : coordinator.service.Coordinator
        Its ``dispatch`` is set to this VEN's :class:`Dispatch` (before ``coord.start``), and it
        needs a regulator (``LiveRegulator(idle_signal(), ...)`` when it regulates only for events).
    cfg : VenConfig
    """

    def __init__(self, coord: Any, cfg: VenConfig) -> None:
        self.coord = coord
        self.cfg = cfg
        self.dispatch = coord.dispatch if coord.dispatch is not None else Dispatch()
        coord.dispatch = self.dispatch
        self.decisions: list[Decision] = []
        self.registered = threading.Event()
        self.report_samples = 0           # P_agg values handed to openleadr's reports
        self.ven_id: str | None = None
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._lock = threading.Lock()
        # regulated stretches (Unix s) of accepted events, played or to come: the budget's input
        self._committed: dict[str, list[tuple[float, float]]] = {}

    # ------------------------------------------------------------------ lifecycle (coordinator thread)
    def start(self) -> VEN:
        for name in ("openleadr", "apscheduler"):      # they log every report sample and poll at INFO
            logging.getLogger(name).setLevel(logging.WARNING)
        if self.cfg.insecure:
            log.warning("OpenADR VEN runs insecure (insecure = true): %s%s", self.cfg.vtn_url,
                        "" if self.cfg.vtn_fingerprint else ", no VTN fingerprint: any server answering it is obeyed")
        ready = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(ready,), name="openadr-ven", daemon=True)
        self._thread.start()
        ready.wait(5.0)
        return self

    def healthy(self) -> bool:
        """False once the VEN's thread, started and not asked to stop, has ended (an exception that
        escaped its event loop): the service should exit non-zero for its supervisor to restart it."""
        return self._thread is None or self._thread.is_alive() or (self._stop is not None and self._stop.is_set())

    def stop(self) -> None:
        loop, ev = self._loop, self._stop
        if loop is not None and ev is not None and not loop.is_closed():
            try:
                loop.call_soon_threadsafe(ev.set)
            except RuntimeError:
                pass
        if self._thread is not None:
            self._thread.join(15.0)

    def summary(self) -> dict[str, Any]:
        with self._lock:
            ds = list(self.decisions)
        return {"registered": self.registered.is_set(), "ven_id": self.ven_id, "report_samples": self.report_samples,
                "opt_in": sum(d.opt == "optIn" for d in ds), "opt_out": sum(d.opt == "optOut" for d in ds),
                "refused": sum(d.refused is not None for d in ds)}

    # ------------------------------------------------------------------ the asyncio thread
    def _run(self, ready: threading.Event) -> None:
        loop = asyncio.new_event_loop()
        asyncio.set_event_loop(loop)
        self._loop = loop
        self._stop = asyncio.Event()
        ready.set()
        try:
            while not self._stop.is_set():
                try:
                    loop.run_until_complete(self._main())
                except Exception:    # never half-dead: the VEN starts over (a new client, a new registration)
                    self._count("errors")
                    self.registered.clear()
                    log.exception("OpenADR VEN failed; starting it again in %g s", self.cfg.retry_s)
                    try:
                        loop.run_until_complete(asyncio.wait_for(self._stop.wait(), self.cfg.retry_s))
                    except TimeoutError:
                        pass
        finally:
            loop.close()

    def _client(self) -> Any:
        with warnings.catch_warnings():
            # signxml 3 warns at import that DSA is deprecated; OpenADR signs with RSA/ECDSA only
            warnings.filterwarnings("ignore", message=".*DSA.*", module="signxml.*")
            from openleadr import OpenADRClient, enums, utils

        c = self.cfg
        if c.ven_cert is not None:
            log.info("VEN certificate fingerprint %s (give it to the utility)",
                     utils.certificate_fingerprint(Path(c.ven_cert).read_bytes()))
        client = OpenADRClient(ven_name=c.ven_name, vtn_url=c.vtn_url, ven_id=c.ven_id, cert=c.ven_cert,
                               key=c.ven_key, ca_file=c.vtn_ca, vtn_fingerprint=c.vtn_fingerprint,
                               show_fingerprint=False, allow_jitter=False)
        if c.vtn_ca is not None and c.ven_cert is None:
            # openleadr uses ca_file only with a client certificate (else the system's CAs): check the
            # VTN against vtn_ca alone
            _verify_vtn_with(client, c.vtn_ca)
        client.add_handler("on_event", self._on_event)
        client.add_handler("on_update_event", self._on_event)
        every = timedelta(seconds=c.report_s)
        common = dict(measurement="REAL_POWER", unit="W", scale="k", report_specifier_id="tclfleet-telemetry",
                      report_duration=every, sampling_rate=every)
        client.add_report(self._report("p_agg"), resource_id="p_agg", r_id="p_agg",
                          reading_type=enums.READING_TYPE.DIRECT_READ, **common)
        client.add_report(self._report("offer_down"), resource_id="offer_down", r_id="offer_down",
                          reading_type=enums.READING_TYPE.PROJECTED, **common)
        client.add_report(self._report("offer_up"), resource_id="offer_up", r_id="offer_up",
                          reading_type=enums.READING_TYPE.PROJECTED, **common)
        client.add_report(self._report("baseline"), resource_id="baseline", r_id="baseline",
                          reading_type=enums.READING_TYPE.DERIVED, **common)
        return client

    async def _main(self) -> None:
        assert self._stop is not None
        house = asyncio.ensure_future(self._housekeeping())
        try:
            while not self._stop.is_set():
                client = self._client()
                try:
                    await client.run()
                except Exception as e:      # a VTN that answers garbage must not stop the coordinator
                    log.warning("OpenADR registration with %s failed: %s: %s", self.cfg.vtn_url,
                                e.__class__.__name__, e)
                if client.registration_id:
                    self.ven_id = client.ven_id
                    self._count("registered")
                    log.info("OpenADR VEN %r registered with %s as venID %s", self.cfg.ven_name, self.cfg.vtn_url,
                             client.ven_id)
                    self.registered.set()
                    await self._stop.wait()
                    await _quietly(client.stop())
                    break
                self._count("register_failed")
                log.warning("OpenADR VTN %s did not register VEN %r; retrying in %g s", self.cfg.vtn_url,
                            self.cfg.ven_name, self.cfg.retry_s)
                await _quietly(client.stop())
                try:
                    await asyncio.wait_for(self._stop.wait(), self.cfg.retry_s)
                except TimeoutError:
                    pass
        finally:
            house.cancel()

    async def _housekeeping(self) -> None:
        """Forget events that have ended (logged once each)."""
        while True:
            await asyncio.sleep(1.0)
            for eid in self.dispatch.prune(time.time()):
                self._count("completed")
                log.info("OpenADR event %s completed", eid)

    def _report(self, what: str):
        def value() -> float:
            try:
                if what == "p_agg":
                    v = self.coord.p_agg()
                else:
                    st = fleet_status(self.coord)
                    v = {"baseline": st.baseline_kW, "offer_down": st.offer_down, "offer_up": st.offer_up}[what]
                self.report_samples += what == "p_agg"
                return float(v) if v is not None else 0.0
            except Exception:        # a report callback must never take the client down
                self._count("report_errors")
                log.exception("OpenADR report %s failed", what)
                return 0.0
        return value

    async def _on_event(self, event: dict) -> str:
        """openleadr's on_event / on_update_event: never raises (an exception would opt out silently)."""
        try:
            return self.handle_event(event)
        except Exception:
            self._count("errors")
            log.exception("OpenADR event handling failed; opting out")
            return "optOut"

    # ------------------------------------------------------------------ decisions (any thread)
    def handle_event(self, event: dict, now: float | None = None) -> str:
        """Validate, decide and (when accepted) install one event; returns the opt type."""
        now = time.time() if now is None else now
        eid = _event_id(event)
        mod = _modification(event)
        try:
            plan = parse_event(event, now, self.cfg.shed_levels, self.cfg.max_intervals)
            if not plan.cancelled and not self.dispatch.has(plan.event_id) \
                    and len(self.dispatch.events()) >= self.cfg.max_events:
                raise EventError("too_many_events", f"{self.cfg.max_events} events accepted already (max_events)")
        except EventError as e:
            self._count(f"refused_{e.reason}")
            log.warning("OpenADR event %s (modification %s) refused (%s): %s; the fleet keeps its mode",
                        eid, mod, e.reason, e)
            self._withdraw(eid)
            return self._decided(Decision(now, eid, mod, "optOut", str(e), refused=e.reason))
        if plan.cancelled:
            self._uncommit(plan.event_id, now)
            if self.dispatch.remove(plan.event_id):
                self._count("cancelled")
                self._wake()
                log.info("OpenADR event %s cancelled by the VTN: withdrawn", plan.event_id)
                return self._decided(Decision(now, eid, mod, "optIn", "cancelled: withdrawn"))
            self._count("refused_cancelled")
            log.warning("OpenADR event %s cancelled but never accepted: ignored", plan.event_id)
            return self._decided(Decision(now, eid, mod, "optOut", "cancellation of an event not accepted",
                                          refused="cancelled"))
        failing = getattr(self.coord, "publish_failing_since", None)
        if failing is not None:
            opt, reason = "optOut", f"the coordinator cannot publish commands (failing for {time.monotonic() - failing:.0f} s)"
        else:
            opt, reason = decide(plan, fleet_status(self.coord), self.cfg.hold_s, now, self._others(plan.event_id, now),
                                 self.cfg.budget_s, self.cfg.budget_window_s)
        if opt == "optIn":
            self.dispatch.put(plan.event_id, plan.points)
            self._commit(plan, now)
            self._count("opt_in")
            self._wake()
            log.info("OpenADR event %s (%s, %s to %s) opted in: %s", eid, plan.signal, _iso(plan.start),
                     _iso(plan.end), reason)
        else:
            self._count("opt_out")
            log.warning("OpenADR event %s (%s) opted out: %s", eid, plan.signal, reason)
            self._withdraw(eid)
        return self._decided(Decision(now, eid, mod, opt, reason, plan.signal))

    # ------------------------------------------------------------------ the budget's bookkeeping
    def _played(self, spans: list[tuple[float, float]], now: float) -> list[tuple[float, float]]:
        return [(a, min(b, now)) for a, b in spans if a < now]

    def _others(self, eid: str, now: float) -> list[tuple[float, float]]:
        """Regulated stretches of every accepted event but ``eid`` (of which only what was played)."""
        horizon = now - self.cfg.budget_window_s / max(self.coord.cfg.speedup, 1e-9)
        with self._lock:
            for k in list(self._committed):
                self._committed[k] = [(a, b) for a, b in self._committed[k] if b > horizon]
                if not self._committed[k]:
                    del self._committed[k]
            out = [x for k, v in self._committed.items() if k != eid for x in v]
            out += self._played(self._committed.get(eid, []), now)
        return out

    def _commit(self, plan: EventPlan, now: float) -> None:
        asks = [(max(p.start, now), p.end) for p in plan.points
                if p.end > now and not (p.kind != "target_kw" and p.value == 0)]
        with self._lock:
            self._committed[plan.event_id] = self._played(self._committed.get(plan.event_id, []), now) + asks

    def _uncommit(self, eid: str, now: float) -> None:
        with self._lock:
            if eid in self._committed:
                self._committed[eid] = self._played(self._committed[eid], now)

    def _withdraw(self, eid: str) -> None:
        # a modification we answer optOut to: the VTN no longer counts on the event, so its earlier
        # accepted version is not played either (a new event was never in the dispatch: no change)
        self._uncommit(eid, time.time())
        if self.dispatch.remove(eid):
            self._count("withdrawn")
            self._wake()
            log.warning("OpenADR event %s withdrawn: its modification was opted out", eid)

    def _decided(self, d: Decision) -> str:
        with self._lock:
            self.decisions.append(d)
            del self.decisions[:-1000]
        return d.opt

    def _count(self, what: str) -> None:
        self.coord.count("openadr_" + what)

    def _wake(self) -> None:
        # a control item: the coordinator thread re-reads the dispatch at once
        self.coord.intake.inbox.put(("wake",))


def _event_id(event: Any) -> str:
    try:
        return str(event["event_descriptor"]["event_id"])
    except Exception:
        return "?"


def _modification(event: Any) -> int:
    try:
        return int(event["event_descriptor"].get("modification_number", 0))
    except Exception:
        return -1


def _iso(ts: float) -> str:
    return datetime.fromtimestamp(ts, UTC).isoformat(timespec="seconds")


def _verify_vtn_with(client: Any, ca_file: str) -> None:
    """Make ``client`` (an openleadr ``OpenADRClient`` without a client certificate) check the VTN's
    TLS certificate against ``ca_file`` only."""
    import ssl

    import aiohttp

    async def ensure() -> None:
        if not client.client_session:
            ctx = ssl.create_default_context(cafile=ca_file)   # this bundle only, not the system's CAs
            client.client_session = aiohttp.ClientSession(
                connector=aiohttp.TCPConnector(ssl=ctx), headers={"content-type": "application/xml"},
                timeout=aiohttp.ClientTimeout(sock_connect=5, sock_read=10))

    client._ensure_client_session = ensure


async def _quietly(coro: Any) -> None:
    try:
        await coro
    except Exception:
        pass
