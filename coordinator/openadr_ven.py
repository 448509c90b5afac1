"""OpenADR 2.0b VEN inside the coordinator: a utility's events become regulation set points.

``tclfleet coordinator --openadr-vtn URL --ven-name NAME`` runs an `openleadr
<https://openleadr.org>`_ client (the ``[openadr]`` extra) in its own thread with its own asyncio
loop. It registers with the VTN, polls it for events, answers each with ``optIn`` or ``optOut``
and reports the fleet's telemetry back. It never commands the fleet itself: an accepted event
becomes :class:`coordinator.dispatch.SetPoint` s in the coordinator's :class:`~coordinator.dispatch.Dispatch`,
and the coordinator thread, which still signs every command and signal frame, regulates at
their ``r`` while one is active and returns to its configured mode after. The events themselves (signal mapping, the opt-in rule, the budget) are
:mod:`coordinator.openadr_events`; the settings :mod:`coordinator.openadr_config`.

Beyond the opt-in rule, at most ``max_events`` events are held at once (refused
``too_many_events``), and while the coordinator cannot publish commands (e.g. a full disk) every
event is opted out.

**Refused** (optOut, logged, counted ``openadr_refused_<reason>``; the dispatch is not touched,
so the fleet keeps its last valid mode): an event :func:`~coordinator.openadr_events.parse_event`
refuses, a cancellation of an event never accepted. A cancellation of an accepted event withdraws
it, and so does an optOut to a modification of one (the VTN no longer counts on it; counted
``openadr_withdrawn``).

Reports (one ``TELEMETRY_USAGE`` report, real power in kW, every ``report_s``): ``p_agg`` (Direct
Read: eq. (2), the live agents that are ON), ``offer_down`` / ``offer_up`` (Projected: the
capacity the fleet can shed / add and hold, 0 while unknown), ``baseline`` (Derived: Σ P d).
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
import warnings
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

from .dispatch import Dispatch
from .openadr_config import VenConfig
from .openadr_events import EventError, EventPlan, decide, fleet_status, parse_event

# the logger of coordinator.openadr_config (which gives it a handler)
log = logging.getLogger("coordinator.openadr")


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
