"""Unit tests (no network): wire schemas, the fault layer, the consensus state machines, the clock."""

from __future__ import annotations

import math
import random

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from edge_agent import wire
from edge_agent.faults import FaultInjector, FaultSpec, FaultSpecError
from edge_agent.gossip import LaplaceConsensus, RatioConsensus
from edge_agent.lawpath import FleetClock
from tclbase import topology

names = st.from_regex(r"[A-Za-z0-9_.\-]{1,64}", fullmatch=True).filter(lambda s: s not in (".", ".."))
finite = st.floats(min_value=0.0, max_value=1e15, allow_nan=False, allow_infinity=False)


@given(src=names, r=st.integers(0, 2**62), q=st.integers(0, 2**62), y=finite, z=finite,
       ts=st.floats(0.0, 1e11, allow_nan=False))
def test_gossip_roundtrip(src, r, q, y, z, ts):
    assert wire.decode_gossip(wire.encode_gossip(src, r, q, 0, y, z, ts)) == (src, r, q, 0, y, z, ts, None)
    w = [y, -z, 1.5]
    assert wire.decode_gossip(wire.encode_gossip(src, r, q, 0, y, z, ts, w)) == (src, r, q, 0, y, z, ts, w)


def test_gossip_totals_vector_is_bounded_and_ratio_only():
    ok = wire.encode_gossip("a", 1, 1, 0, 1.0, 1.0, 1.0, [0.5] * wire.MAX_TOTALS)
    assert wire.decode_gossip(ok)[-1] == [0.5] * wire.MAX_TOTALS
    for bad, reason in ((wire.encode_gossip("a", 1, 1, 0, 1.0, 1.0, 1.0, [0.5] * (wire.MAX_TOTALS + 1)), "schema"),
                        (wire.encode_gossip("a", 1, 1, 1, 1.0, 1.0, 1.0, [0.5]), "schema"),
                        (wire.encode_gossip("a", 1, 1, 0, 1.0, 1.0, 1.0, [float("nan")]), "nonfinite"),
                        (wire.encode_gossip("a", 1, 1, 0, 1.0, 1.0, 1.0, [2e15]), "range")):
        with pytest.raises(wire.Drop) as e:
            wire.decode_gossip(bad)
        assert e.value.reason in (reason, "size")


def test_ratio_consensus_tracks_changing_extra_values_exactly_under_loss():
    """Regulation totals: values that change while gossip runs (injected), lossy links — every
    agent's estimate converges to the mean of the *current* values."""
    rng = np.random.default_rng(3)
    n = 30
    nb = topology.neighbours(n, topology.make("ring_chords", n, seed=1, chords=1))
    vals = rng.uniform(0, 1, (n, 3))
    nodes = [RatioConsensus(1.0, extra=list(vals[i])) for i in range(n)]
    for k in range(1500):
        if k in (200, 400):   # every agent's totals change (a new state of charge)
            vals = rng.uniform(0, 1, (n, 3))
            for i, node in enumerate(nodes):
                node.inject(list(vals[i]))
        out = []
        for i, node in enumerate(nodes):
            seq, y, z = node.step(len(nb[i]))
            out.append((i, seq, y, z, list(node.sw)))
        for i, seq, y, z, w in out:
            for j in nb[i]:
                if rng.random() < 0.2:
                    continue
                nodes[j].receive(str(i), 0, seq, y, z, w)
    est = np.array([node.extra_estimate for node in nodes])
    assert np.max(np.abs(est - vals.mean(0))) < 1e-9
    assert nodes[0].receive("x", 0, 10**6, 1.0, 1.0, [1.0]) is None and nodes[0].w_ignored == 1


@settings(max_examples=500)
@given(st.binary(max_size=400))
def test_decoders_only_ever_raise_drop(raw):
    for dec in (wire.decode_gossip, wire.decode_telemetry, wire.decode_hello, wire.decode_ctl):
        try:
            dec(raw)
        except wire.Drop:
            pass


@settings(max_examples=300)
@given(st.recursive(st.none() | st.booleans() | st.integers(-2**63, 2**64 - 1) | st.floats() | st.text(max_size=8) |
                    st.binary(max_size=8), lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=4), c,
                                                                                              max_size=10)))
def test_arbitrary_msgpack_objects_are_dropped_not_crashed(obj):
    import msgpack
    raw = msgpack.packb(obj)
    for dec in (wire.decode_gossip, wire.decode_telemetry, wire.decode_hello, wire.decode_ctl):
        with pytest.raises(wire.Drop):
            dec(raw)


