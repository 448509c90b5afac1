"""OpenADR 2.0b end to end: an openleadr VTN on loopback, ``tclfleet coordinator --openadr-vtn`` as a
real process, a live fleet of 50 agents over a real Zenoh router.

The coordinator is started *without* ``--regulate``: it desynchronises the fleet and regulates
only while an accepted event is active. What is checked:

* bad events (expired, payload out of range, unknown signal name, unsupported signal type) are
  refused — the VTN gets ``optOut`` (an expired event gets no reply, as openleadr does) and the
  coordinator logs why — and no agent ever leaves ``desync``;
* events the fleet cannot hold (beyond the offer the agents report, longer than their holding
  time, beyond the committed capacity) are opted out, with the same guarantee;
* a SIMPLE level-2 shed is opted in and the fleet's P_agg (the agents' own switch states, not the
  coordinator's view) drops by the requested 2/3 of the committed 6 kW while every temperature stays
  inside the comfort band; after the event the fleet returns to ``desync`` and its baseline;
* the VTN received telemetry reports whose values are the coordinator's: P_agg close to the
  agents' and the baseline equal to Σ P d.
"""

from __future__ import annotations

import asyncio
import logging
import re
import subprocess
import sys
import threading
import time
from datetime import UTC, datetime, timedelta

import numpy as np
import pytest

pytest.importorskip("openleadr")

from helpers.zenoh_net import client_factory, free_port  # noqa: E402

from edge_agent.config import AgentConfig  # noqa: E402
from edge_agent.fleetkeys import generate_key, save_key  # noqa: E402
from edge_agent.law import LawConfig  # noqa: E402
from edge_agent.worker import Worker  # noqa: E402
from tclbase import topology  # noqa: E402
from tclfleet.fleet.procs import wait_until  # noqa: E402

N = 50
SPEEDUP = 60.0           # a 320-s TCL cycle takes 5.3 s of wall time
CAP_KW = 6.0             # committed capacity: above what 50 TCLs offer to shed for 600 s (~5 kW), so
                         # a level-3 shed (6 kW) is opted out on the offer and a level-2 one (4 kW) fits
HOLD_S = 600.0           # the agents' [law] reg_hold, fleet s (the default), told to the VEN
FLEET = "oadr"


class VTN:
    """An openleadr VTN in its own thread and event loop; records opt answers and report values."""

    def __init__(self, port: int | None = None) -> None:
        from openleadr import OpenADRServer

        logging.getLogger("openleadr").setLevel(logging.WARNING)   # it logs every poll and report at INFO
        self.port = port or free_port()
        self.opts: dict[str, str] = {}
        self.reports: list[tuple[str, float, float]] = []     # (resource_id, unix s, value)
        self.ven_ids: list[str] = []
        self.loop = asyncio.new_event_loop()
        self.server = OpenADRServer(vtn_id="TESTVTN", http_host="127.0.0.1", http_port=self.port,
                                    requested_poll_freq=timedelta(seconds=1), show_fingerprint=False)
        self.server.add_handler("on_create_party_registration", self._register)
        self.server.add_handler("on_register_report", self._register_report)
        started = threading.Event()
        self.thread = threading.Thread(target=self._run, args=(started,), daemon=True)
        self.thread.start()
        assert started.wait(10)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}/OpenADR2/Simple/2.0b"

    def _run(self, started: threading.Event) -> None:
        asyncio.set_event_loop(self.loop)
        self.loop.run_until_complete(self.server.run())
        started.set()
        self.loop.run_forever()

    def _register(self, info):
        ven_id = "VEN-" + info["ven_name"]
        self.ven_ids.append(ven_id)
        return ven_id, "REG-" + info["ven_name"]

    def _register_report(self, ven_id, resource_id, measurement, unit, scale, min_sampling_interval,
                         max_sampling_interval):
        def got(values, rid=resource_id):
            self.reports += [(rid, dt.timestamp(), float(v)) for dt, v in values]
        return got, min_sampling_interval

    def event(self, name: str, typ: str, intervals: list[tuple[float, float, float]], **kw) -> str:
        """Queue an event for the VEN: intervals of (start unix s, duration s, payload); returns its id."""
        ivs = [{"dtstart": datetime.fromtimestamp(t, UTC), "duration": timedelta(seconds=d), "signal_payload": x}
               for t, d, x in intervals]

        def cb(ven_id, event_id, opt_type):
            self.opts[event_id] = opt_type

        async def add():
            return self.server.add_event(ven_id=self.ven_ids[-1], signal_name=name, signal_type=typ,
                                         intervals=ivs, callback=cb, **kw)
        return asyncio.run_coroutine_threadsafe(add(), self.loop).result(10)

    def stop(self) -> None:
        asyncio.run_coroutine_threadsafe(self.server.stop(), self.loop).result(10)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(10)


