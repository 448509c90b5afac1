"""OpenADR events → set points, the opt-in rule, and the dispatch schedule, without a network.

Events are built as openleadr hands them to ``on_event`` (dicts with aware datetimes and
timedeltas); the live path (VTN, coordinator process, agents) is tests/coordinator_net/test_openadr.py."""

from __future__ import annotations

import math
import subprocess
import sys
from datetime import UTC, datetime, timedelta

import pytest

from coordinator.dispatch import Dispatch, SetPoint
from coordinator.openadr_config import VenConfig
from coordinator.openadr_events import EventError, FleetStatus, decide, parse_event

NOW = 1_800_000_000.0


def event(name="SIMPLE", typ="level", intervals=((10, 60, 2),), status="far", measurement=None, eid="e1"):
    sig = {"signal_name": name, "signal_type": typ, "signal_id": "s1",
           "intervals": [{"dtstart": datetime.fromtimestamp(NOW + t, UTC), "duration": timedelta(seconds=d),
                          "signal_payload": x, "uid": i} for i, (t, d, x) in enumerate(intervals)]}
    if measurement is not None:
        sig["measurement"] = measurement
    start = min(t for t, _, _ in intervals)
    return {"event_descriptor": {"event_id": eid, "modification_number": 0, "event_status": status, "priority": 0},
            "active_period": {"dtstart": datetime.fromtimestamp(NOW + start, UTC),
                              "duration": timedelta(seconds=sum(d for _, d, _ in intervals))},
            "event_signals": [sig], "response_required": "always"}


BASE, CAP = 40.0, 6.0          # kW


@pytest.mark.parametrize("name, typ, x, delta_kw", [
    ("SIMPLE", "level", 0, 0.0),
    ("SIMPLE", "level", 1, -2.0),
    ("SIMPLE", "level", 2, -4.0),
    ("SIMPLE", "level", 3, -6.0),
    ("LOAD_DISPATCH", "setpoint", 35.0, -5.0),          # a fleet target, kW
    ("LOAD_DISPATCH", "delta", -3.5, -3.5),
    ("LOAD_DISPATCH", "delta", 2.0, 2.0),
    ("LOAD_CONTROL", "x-loadControlCapacity", 0.9, -4.0),       # run at 90 % of the baseline
    ("LOAD_CONTROL", "x-loadControlPercentOffset", -5.0, -2.0),
    ("LOAD_CONTROL", "x-loadControlLevelOffset", 2, -4.0),      # like SIMPLE level 2
    ("LOAD_CONTROL", "x-loadControlLevelOffset", -1, 2.0),      # one level up: more load
])
def test_signal_mapping(name, typ, x, delta_kw):
    plan = parse_event(event(name, typ, ((10, 60, x),)), NOW)
    (p,) = plan.points
    assert (p.start, p.end) == (NOW + 10, NOW + 70)
    assert math.isclose(p.delta_kw(BASE, CAP), delta_kw, abs_tol=1e-9)
    assert math.isclose(p.r(BASE, CAP), max(-1, min(1, delta_kw / CAP)), abs_tol=1e-9)


def test_load_dispatch_units_and_shed_table():
    mw = {"name": "realPower", "description": "RealPower", "unit": "W", "scale": "M"}
    (p,) = parse_event(event("LOAD_DISPATCH", "delta", ((0, 60, -0.002),), measurement=mw), NOW).points
    assert math.isclose(p.delta_kw(BASE, CAP), -2.0)
    (p,) = parse_event(event(intervals=((0, 60, 1),)), NOW, shed_levels=(0.5, 0.75, 1.0)).points
    assert p.r(BASE, CAP) == -0.5
    with pytest.raises(EventError) as e:
        parse_event(event("LOAD_DISPATCH", "delta", ((0, 60, 1.0),), measurement={**mw, "unit": "Wh"}), NOW)
    assert e.value.reason == "unit"