@pytest.mark.parametrize("field,value,reason", [
    ("y", math.nan, "nonfinite"), ("y", math.inf, "nonfinite"), ("y", -1.0, "range"), ("r", -1, "range"),
    ("q", True, "schema"), ("v", 2, "version"), ("k", "tm", "kind"), ("src", "a/b", "schema"), ("m", 3, "range"),
])
def test_gossip_rejections(field, value, reason):
    import msgpack
    o = msgpack.unpackb(wire.encode_gossip("a", 1, 1, 0, 1.0, 1.0, 1.0))
    o[field] = value
    with pytest.raises(wire.Drop) as e:
        wire.decode_gossip(msgpack.packb(o))
    assert e.value.reason == reason


def test_hello_and_ctl_roundtrip():
    h = wire.decode_hello(wire.encode_hello("a1", 1.0, 0.003, 0.45, 1.66, ["a2", "a3"], "0.1.0"))
    assert h["nbrs"] == ["a2", "a3"]
    c = wire.decode_ctl(wire.encode_ctl("neighbours", 4, nbrs=["x"]))
    assert c["seq"] == 4
    with pytest.raises(wire.Drop):
        wire.decode_ctl(wire.encode_ctl("neighbours", 4, nbrs=["x", "x"]))


# ------------------------------------------------------------------------------------------ faults
def test_fault_layer_is_seeded_and_statistically_right():
    spec = FaultSpec.from_dict({"seed": 3, "default": {"drop": 0.2, "delay_ms": 50.0, "jitter_ms": 25.0,
                                                       "dup": 0.1, "reorder": 0.05, "reorder_ms": 200.0}})
    a, b = FaultInjector("x", spec, 0.0), FaultInjector("x", spec, 0.0)
    da = [a.decide("y", 1.0) for _ in range(20000)]
    assert da == [b.decide("y", 1.0) for _ in range(20000)]
    assert da != [FaultInjector("z", spec, 0.0).decide("y", 1.0) for _ in range(20000)]  # per-agent stream
    dropped = sum(1 for d in da if not d)
    assert abs(dropped / 20000 - 0.2) < 0.015 and a.counts["inj_drop"] == dropped
    copies = [x for d in da for x in d]
    assert abs(a.counts["inj_dup"] / (20000 - dropped) - 0.1) < 0.015
    normal = [x for x in copies if x < 0.1]
    assert 0.025 <= min(normal) and max(normal) <= 0.075 and abs(np.mean(normal) - 0.05) < 0.002
    assert a.counts["inj_reorder"] == sum(1 for x in copies if x >= 0.2)


def test_fault_specificity_and_partitions():
    spec = FaultSpec.from_dict({"default": {"drop": 0.0}, "agents": {"b": {"drop": 1.0}},
                                "links": [{"src": "a", "dst": "b", "drop": 0.0, "delay_ms": 5.0}],
                                "partitions": [{"members": ["p"], "start_s": 1.0, "end_s": 2.0}]})
    inj = FaultInjector("b", spec, 100.0)
    assert inj.decide("a", 100.0) == [0.005]          # link beats agent
    assert inj.decide("c", 100.0) == []               # agent beats default
    q = FaultInjector("q", spec, 100.0)
    assert q.decide("p", 100.5) == [0.0] and q.decide("p", 101.5) == [] and q.decide("p", 102.0) == [0.0]
    assert q.decide("r", 101.5) == [0.0]              # both outside the partition
    assert q.counts["inj_partition"] == 1


@pytest.mark.parametrize("bad", [{"default": {"drop": 2}}, {"default": {"delay_ms": -1}}, {"zap": 1},
                                 {"default": {"dist": "cauchy"}}, {"links": [{"src": "a"}]},
                                 {"partitions": [{"members": ["a"], "start_s": 3, "end_s": 1}]},
                                 {"clock": {"a": {"offset_s": math.nan}}}, {"seed": -1}])
def test_fault_spec_rejects(bad):
    with pytest.raises(FaultSpecError):
        FaultSpec.from_dict(bad)


def test_clock_offset_and_skew():
    c = FleetClock(epoch=1000.0, speedup=10.0)
    assert c.fleet(1001.0) == 10.0
    c.fault(offset_s=0.5, skew_ppm=1000.0, installed=1000.0)
    assert c.fleet(1001.0) == pytest.approx((1.0 + 0.5 + 1e-3) * 10.0)
    assert c.fleet(c.wall_at(123.0)) == pytest.approx(123.0)


# --------------------------------------------------------------------------- consensus, no network
def _simulate(alg: str, n: int = 40, loss: float = 0.3, max_delay: int = 3, dup: float = 0.1, rounds: int = 600,
              seed: int = 1, kind: str = "ring_chords"):
    """Synchronous rounds over a lossy, delaying, duplicating, reordering channel (in memory)."""
    rng = random.Random(seed)
    f = np.random.default_rng(seed).uniform(0.0029, 0.0033, n)
    nb = topology.neighbours(n, topology.make(kind, n, seed=seed))
    nodes = [RatioConsensus(f[i]) if alg == "ratio" else LaplaceConsensus(f[i], 0.2) for i in range(n)]
    pending: list[tuple[int, int, tuple]] = []
    for k in range(rounds):
        for i, node in enumerate(nodes):
            seq, y, z = node.step(len(nb[i]))
            for j in nb[i]:
                if rng.random() < loss:
                    continue
                for _ in range(2 if rng.random() < dup else 1):
                    pending.append((k + rng.randint(1, max_delay), j, (str(i), node.round, seq, y, z)))
        due = [p for p in pending if p[0] <= k + 1]
        pending = [p for p in pending if p[0] > k + 1]
        rng.shuffle(due)
        for _, j, msg in due:
            nodes[j].receive(*msg)
    return f, np.array([x.estimate for x in nodes])


