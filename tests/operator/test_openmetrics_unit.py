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


def metered_tap(lag_s: float, gain: float, span_fleet_s: float = 1100.0, agents: int = 10) -> RecordTap:
    """Signal r(t) = sin(2π t / 400 s) every 2 fleet s; the fleet draws base + gain·cap·r(t − lag),
    split over ``agents`` meters that each report every 5 fleet s, at their own offsets."""
    speedup, epoch, base, cap = 10.0, 1_000_000.0, 100.0, 10.0
    tap = RecordTap(speedup=speedup, epoch=epoch)
    power = lambda t: base + gain * cap * math.sin(2 * math.pi * (t - lag_s) / 400)  # noqa: E731
    events = [(t, "sig", None) for t in range(0, int(span_fleet_s), 2)]
    events += [(off + 5 * k, "tm", i) for i in range(agents) for off in [0.37 * i] for k in range(int(span_fleet_s / 5))]
    energy = [0.0] * agents
    last = [0.0] * agents
    for t, kind, i in sorted(events, key=lambda e: e[0]):
        if kind == "sig":      # the observer's records carry wall ts only
            tap("signal", {"ts": epoch + t / speedup, "r": math.sin(2 * math.pi * t / 400), "cap": cap, "base": base})
            continue
        # exact energy since the last report: ∫ power / agents dt (trapezoid on 0.1-s steps)
        n = max(1, int((t - last[i]) * 10))
        dt = (t - last[i]) / n
        energy[i] += sum(power(last[i] + (j + 0.5) * dt) for j in range(n)) * dt / agents / 3600
        last[i] = t
        tap("telemetry", {"ts": epoch + t / speedup, "frame": {"src": f"a{i}", "t": float(t), "E": energy[i]}})
    tap.now = epoch + span_fleet_s / speedup
    return tap


def test_live_regulation_score_is_metered_and_follows_the_response():
    good, late, flat = metered_tap(0, 1.0), metered_tap(120, 1.0), metered_tap(0, 0.0)
    sg, sl, sf = (t.score(now=t.now) for t in (good, late, flat))
    assert sg["composite"] > 0.97 and sg["precision"] > 0.95 and sg["delay"] == 1.0   # metered: no snapshot ripple
    assert sl["delay"] < 0.75 and sl["composite"] < sg["composite"]
    assert sf["composite"] < 0.5
    short = metered_tap(0, 1.0, span_fleet_s=700)                 # less than 15 fleet minutes: no score
    assert short.score(now=short.now) is None
    assert good.score(now=good.now + 60) is None                   # frames stopped: regulation is over
    # a restarted agent (counter back to 0) neither adds negative energy nor stops the metering
    before = dict(good._bins)
    good("telemetry", {"ts": good.now, "frame": {"src": "a0", "t": 2000.0, "E": 0.0}})
    assert good._bins == before
