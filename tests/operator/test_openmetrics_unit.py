"""coordinator.openmetrics without a network: what the collector computes from an intake, and the
live regulation score of RecordTap."""

from __future__ import annotations

import math

from prometheus_client.registry import CollectorRegistry

from coordinator.intake import Intake
from coordinator.openmetrics import FleetCollector, RecordTap


def frame(P, s, f, cnt, mode="desync", **kw):
    return {"P": P, "s": s, "f": f, "mode": mode, "cnt": cnt, **kw}


def scrape(collector) -> dict:
    reg = CollectorRegistry()
    reg.register(collector)
    out = {}
    for fam in reg.collect():
        for smp in fam.samples:
            assert smp.labels["fleet"] == "f1"
            out[(smp.name, tuple(sorted((k, v) for k, v in smp.labels.items() if k != "fleet")))] = smp.value
    return out


def test_collector_sums_counters_and_survives_a_bad_frame():
    it = Intake("f1")
    it.view.live |= {"a", "b", "c"}
    it.view.latest.update(
        a=frame(1.5, 1, 0.0030, {"cmd_applied": 3, "cmd_rejected_replayed": 1, "drop_stale": 2}, offer=[3.0, 2.0]),
        b=frame(1.5, 0, 0.0033, {"cmd_applied": 2, "drop_stale": 1, "sig_rejected_expired": 4}, offer=[1.0, 4.0]),
        c=frame(2.0, 1, 0.0030, {"cmd_applied": 1}, mode="free"),
        gone=frame(9.0, 1, 9.0, {"cmd_applied": 5}))                # left: its counters stay, its power does not
    it.count("tm_drop_size", 2)
    it.count("inbox_shed_tm")
    m = scrape(FleetCollector(it, commands=lambda: 7))
    assert m[("tclfleet_live_agents", ())] == 3 and m[("tclfleet_p_agg_kw", ())] == 3.5
    assert m[("tclfleet_commands_sent_total", ())] == 7
    assert m[("tclfleet_commands_applied_total", ())] == 11
    assert m[("tclfleet_commands_rejected_total", (("reason", "replayed"),))] == 1
    assert m[("tclfleet_signals_rejected_total", (("reason", "expired"),))] == 4
    assert m[("tclfleet_drops_total", (("reason", "stale"), ("side", "agent")))] == 3
    assert m[("tclfleet_drops_total", (("reason", "tm_drop_size"), ("side", "intake")))] == 2
    assert m[("tclfleet_drops_total", (("reason", "inbox_shed_tm"), ("side", "intake")))] == 1
    assert math.isclose(m[("tclfleet_consensus_spread", ())], 0.0003 / 0.0031)
    assert m[("tclfleet_agents_by_mode", (("mode", "free"),))] == 1
    assert m[("tclfleet_regulation_capacity_kw", (("kind", "offered_up"),))] == 2.0     # median of 3, 1
    assert ("tclfleet_alpha_rad", ()) not in m                       # nothing commanded by this receiver
    assert ("tclfleet_regulation_score", (("part", "composite"),)) not in m
    it.view.latest["c"] = {"P": "bad", "s": 1, "f": 0.003, "mode": "x", "cnt": {}}
    m = scrape(FleetCollector(it))
    assert m[("tclfleet_exporter_errors_total", ())] == 1 and ("tclfleet_p_agg_kw", ()) not in m
    assert m[("tclfleet_commands_applied_total", ())] == 10          # the other families still there (c: none now)


def test_live_regulation_score_follows_the_response():
    def tap_with(lag_s: float, gain: float, span_fleet_s: float = 1000.0) -> RecordTap:
        tap = RecordTap(speedup=10.0)
        t0 = 1_000_000.0
        for k in range(int(span_fleet_s / 2)):                       # a frame every 2 fleet s, 0.2 wall s
            ts = t0 + k * 0.2
            r = math.sin(2 * math.pi * k * 2 / 400)
            tap("signal", {"ts": ts, "r": r, "cap": 10.0, "base": 100.0})
            rl = math.sin(2 * math.pi * (k * 2 - lag_s) / 400)
            tap("sample", {"ts": ts, "p_agg": 100.0 + gain * 10.0 * rl})
        tap.now = ts
        return tap

    good, late, flat = tap_with(0, 1.0), tap_with(120, 1.0), tap_with(0, 0.0)
    sg, sl, sf = (t.score(now=t.now) for t in (good, late, flat))
    assert sg["composite"] > 0.95 and sg["delay"] == 1.0
    assert sl["delay"] < 0.75 and sl["composite"] < sg["composite"]
    assert sf["composite"] < 0.5
    short = tap_with(0, 1.0, span_fleet_s=600)                      # less than 15 fleet minutes: no score
    assert short.score(now=short.now) is None
    assert good.score(now=good.now + 60) is None                    # frames stopped: regulation is over
