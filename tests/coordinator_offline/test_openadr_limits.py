"""OpenADR limits (issue 26): a budget on regulated time per window (chained sheds), caps on events and
intervals, plain HTTP / no fingerprint refused unless ``insecure``, and no opt-in while the coordinator
cannot publish. The VEN's handler on an unstarted coordinator (no network)."""

from __future__ import annotations

import argparse
import random
import time

import pytest

from coordinator.dispatch import idle_signal
from coordinator.openadr_config import VenConfig, ven_settings
from coordinator.openadr_events import max_in_window
from coordinator.openadr_ven import VEN
from coordinator.regulate import LiveRegulator
from coordinator.service import Coordinator
from coordinator.service_config import CoordinatorConfig
from edge_agent.fleetkeys import generate_key
from tclbase.errors import UsageError

from .test_openadr_events import CAP, NOW, event

URL = "http://127.0.0.1:1/x"


def ven_on_fleet(**cfg) -> tuple[VEN, Coordinator]:
    coord = Coordinator(CoordinatorConfig(fleet="u", key=generate_key(kid="u"), speedup=1.0), lambda: None,
                        regulator=LiveRegulator(idle_signal(), capacity_kW=CAP))
    for i in range(10):
        coord.view.live.add(f"a{i}")
        coord.view.info[f"a{i}"] = {"P": 4.0, "d": 1.0, "fnat": 0.003}                 # Σ P d = 40 kW
        coord.view.latest[f"a{i}"] = {"offer": [5.5, 5.0], "P": 0.0, "s": 0}
    return VEN(coord, VenConfig(vtn_url=URL, ven_name="v", insecure=True, **cfg)), coord


def ev(eid, intervals, now):
    shift = now - NOW
    return event(intervals=[(t + shift, d, x) for t, d, x in intervals], eid=eid)


def test_ten_chained_600s_sheds_2s_apart_are_not_all_opted_in():
    ven, coord = ven_on_fleet()
    now = time.time()
    opts = [ven.handle_event(ev(f"shed{k}", [(10 + k * 602, 600, 1)], now), now) for k in range(10)]
    # default budget: 1,200 fleet s regulated in any 3,600 fleet s: two in a row, then nothing until an
    # hour after the first ends (1.7 h of regulation before, 40 min now)
    assert opts == ["optIn"] * 2 + ["optOut"] * 4 + ["optIn"] * 2 + ["optOut"] * 2, opts
    assert "budget" in ven.decisions[-1].reason
    assert coord.view.counters["openadr_opt_out"] == 6
    accepted = [(p.start, p.end) for pts in ven.dispatch.events().values() for p in pts]
    assert max_in_window(accepted, 3600.0) <= 1200.0 + 1e-6
    # the same chain as one event's ten intervals: refused whole
    ven2, _ = ven_on_fleet()
    assert ven2.handle_event(ev("chain", [(10 + k * 602, 600, 1) for k in range(10)], now), now) == "optOut"
    assert "budget" in ven2.decisions[-1].reason
    # what was withdrawn before it was played frees its budget
    ven3, _ = ven_on_fleet()
    assert ven3.handle_event(ev("a", [(10, 600, 1)], now), now) == "optIn"
    assert ven3.handle_event(ev("b", [(700, 600, 1)], now), now) == "optIn"
    assert ven3.handle_event(ev("c", [(1400, 600, 1)], now), now) == "optOut"
    cancel = ev("b", [(700, 600, 1)], now)
    cancel["event_descriptor"].update(event_status="cancelled", modification_number=1)
    assert ven3.handle_event(cancel, now) == "optIn"          # withdrawn
    assert ven3.handle_event(ev("c", [(1400, 600, 1)], now), now) == "optIn"


def test_budget_setting_and_window():
    ven, _ = ven_on_fleet(budget_s=3000.0, budget_window_s=3600.0)
    now = time.time()
    opts = [ven.handle_event(ev(f"s{k}", [(10 + k * 602, 600, 1)], now), now) for k in range(10)]
    assert opts[:5] == ["optIn"] * 5 and opts[5] == "optOut", opts
    with pytest.raises(ValueError, match="budget_s"):
        VenConfig(vtn_url=URL, ven_name="v", insecure=True, budget_s=4000.0, budget_window_s=3600.0)