class Fleet:
    """50 agents in one shared-session worker, sampled at 10 Hz from their own state."""

    def __init__(self, ep: str, key) -> None:
        rng = np.random.default_rng(3)
        f = rng.uniform(0.0029, 0.0033, N)
        d = rng.uniform(0.422, 0.482, N)
        nb = topology.neighbours(N, topology.ring_chords(N, 2, seed=3))
        # the live regulation settings of tclfleet/scenarios/fleet_regulation.toml
        law = LawConfig(dt=1.0, samples_per_tick=2, lock_gain=0.05, max_rate_dev=0.5, arc_anchor="start",
                        arc_edges="centred", cycle_factor=1.25, reg_hold=HOLD_S)
        self.worker = Worker(client_factory(ep), session_mode="shared").start()
        self.agents = [self.worker.add_agent(AgentConfig(
            id=f"a{i:02d}", fleet=FLEET, neighbours=[f"a{j:02d}" for j in nb[i]], seed=i, f=float(f[i]), d=float(d[i]),
            law=law, speedup=SPEEDUP, telemetry_hz=4.0, totals=True, command_key=key.secret, command_kid=key.kid))
            for i in range(N)]
        self.baseline = sum(a.cfg.P * a.cfg.d for a in self.agents)
        a0 = self.agents[0].cfg
        self.band = (a0.Ts - a0.delta / 2 - law.guard_margin, a0.Ts + a0.delta / 2 + law.guard_margin)
        self.samples: list[tuple[float, float, float, float, frozenset]] = []   # t, P_agg kW, T min, T max, modes
        self._stop = False
        self.thread = threading.Thread(target=self._sample, daemon=True)
        self.thread.start()

    def _sample(self) -> None:
        while not self._stop:
            ag = self.agents
            self.samples.append((time.time(), sum(a.cfg.P * a.law.s for a in ag), min(a.law.T for a in ag),
                                 max(a.law.T for a in ag), frozenset(a.mode for a in ag)))
            time.sleep(0.1)

    def window(self, t0: float, t1: float) -> list[tuple]:
        return [s for s in list(self.samples) if t0 <= s[0] < t1]

    def mean_p(self, t0: float, t1: float) -> float:
        return float(np.mean([s[1] for s in self.window(t0, t1)]))

    def modes(self, t0: float, t1: float) -> set[str]:
        return set().union(*(s[4] for s in self.window(t0, t1)))

    def stop(self) -> None:
        self._stop = True
        self.thread.join(5)
        self.worker.stop()


