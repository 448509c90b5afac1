"""Bounded before trusted, under a flood: junk at full speed (Zenoh's BLOCK congestion control, so
nothing is lost in transit) at one worker and at the coordinator. Short version of
``benchmarks/bench_flood.py`` (which sends 10⁶ frames)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))

import bench_flood  # noqa: E402

pytestmark = pytest.mark.net


@pytest.mark.slow
def test_flood_at_a_worker_is_bounded_counted_and_consensus_reaches_eps(tmp_path):
    r = bench_flood.flood_worker(30_000, key_dir=tmp_path, stall_s=1.0)   # a stalled scheduler: bounds bind
    assert r["rss_growth_mib"] <= 50, r
    assert r["converged"] and r["err"] < bench_flood.EPS, r
    g, c = r["ghost"], r["cmd"]
    sent = r["sent"]
    # every frame sent was seen, and each was either queued or shed (counted), none lost
    assert g["seen"] == sent[bench_flood.keyexpr.gossip(bench_flood.FLEET, "ghost")] == g["queued"] + g["shed"]
    assert c["seen"] == sent[bench_flood.keyexpr.cmd_state(bench_flood.FLEET)] == c["queued"] + c["shed"]
    assert c["shed"] > 0, "the command key's bound was never reached: the test does not exercise shedding"
    # every queued frame was dropped and counted by every listening agent
    assert r["a0_drop_malformed"] == g["queued"]
    assert set(r["cmd_rx"].values()) == {c["queued"]} and set(r["cmd_rejected"].values()) == {c["queued"]}
    assert r["cmd_applied"] == 0
    assert r["worker"]["rx_frames"] == r["worker"]["rx_queued"] + r["worker"]["overload"]
    assert r["accounted"]


def test_flood_at_the_coordinator_is_bounded_and_counted():
    # an inbox of 20 items: at 200 a fast machine (AMD EPYC) drained 30,000 frames so quickly that
    # one run in two shed nothing (413 shed in the other); at 20 it sheds ~10,000 of them
    r = bench_flood.flood_coordinator(30_000, inbox_items=20)
    assert r["rss_growth_mib"] <= 50, r
    st, cnt = r["inbox"], r["counters"]
    assert st["offered"]["tm"] == r["sent_tm"] and st["offered"]["hello"] == r["sent_hello"]
    assert st["peak_items"] <= 20
    shed = sum(st["shed"].values())
    assert shed > 0 and cnt.get("inbox_shed_tm", 0) + cnt.get("inbox_shed_hello", 0) == shed
    assert cnt.get("tm_dropped", 0) + cnt.get("tm_accepted", 0) + st["shed"].get("tm", 0) == r["sent_tm"]
    assert r["commands_during_flood"] > 0     # the coordinator kept re-signing its command
    assert r["accounted"]