@pytest.mark.parametrize("kind", sorted(topology.GENERATORS))
def test_ratio_consensus_exact_under_loss_delay_duplication(kind):
    slow = kind in ("ring", "small_world")   # degree 2 and 4 lattices mix slowly
    f, est = _simulate("ratio", n=20 if slow else 40, kind=kind, rounds=2000 if slow else 600)
    assert np.max(np.abs(est - f.mean()) / f.mean()) < 1e-10


def test_laplace_biased_under_the_same_channel():
    f, est = _simulate("laplace")
    assert np.ptp(est) / f.mean() < 1e-8           # it agrees ...
    assert abs(est.mean() - f.mean()) / f.mean() > 1e-5   # ... on the wrong value


def test_round_semantics():
    a = RatioConsensus(1.0, round_=3)
    assert a.receive("b", 2, 5, 1.0, 1.0) == "stale_round"
    assert a.receive("b", 3, 5, 1.0, 1.0) is None
    assert a.receive("b", 3, 5, 1.0, 1.0) == "stale_seq"      # duplicate
    assert a.receive("b", 3, 4, 0.5, 0.5) == "stale_seq"      # overtaken
    assert a.receive("b", 3, 6, 0.5, 0.5) == "non_monotone"
    assert a.receive("b", 4, 1, 0.1, 0.1) is None and a.restarted and a.round == 4 and a.y == 1.0


_field_values = st.one_of(st.none(), st.booleans(), st.integers(-3, 2**63 - 1), st.floats(), st.text(max_size=70),
                          st.binary(max_size=4))


@settings(max_examples=1000)
@given(st.fixed_dictionaries({}, optional={k: _field_values for k in ("k", "v", "src", "r", "q", "m", "y", "z", "ts")}),
       st.data())
def test_gossip_decoder_accepts_exactly_the_declared_frames(d, data):
    """Any mix of good and bad fields: the frame is accepted iff every field is within its
    declaration (``tclbase.schema.frames.Gossip``), and a dropped one names a known reason."""
    import msgpack
    base = {"k": "g", "v": 1, "src": "a", "r": 1, "q": 2, "m": 0, "y": 0.5, "z": 0.25, "ts": 1.0}
    keep = data.draw(st.sets(st.sampled_from(sorted(base))))
    frame = {**{k: v for k, v in base.items() if k in keep}, **d}

    def ok(k, v):
        num = type(v) in (int, float)
        return {"k": v == "g", "v": type(v) is int and v == 1,
                "src": type(v) is str and bool(wire_name(v)),
                "r": type(v) is int and 0 <= v <= wire.MAX_INT, "q": type(v) is int and 0 <= v <= wire.MAX_INT,
                "m": type(v) is int and v == 0, "y": num and 0 <= v <= wire.MAX_SUM,
                "z": num and 0 <= v <= wire.MAX_SUM, "ts": num and wire.TS_MIN <= v <= wire.TS_MAX}[k]
    valid = frame.keys() == base.keys() and all(ok(k, v) for k, v in frame.items())
    try:
        out = wire.decode_gossip(msgpack.packb(frame))
    except wire.Drop as e:
        assert not valid and e.reason in ("malformed", "schema", "range", "nonfinite", "kind", "version", "size")
    else:
        assert valid and out == (frame["src"], frame["r"], frame["q"], 0, float(frame["y"]), float(frame["z"]),
                                 float(frame["ts"]), None)


def wire_name(s: str) -> bool:
    from tclbase.keyexpr import check_name
    try:
        return bool(check_name(s))
    except ValueError:
        return False


def test_the_harness_refuses_a_ctl_frame_the_agents_would_drop_for_size():
    """1,000 neighbour names of 64 characters make a 66 kB frame: refused when encoded, naming
    the op and the size (it was sent, and every agent dropped it as ``size``)."""
    import pytest

    from edge_agent import wire

    names = [f"{i:04d}" + "n" * 60 for i in range(1000)]
    with pytest.raises(ValueError, match=r"op='neighbours' is \d+ B, above the 65536 B"):
        wire.encode_ctl("neighbours", 1, nbrs=names)
    ok = wire.encode_ctl("neighbours", 1, nbrs=names[:900])
    assert wire.decode_ctl(ok)["nbrs"] == names[:900]
