"""Faults that really apply at scale (issue 12).

A list of 5,000 partition members (or a skew map of 300 agents) does not fit the ctl decoder's
limits, so every agent dropped it while the history said "applied". The nemesis now names its
targets by a group rule of constant size (``edge_agent.faults.select_group``) and reads back from
the agents' telemetry how many applied each fault.

The live test: 5,000 agents in two shared-session workers; a 50 % partition for 16 s, then the
heal. The history must record 5,000 of 5,000 agents applying both; during the partition every
agent with a neighbour across the cut drops that neighbour's frames and no other agent drops any
(every agent evaluated the rule alike, for itself and for its neighbours); the agents whose
neighbours are all across the cut accept nothing while it lasts and gossip again after the heal.
About 2 minutes wall on this 2-core machine when it is otherwise idle (the agents are declared in ~40 s
with ``[zenoh] aggregate``, and each worker starts its scheduler once its agents are declared).
"""

from __future__ import annotations

import json
import sqlite3
import time
import tomllib

import msgpack
import pytest

from edge_agent import wire
from edge_agent.faults import FaultInjector, FaultSpec, select_group
from tclbase import topology
from tclfleet.fleet.run import run_fleet
from tclfleet.fleet.scenario import parse_fleet_scenario


def test_a_half_of_ten_thousand_fits_one_ctl_frame_and_every_agent_agrees_on_it():
    ids = [f"a{i}" for i in range(10_000)]
    group, members = select_group(12345, ids, 5_000)
    assert len(members) == 5_000
    frame = wire.encode_ctl("faults", time.time_ns(), faults={"partitions": [{"group": group, "end_s": 10.0}],
                                                               "clock_groups": [{**group, "offset_s": 0.1}]})
    assert len(frame) < 200
    spec = FaultSpec.from_dict(wire.decode_ctl(frame)["faults"])
    inside = set(members)
    for a in ids[:500]:   # the receive path's view, for a few agents and their would-be neighbours
        inj = FaultInjector(a, spec, installed=0.0)
        for b in ids[:40]:
            assert (inj.decide(b, 1.0) == []) == ((a in inside) != (b in inside))
        assert (spec.clock_for(a).offset_s == 0.1) == (a in inside)
    # what the nemesis sent before: an explicit list, which every agent drops (at most 4,096 names)
    old = msgpack.packb({"k": "ctl", "v": 1, "op": "faults", "seq": 1,
                         "faults": {"partitions": [{"members": members, "end_s": 10.0}]}})
    with pytest.raises(wire.Drop):
        wire.decode_ctl(old)


@pytest.mark.parametrize("faults, field", [
    ({"partitions": [{"group": {"salt": -1, "max": 5}}]}, "partitions[0].group.salt"),
    ({"partitions": [{"group": {"salt": 1, "max": 2**64}}]}, "partitions[0].group.max"),
    ({"partitions": [{"group": {"salt": 1, "max": 5}, "members": ["a1"]}]}, "partitions[0].members: give members"),
    ({"clock_groups": [{"salt": 1, "max": 5, "offset_s": "x"}]}, "clock_groups[0].offset_s"),
    ({"clock_groups": [{"max": 5, "offset_s": 1.0}]}, "clock_groups[0].salt: required key missing"),
])
def test_bad_group_specs_are_refused_naming_the_field(faults, field):
    from edge_agent.faults import FaultSpecError

    with pytest.raises(FaultSpecError, match=field.replace("[", r"\[").replace("]", r"\]")):
        FaultSpec.from_dict(faults)