@pytest.fixture(scope="module")
def setup(router, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("openadr")
    ep = router
    key = generate_key("hmac-sha256", kid="oadr")
    save_key(key, tmp / "fleet.key")
    vtn = VTN()
    log: list[str] = []
    # a plain-HTTP test VTN without a fingerprint is refused unless the file says insecure
    (tmp / "c.toml").write_text(f'[openadr]\nvtn_url = "{vtn.url}"\nven_name = "fleet1"\ninsecure = true\n')
    proc = subprocess.Popen(
        [sys.executable, "-m", "tclfleet.cli", "coordinator", "--config", str(tmp / "c.toml"),
         "--fleet", FLEET, "--command-key", str(tmp / "fleet.key"),
         "--connect", ep, "--speedup", str(SPEEDUP), "--ttl", "10", "--resign", "1", "--store", str(tmp / "store.db"),
         "--capacity-kw", str(CAP_KW), "--openadr-vtn", vtn.url, "--ven-name", "fleet1", "--openadr-report", "1",
         "--openadr-hold", str(HOLD_S), "--duration", "170", "-v"],   # -v: the VEN's INFO lines (opted in) on stderr
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    reader = threading.Thread(target=lambda: log.extend(iter(proc.stdout.readline, "")), daemon=True)
    reader.start()
    fleet = Fleet(ep, key)
    try:
        assert wait_until(lambda: vtn.ven_ids and any(r[0] == "offer_down" and r[2] > 0 for r in vtn.reports), 60), \
            "".join(log)
        # desynchronised and settled: modes all desync and the 10-Hz P_agg steady over a cycle
        assert wait_until(lambda: fleet.modes(time.time() - 1, time.time()) == {"desync"}, 30), "".join(log)
        assert wait_until(lambda: np.std([s[1] for s in fleet.window(time.time() - 6, time.time())]) < 2.5
                          and time.time() - fleet.samples[0][0] > 8, 60)
        yield vtn, fleet, proc, log
    finally:
        fleet.stop()
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(20)
            except subprocess.TimeoutExpired:
                proc.kill()
        reader.join(5)
        vtn.stop()


def _answered(vtn: VTN, ids: list[str], timeout: float = 20) -> bool:
    return wait_until(lambda: all(i in vtn.opts for i in ids), timeout)


def _logged(log: list[str], pattern: str, timeout: float = 10) -> bool:
    rx = re.compile(pattern)
    return wait_until(lambda: any(rx.search(line) for line in list(log)), timeout)


@pytest.mark.timeout(180)
def test_bad_events_are_refused_and_unholdable_ones_opted_out_and_the_fleet_keeps_desync(setup):
    vtn, fleet, proc, log = setup
    now = t0 = time.time()
    hold_wall = HOLD_S / SPEEDUP
    expired = vtn.event("SIMPLE", "level", [(now - 60, 10, 2)])
    refused = {   # reason the VEN refuses it -> event id
        # (a SIMPLE level out of 0..3 never leaves openleadr's VTN: its preflight refuses it)
        "payload": vtn.event("LOAD_CONTROL", "x-loadControlCapacity", [(now + 1, 3, 1.7)]),
        "unsupported_signal": vtn.event("x-unknownSignal", "level", [(now + 1, 3, 2)]),
        "signal_type": vtn.event("LOAD_CONTROL", "x-loadControlSetpoint", [(now + 1, 3, 22.0)]),
    }
    unholdable = {   # what the VEN says -> event id
        "can shed and hold only": vtn.event("SIMPLE", "level", [(now + 1, 3, 3)]),       # 6 kW > the ~5 kW offered
        "longer than the agents hold": vtn.event("SIMPLE", "level", [(now + 1, hold_wall, 1),
                                                                     (now + 1 + hold_wall, hold_wall, 1)]),
        "beyond the committed capacity": vtn.event("LOAD_DISPATCH", "delta", [(now + 1, 3, -10.0)]),
    }
    ids = list(refused.values()) + list(unholdable.values())
    assert _answered(vtn, ids), (vtn.opts, "".join(log))
    assert [vtn.opts[i] for i in ids] == ["optOut"] * len(ids), vtn.opts
    assert expired not in vtn.opts                       # openleadr answers no completed event ...
    assert _logged(log, rf"event {expired} .*refused \(expired\)")   # ... the VEN logs and counts it
    for reason, eid in refused.items():
        assert _logged(log, rf"event {eid} .*refused \({reason}\)"), "".join(log)
    for why, eid in unholdable.items():
        assert _logged(log, rf"event {eid} .*opted out: .*{why}"), "".join(log)
    # the short events' intervals have passed: had any been accepted, the fleet would have regulated
    assert wait_until(lambda: time.time() > now + 5, 10)
    assert fleet.modes(t0, time.time()) == {"desync"}


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_a_shed_event_moves_p_agg_within_comfort_and_the_vtn_gets_reports(setup):
    vtn, fleet, proc, log = setup
    now = time.time()
    before = (now - 8, now)                               # 1.5 TCL cycles of the desynchronised fleet
    start, dur = now + 2, 0.9 * HOLD_S / SPEEDUP          # 540 fleet s: inside the holding time
    eid = vtn.event("SIMPLE", "level", [(start, dur, 2)])
    assert _answered(vtn, [eid]) and vtn.opts[eid] == "optIn", (vtn.opts, "".join(log))
    assert wait_until(lambda: time.time() > start + dur + 4, dur + 20)
    want = -2 / 3 * CAP_KW                                # level 2: 2/3 of the committed capacity
    p0 = fleet.mean_p(*before)
    # from 1 s after the start (signal frames every 2 fleet s, a control tick) to the end: 8 s, 1.5 cycles
    p1 = fleet.mean_p(start + 1.0, start + dur)
    during = fleet.window(start + 1.0, start + dur)
    p2 = fleet.mean_p(start + dur + 1.0, start + dur + 4.0)
    print(f"P_agg before {p0:.2f} kW (baseline {fleet.baseline:.2f}), during {p1:.2f} kW "
          f"(Δ {p1 - p0:+.2f} vs asked {want:+.2f}), after {p2:.2f} kW; T in "
          f"[{min(s[2] for s in during):.2f}, {max(s[3] for s in during):.2f}] °C, band {fleet.band}")
    # 50 TCLs of 1.66 kW: the ask is 2.4 units. The residual error is the ripple not averaged out
    # over 1.5 cycles and the consensus error of the totals (measured ~0.2 kW); 1.2 kW is 0.7 of one
    # unit and 30 % of the ask — a fleet that ignored the event (Δ 0) or shed the whole 6 kW fails.
    assert abs((p1 - p0) - want) < 1.2, (p0, p1, want)
    assert abs(p1 - (fleet.baseline + want)) < 1.2, (p1, fleet.baseline, want)
    assert all(fleet.band[0] <= s[2] and s[3] <= fleet.band[1] for s in during)
    assert fleet.modes(start + 1.0, start + dur - 0.5) == {"regulate"}
    assert fleet.modes(start + dur + 1.5, start + dur + 4.0) == {"desync"}
    assert abs(p2 - fleet.baseline) < 3.0                 # back: a few seconds only, so a coarse bound
    # reports: P_agg every second (the VEN's, from the coordinator's telemetry view) against the
    # agents' own state; the baseline is Σ P d exactly
    rep = [(t, v) for rid, t, v in vtn.reports if rid == "p_agg" and start + 1.0 <= t < start + dur]
    assert len(rep) >= 5
    assert abs(np.mean([v for _, v in rep]) - p1) < 1.5, (rep, p1)
    base = [v for rid, t, v in vtn.reports if rid == "baseline" and t > start]
    assert base and all(abs(v - fleet.baseline) < 1e-6 for v in base), (base[:3], fleet.baseline)
    assert _logged(log, rf"event {eid} .*opted in")


@pytest.mark.timeout(60)
def test_the_ven_retries_registration_until_the_vtn_is_up():
    """A VTN that is not up yet: the VEN counts the failed attempt, retries, registers once it is,
    and its reports reach the VTN (the coordinator is not started: the VEN only reads its view)."""
    from coordinator.dispatch import idle_signal
    from coordinator.openadr_config import VenConfig
    from coordinator.openadr_ven import VEN
    from coordinator.regulate import LiveRegulator
    from coordinator.service import Coordinator
    from coordinator.service_config import CoordinatorConfig

    coord = Coordinator(CoordinatorConfig(fleet="retry", key=generate_key(kid="r")), lambda: None,
                        regulator=LiveRegulator(idle_signal(), capacity_kW=1.0))
    port = free_port()
    ven = VEN(coord, VenConfig(vtn_url=f"http://127.0.0.1:{port}/OpenADR2/Simple/2.0b", ven_name="late",
                               retry_s=0.5, report_s=1, insecure=True)).start()
    vtn = None
    try:
        assert wait_until(lambda: coord.view.counters.get("openadr_register_failed", 0) >= 1, 20)
        assert not ven.registered.is_set()
        vtn = VTN(port=port)
        assert ven.registered.wait(20) and ven.ven_id == "VEN-late"
        assert wait_until(lambda: any(r[0] == "p_agg" and r[2] == 0.0 for r in vtn.reports), 20)   # no agents: 0 kW
    finally:
        ven.stop()
        if vtn is not None:
            vtn.stop()