def test_caps_on_intervals_and_events():
    ven, coord = ven_on_fleet(max_events=2, max_intervals=8)
    now = time.time()
    assert ven.handle_event(ev("many", [(10 + k * 5, 4, 1) for k in range(9)], now), now) == "optOut"
    assert coord.view.counters["openadr_refused_too_many_intervals"] == 1
    assert ven.handle_event(ev("e1", [(10, 60, 1)], now), now) == "optIn"
    assert ven.handle_event(ev("e2", [(100, 60, 1)], now), now) == "optIn"
    assert ven.handle_event(ev("e3", [(200, 60, 1)], now), now) == "optOut"
    assert coord.view.counters["openadr_refused_too_many_events"] == 1
    assert ven.handle_event(ev("e2", [(100, 30, 1)], now), now) == "optIn"    # a modification of a held one: fine
    # the default cap: a schedule of 10,000 intervals is refused, not installed
    ven2, c2 = ven_on_fleet()
    assert ven2.handle_event(ev("huge", [(10 + k * 2, 1, 0) for k in range(10_000)], now), now) == "optOut"
    assert c2.view.counters["openadr_refused_too_many_intervals"] == 1 and not ven2.dispatch.events()


def test_no_opt_in_while_the_coordinator_cannot_publish():
    ven, coord = ven_on_fleet()
    now = time.time()
    coord.publish_failing_since = time.monotonic() - 3
    assert ven.handle_event(ev("e", [(10, 60, 1)], now), now) == "optOut"
    assert "cannot publish" in ven.decisions[-1].reason and not ven.dispatch.events()
    coord.publish_failing_since = None
    assert ven.handle_event(ev("e", [(10, 60, 1)], now), now) == "optIn"


def test_plain_http_or_no_fingerprint_needs_the_insecure_flag(tmp_path):
    fp = "AB:" * 9 + "CD"
    with pytest.raises(ValueError, match="plain HTTP.*insecure = true"):
        VenConfig(vtn_url=URL, ven_name="v", vtn_fingerprint=fp)
    with pytest.raises(ValueError, match="--vtn-fingerprint.*insecure = true"):
        VenConfig(vtn_url="https://127.0.0.1:1/x", ven_name="v")
    VenConfig(vtn_url="https://127.0.0.1:1/x", ven_name="v", vtn_fingerprint=fp)
    VenConfig(vtn_url=URL, ven_name="v", insecure=True)
    # the CLI: a one-line error naming the flag (exit 2), and the [openadr] table's insecure = true
    ns = argparse.Namespace(config=None, openadr_vtn=URL, ven_name="v", ven_id=None, ven_cert=None, ven_key=None,
                            vtn_ca=None, vtn_fingerprint=None, openadr_hold=None, openadr_report=None)
    with pytest.raises(UsageError, match="plain HTTP"):
        ven_settings(ns)
    (tmp_path / "c.toml").write_text(f'[openadr]\nvtn_url = "{URL}"\nven_name = "v"\ninsecure = true\n'
                                     'budget_s = 900\nmax_events = 4\n')
    cfg = ven_settings(argparse.Namespace(**{**vars(ns), "config": str(tmp_path / "c.toml")}))
    assert cfg.insecure and cfg.budget_s == 900 and cfg.max_events == 4 and cfg.max_intervals == 96


def test_max_in_window_matches_brute_force():
    rng = random.Random(4)
    for _ in range(200):
        spans = []
        for _ in range(rng.randint(0, 8)):
            a = rng.uniform(0, 100)
            spans.append((a, a + rng.uniform(0, 20)))
        w = rng.uniform(1, 50)
        grid = [i * 0.05 for i in range(-1000, 2400)]
        covered = set()
        for a, b in spans:
            covered.update(i for i in range(int(a / 0.05), int(b / 0.05)))
        brute = max((sum(1 for k in range(int(t / 0.05), int((t + w) / 0.05)) if k in covered) * 0.05
                     for t in grid[::10]), default=0.0)
        got = max_in_window(spans, w)
        assert got >= brute - 0.2 and got <= w + 1e-9, (spans, w, got, brute)