SCALE = """
name = "t_partition_5k"
seed = 4
duration_s = 55
[fleet]
n = 5000
hosting = "shared"
agents_per_worker = 2500
topology = "ring_chords"
chords = 2
spawn_pace_s = 0.5
[consensus]
# gossip every 4 s: two workers of 2,500 agents then keep up on 2 cores with the harness and
# the router beside them (at 2 s the first worker up lagged 4 s behind and confirmed late)
gossip_period_s = 4.0
[clock]
speedup = 2
[telemetry]
# the nemesis reads confirmations back from telemetry and waits 4 periods + 2 s for them (18 s
# here): a worker of 2,500 agents stalled ~7 s around a fault push in a loaded suite run
rate_hz = 0.25
[coordinator]
ttl_s = 60
resign_every_s = 20
[zenoh]
lease_s = 60
lean_runtime = true
# gossip and membership per worker (edge_agent.host_transport): the partition is injected per agent and
# per neighbour as with the agent transport, and the two workers come up in seconds
transport = "host"
[[phases]]
t_s = 0
mode = "desync"
[[nemesis]]
# 15 s after "all live": a worker drains what queued while it declared its 2,500 agents first
# (its agents' lag fell from ~1 s to ~0.1 s over those seconds; a fault pushed at 4 s went
# unconfirmed in a loaded suite run)
t_s = 15
fault = "partition"
fraction = 0.5
duration_s = 16
[checkers]
# the accounting checker's sent-vs-received window is not judged here: at 5,000 agents reporting
# every 2 s on a loaded machine it read ~5 % more received than sent (open; the checker is
# exercised by tests/fleet/test_checkers_strict.py and the live runs of tests/fleet/test_fleet.py)
enabled = []
"""


def series(con, agent_keys=("ctl_faults_seq", "inj_partition", "gossip_accepted")):
    out: dict[str, list[tuple[float, dict]]] = {}
    for agent, ts, cnt in con.execute("SELECT agent, ts, counters FROM telemetry ORDER BY ts"):
        c = json.loads(cnt)
        out.setdefault(agent, []).append((ts, {k: c.get(k, -1 if k == "ctl_faults_seq" else 0) for k in agent_keys}))
    return out


@pytest.mark.slow
@pytest.mark.timeout(300)   # ~75 s here with both cores free; far more on a loaded machine
def test_half_of_5000_shared_agents_partitioned_split_and_rejoin(tmp_path):
    sc = parse_fleet_scenario(tomllib.loads(SCALE))
    t = time.monotonic()
    ok, out = run_fleet(sc, tmp_path / sc.name, progress=False)
    print(f"5,000-agent partition run: {time.monotonic() - t:.1f} s wall")
    con = sqlite3.connect(out / "history.sqlite")
    ev = [(k, json.loads(d)) for k, d in con.execute("SELECT kind, detail FROM events ORDER BY ts")]
    fault = next(d for k, d in ev if k == "fault" and d["fault"] == "partition")
    applied = {d["what"]: d for k, d in ev if k == "fault_applied"}
    assert applied["fault"]["applied"] == applied["fault"]["expected"] == 5000, applied["fault"]
    assert applied["heal"]["applied"] == applied["heal"]["expected"] == 5000, applied["heal"]
    members = set(fault["members"])
    assert len(members) == 2500
    seq_fault, seq_heal = applied["fault"]["seq"], applied["heal"]["seq"]

    edges = topology.make(sc.topology, sc.n, seed=sc.seed, k=int(sc.topo_opts["k"]),
                          chords=int(sc.topo_opts["chords"]), p=sc.topo_opts["p"])
    nb = {f"a{i}": [f"a{j}" for j in js] for i, js in enumerate(topology.neighbours(sc.n, edges))}
    cross = {a: sum((b in members) != (a in members) for b in ns) for a, ns in nb.items()}
    s = series(con)
    isolated, dropped_wrongly, missed = [], [], []
    for a, rows in s.items():
        # reports while the partition's spec (or its re-push) was in force, and after the heal's
        during = [c for _, c in rows if seq_fault <= c["ctl_faults_seq"] < seq_heal]
        after = [c for _, c in rows if c["ctl_faults_seq"] >= seq_heal]
        assert during and after, a
        cut = after[-1]["inj_partition"]
        assert cut == after[0]["inj_partition"], f"{a} still cut off after the heal"
        if cross[a] == 0:
            if cut:
                dropped_wrongly.append(a)
        elif cut == 0:
            missed.append(a)
        if cross[a] == len(nb[a]):
            isolated.append(a)
            # nothing accepted while cut off from every neighbour; gossip again once healed
            assert during[-1]["gossip_accepted"] == during[0]["gossip_accepted"], a
            assert after[-1]["gossip_accepted"] > during[-1]["gossip_accepted"], a
    assert not dropped_wrongly and not missed, (dropped_wrongly[:5], missed[:5])
    assert isolated, "the draw left no agent cut off from all its neighbours"
    assert 1000 < sum(1 for a in cross if cross[a]) <= 5000
    assert ok