@pytest.mark.parametrize("ev, reason", [
    (event(intervals=((-100, 60, 2),)), "expired"),
    (event(status="completed"), "expired"),
    (event("ELECTRICITY_PRICE", "price", ((10, 60, 0.3),)), "unsupported_signal"),
    (event("x-foo", "level", ((10, 60, 1),)), "unsupported_signal"),
    (event("SIMPLE", "delta", ((10, 60, 1),)), "signal_type"),
    (event("LOAD_CONTROL", "x-loadControlSetpoint", ((10, 60, 22.0),)), "signal_type"),
    (event("LOAD_DISPATCH", "multiplier", ((10, 60, 1.1),)), "signal_type"),
    (event(intervals=((10, 60, 4),)), "payload"),
    (event(intervals=((10, 60, 1.5),)), "payload"),
    (event(intervals=((10, 60, float("nan")),)), "payload"),
    (event(intervals=((10, 60, "2"),)), "payload"),
    (event("LOAD_DISPATCH", "setpoint", ((10, 60, -1.0),)), "payload"),
    (event("LOAD_CONTROL", "x-loadControlCapacity", ((10, 60, 1.7),)), "payload"),
    (event("LOAD_CONTROL", "x-loadControlPercentOffset", ((10, 60, -250),)), "payload"),
    (event("LOAD_CONTROL", "x-loadControlLevelOffset", ((10, 60, 4),)), "payload"),
    (event(intervals=((10, 60, 1), (40, 60, 2))), "malformed"),      # overlapping intervals
    (event(intervals=((10, -5, 1),)), "malformed"),
    (event(intervals=((10, 0, 1),)), "open_ended"),
    ({"event_descriptor": {"event_id": "x"}}, "malformed"),
    ({"event_descriptor": {"event_id": ""}, "event_signals": []}, "malformed"),
    ("not an event", "malformed"),
])
def test_bad_events_are_refused_with_a_reason(ev, reason):
    with pytest.raises(EventError) as e:
        parse_event(ev, NOW)
    assert e.value.reason == reason, str(e.value)


def test_naive_datetimes_and_wrong_types_are_malformed():
    ev = event()
    ev["event_signals"][0]["intervals"][0]["dtstart"] = datetime(2027, 1, 1)
    with pytest.raises(EventError, match="time zone"):
        parse_event(ev, NOW)
    ev = event()
    ev["event_signals"][0]["intervals"][0]["duration"] = 60
    with pytest.raises(EventError, match="not a duration"):
        parse_event(ev, NOW)


def test_a_cancellation_parses_and_the_most_specific_signal_wins():
    assert parse_event(event(status="cancelled"), NOW).cancelled
    ev = event()
    ev["event_signals"].append({**event("LOAD_DISPATCH", "delta", ((10, 60, -1.0),))["event_signals"][0]})
    plan = parse_event(ev, NOW)
    assert plan.signal == "LOAD_DISPATCH/delta" and plan.points[0].delta_kw(BASE, CAP) == -1.0


ST = FleetStatus(n_live=50, baseline_kW=BASE, capacity_kW=CAP, offer_up=5.5, offer_down=5.0, speedup=10.0)


@pytest.mark.parametrize("ev, st, hold, opt, why", [
    (event(intervals=((10, 60, 2),)), ST, 600, "optIn", "fits"),                 # 4 kW shed, 600 fleet s
    (event(intervals=((10, 60, 0),)), ST, 600, "optIn", "no change"),
    (event(intervals=((10, 60, 3),)), ST, 600, "optOut", "shed and hold only 5.00"),     # 6 kW > 5 kW
    (event("LOAD_DISPATCH", "delta", ((10, 60, 5.2),)), ST, 600, "optIn", "fits"),       # up: 5.2 <= 5.5
    (event("LOAD_DISPATCH", "delta", ((10, 60, 5.6),)), ST, 600, "optOut", "add and hold only"),
    (event("LOAD_DISPATCH", "delta", ((10, 60, -8.0),)), ST, 600, "optOut", "committed capacity"),
    (event(intervals=((10, 61, 2),)), ST, 600, "optOut", "longer than the agents hold"),  # 610 fleet s
    (event(intervals=((10, 40, 2), (50, 30, 1))), ST, 600, "optOut", "longer"),         # one 70-s run
    (event(intervals=((10, 40, 2), (50, 30, 0), (80, 40, 1))), ST, 600, "optIn", "fits"),  # rests between
    (event(intervals=((10, 60, 2),)), FleetStatus(50, BASE, CAP, None, None, 10.0), 600, "optOut", "no offer"),
    (event(intervals=((10, 60, 2),)), FleetStatus(0, 0.0, 0.0, None, None, 10.0), 600, "optOut", "no live"),
])
def test_opt_in_rule(ev, st, hold, opt, why):
    got, reason = decide(parse_event(ev, NOW), st, hold, NOW)
    assert (got, why in reason) == (opt, True), reason


def test_a_running_event_is_judged_on_what_is_left():
    plan = parse_event(event(intervals=((-50, 100, 2),)), NOW)       # 50 s left: 500 fleet s
    assert decide(plan, ST, 600, NOW)[0] == "optIn"
    assert decide(plan, ST, 400, NOW)[0] == "optOut"


def test_dispatch_schedule_newest_event_wins_and_prunes():
    d = Dispatch()
    d.put("a", [SetPoint(NOW, NOW + 100, "r", -0.5, "a")])
    d.put("b", [SetPoint(NOW + 50, NOW + 60, "delta_kw", -1.0, "b")])
    assert d.active(NOW - 1) is None
    assert d.active(NOW + 10).source == "a"
    assert d.active(NOW + 55).source == "b"
    assert d.active(NOW + 70).source == "a"
    assert d.prune(NOW + 80) == ["b"] and d.remove("a") and d.active(NOW + 10) is None
    with pytest.raises(ValueError):
        SetPoint(NOW, NOW, "r", 0.0)
    with pytest.raises(ValueError):
        SetPoint(NOW, NOW + 1, "r", 1.5)
    assert SetPoint(NOW, NOW + 1, "target_kw", 10.0).r(BASE, CAP) == -1.0     # clamped


def test_ven_config_names_the_field(tmp_path):
    ok = dict(vtn_url="http://127.0.0.1:1/OpenADR2/Simple/2.0b", ven_name="v", insecure=True)
    VenConfig(**ok)
    for bad, word in ((dict(vtn_url="ftp://x"), "--openadr-vtn"), (dict(ven_name=" "), "--ven-name"),
                      (dict(ven_cert=str(tmp_path / "c.pem")), "--ven-key"), (dict(report_s=7), "--openadr-report"),
                      (dict(hold_s=-1.0), "--openadr-hold"), (dict(shed_levels=(0.5, 0.2, 1.0)), "shed_levels")):
        with pytest.raises(ValueError, match=word):
            VenConfig(**{**ok, **bad})
    (tmp_path / "c.pem").write_text("x")
    (tmp_path / "k.pem").write_text("x")
    with pytest.raises(ValueError, match="--vtn-ca"):
        VenConfig(**ok, ven_cert=str(tmp_path / "c.pem"), ven_key=str(tmp_path / "k.pem"))


BLOCK_OPENLEADR = """
import importlib.abc, sys
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.partition('.')[0] == 'openleadr':
            raise ModuleNotFoundError(name)
        return None
sys.meta_path.insert(0, Block())
import importlib.util
importlib.util.find_spec = (lambda f: (lambda name, *a: None if name.partition('.')[0] == 'openleadr' else f(name, *a)))(
    importlib.util.find_spec)
from tclfleet.cli import main
sys.exit(main(sys.argv[1:]))
"""


def test_cli_misuse_exits_2_naming_the_flag_or_the_extra(fresh_router, tmp_path):
    from edge_agent.fleetkeys import generate_key, save_key

    save_key(generate_key(kid="k"), tmp_path / "k.key")
    base = ["coordinator", "--fleet", "f", "--command-key", str(tmp_path / "k.key"), "--connect", "tcp/127.0.0.1:1",
            "--store", str(tmp_path / "s.db"), "--duration", "1"]
    exe = [sys.executable, "-m", "tclfleet.cli"]
    r = subprocess.run(exe + base + ["--openadr-vtn", "http://127.0.0.1:1/x"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--ven-name" in r.stderr, r.stderr
    r = subprocess.run(exe + base + ["--openadr-vtn", "vtn.example.com", "--ven-name", "v"], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2 and "--openadr-vtn" in r.stderr, r.stderr
    r = subprocess.run(exe + base + ["--openadr-vtn", "https://vtn/x", "--ven-name", "v", "--ven-cert", "c.pem"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--ven-key" in r.stderr, r.stderr
    (tmp_path / "c.toml").write_text('[openadr]\nvtn_url = "http://127.0.0.1:1/x"\nven_name = "v"\nreport_s = 7\n')
    r = subprocess.run(exe + base + ["--config", str(tmp_path / "c.toml")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "openadr.report_s" in r.stderr, r.stderr
    # without openleadr: the extra is named only when --openadr-vtn is given; the base coordinator runs
    blocked = [sys.executable, "-c", BLOCK_OPENLEADR]
    r = subprocess.run(blocked + base + ["--openadr-vtn", "http://127.0.0.1:1/x", "--ven-name", "v"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "[openadr]" in r.stderr and "pip install" in r.stderr, r.stderr
    r = subprocess.run(blocked + [fresh_router if a == "tcp/127.0.0.1:1" else a for a in base], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0 and "coordinator stopped" in r.stdout, r.stdout + r.stderr


def test_ven_decisions_drive_the_dispatch_and_bad_events_leave_it_alone():
    """The VEN's handler on an (unstarted) coordinator whose view holds 10 agents offering 5 kW."""
    import time as _time

    from coordinator.dispatch import idle_signal
    from coordinator.openadr_ven import VEN
    from coordinator.regulate import LiveRegulator
    from coordinator.service import Coordinator
    from coordinator.service_config import CoordinatorConfig
    from edge_agent.fleetkeys import generate_key

    coord = Coordinator(CoordinatorConfig(fleet="u", key=generate_key(kid="u"), speedup=10.0), lambda: None,
                        regulator=LiveRegulator(idle_signal(), capacity_kW=CAP))
    for i in range(10):
        coord.view.live.add(f"a{i}")
        coord.view.info[f"a{i}"] = {"P": 4.0, "d": 1.0, "fnat": 0.003}                 # Σ P d = 40 kW
        coord.view.latest[f"a{i}"] = {"offer": [5.5, 5.0], "P": 0.0, "s": 0}
    ven = VEN(coord, VenConfig(vtn_url="http://127.0.0.1:1/x", ven_name="v", insecure=True))
    assert coord.dispatch is ven.dispatch
    now = _time.time()
    shift = now - NOW

    def ev(eid, intervals, status="far", mod=0, **kw):
        e = event(intervals=[(t + shift, d, x) for t, d, x in intervals], status=status, eid=eid, **kw)
        e["event_descriptor"]["modification_number"] = mod
        return e

    assert ven.handle_event(ev("ok", [(1, 50, 2)]), now) == "optIn"
    sp = ven.dispatch.active(now + 2)
    assert sp.source == "ok" and sp.r(40.0, CAP) == -2 / 3
    # a bad new event and one the fleet cannot hold leave the accepted one in force
    assert ven.handle_event(ev("bad", [(1, 50, 1.7)], name="LOAD_CONTROL", typ="x-loadControlCapacity"), now) == "optOut"
    assert ven.handle_event(ev("big", [(1, 50, 3)]), now) == "optOut"
    assert ven.dispatch.active(now + 2).source == "ok"
    # an opted-out modification withdraws it; a cancellation of an unknown event is refused
    assert ven.handle_event(ev("ok", [(1, 50, 3)], mod=1), now) == "optOut"
    assert ven.dispatch.active(now + 2) is None
    assert ven.handle_event(ev("ok2", [(1, 50, 1)]), now) == "optIn"
    assert ven.handle_event(ev("ok2", [(1, 50, 1)], status="cancelled", mod=1), now) == "optIn"
    assert ven.dispatch.active(now + 2) is None
    assert ven.handle_event(ev("ghost", [(1, 50, 1)], status="cancelled"), now) == "optOut"
    assert ven.handle_event("garbage", now) == "optOut"
    c = coord.view.counters
    assert (c["openadr_opt_in"], c["openadr_opt_out"], c["openadr_withdrawn"], c["openadr_cancelled"]) == (2, 2, 1, 1)
    assert (c["openadr_refused_payload"], c["openadr_refused_cancelled"], c["openadr_refused_malformed"]) == (1, 1, 1)
    assert ven.summary()["refused"] == 3


def test_a_dispatch_only_regulator_never_moves_a_signals_start(tmp_path):
    """An idle regulator (``--openadr-vtn`` without ``--regulate``) must not persist its start:
    a later ``--regulate pjm`` would resume the hour far past its end (r = 0 for ever)."""
    import json

    from coordinator.dispatch import idle_signal
    from coordinator.regulate import LiveRegulator
    from coordinator.service import Coordinator
    from coordinator.service_config import CoordinatorConfig
    from edge_agent.fleetkeys import generate_key

    seq = tmp_path / "c.seq"
    state = tmp_path / "c.seq.state.json"

    def make():
        cfg = CoordinatorConfig(fleet="u", key=generate_key(kid="u"), seq_file=str(seq))
        return Coordinator(cfg, lambda: None, regulator=LiveRegulator(idle_signal(), capacity_kW=1.0))
    c = make()
    c.regulator.body(100.0, 10.0)           # the first frame sets its start ...
    c._write_state()
    assert "reg_t_start" not in json.loads(state.read_text())   # ... which is not persisted
    state.write_text(json.dumps({"epoch": 5.0, "reg_t_start": 123.0}))    # a real signal's, from an earlier run
    c = make()
    c.regulator.body(1e6, 10.0)
    c._write_state()
    assert json.loads(state.read_text()) == {"epoch": 5.0, "reg_t_start": 123.0}
