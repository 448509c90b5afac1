"""The intake (coordinator/intake.py) shared by the coordinator and the fleet harness's observer:
validation by the wire, drop counting, the latest-frame table, the live set, P bounded by the
rated P, P_agg as eq. (2) — and both users recording the same frames into the same store schema.
No network: the queued items the Zenoh callbacks would produce are fed in directly."""

from __future__ import annotations

import time

import pytest

from coordinator.intake import Intake
from coordinator.service import Coordinator
from coordinator.service_config import CoordinatorConfig
from coordinator.store import TelemetryStore
from edge_agent import wire
from edge_agent.envelope import CommandSigner
from edge_agent.fleetkeys import generate_key
from tclbase import keyexpr
from tclfleet.fleet.history import History
from tclfleet.fleet.observer import Observer

FLEET = "ik"


def tm(agent: str, s: int, P: float, t: float = 1.0, **kw) -> bytes:
    return wire.encode_telemetry({
        "src": agent, "ts": 1.7e9, "t": t, "s": s, "T": 25.0, "f": 0.003, "fnat": 0.003, "P": P, "mode": "desync",
        "alpha": 0.5, "slot": 0, "guard": 0, "ovr": 0, "cons": {"y": 0.003, "z": 1.0, "r": 1, "D": 2, "est": 0.003},
        "cnt": {"rx": 1}, "duty": 0.5, "dnat": 0.5, "Prated": 1.66, "lock": 0, "offer": [0.0, 0.0], "E": 0.0, **kw})


def wire_reason(raw: bytes) -> str:
    with pytest.raises(wire.Drop) as e:
        wire.decode_telemetry(raw)
    return e.value.reason


def items() -> list[tuple]:
    """What the Zenoh callbacks queue: liveliness, a hello, good and bad telemetry, a leave."""
    k = lambda a: keyexpr.telemetry(FLEET, a)  # noqa: E731
    return [
        ("alive", keyexpr.alive(FLEET, "a1"), True, 1.0),
        ("alive", keyexpr.alive(FLEET, "a2"), True, 1.1),
        ("alive", keyexpr.alive(FLEET, "a4"), True, 1.15),
        ("alive", "tclfleet/other/alive/a9", True, 1.2),                     # not this fleet's key
        ("hello", keyexpr.hello(FLEET, "a1"), wire.encode_hello("a1", 1.7e9, 0.003, 0.5, 2.0, ["a2"], "t"), 1.3),
        ("tm", k("a1"), tm("a1", 1, 2.0), 2.0),
        ("tm", k("a2"), tm("a2", 0, 0.0), 2.1),
        ("tm", k("a2"), tm("a1", 1, 2.0), 2.2),                              # src is not the key's agent
        ("tm", k("a3"), b"\xc1junk", 2.3),                                   # not msgpack
        ("tm", k("a3"), tm("a3", 1, float("nan")), 2.35),                    # not finite
        ("tm", k("a1"), tm("a1", 1, 50.0, t=2.0), 2.4),                      # above a1's rated 2 kW: clamped
        ("tm", k("a3"), tm("a3", 1, 1.0), 2.5),                              # a3 is not live
        ("tm", k("a4"), tm("a4", 0, 1.5), 2.55),                             # claims power while OFF
        ("alive", keyexpr.alive(FLEET, "a2"), True, 2.6),                       # no change
        ("alive", keyexpr.alive(FLEET, "a2"), False, 3.0),
    ]


def test_intake_validates_counts_and_samples_eq2():
    recs = []
    it = Intake(FLEET, sink=lambda kind, rec: recs.append((kind, rec)))
    changed = [it.handle(ev) for ev in items()]
    assert changed == [True, True, True, False, False] + [False] * 8 + [False, True]
    c = it.view.counters
    assert c["tm_accepted"] == 5 and c["tm_dropped"] == 3
    bad = [wire_reason(b"\xc1junk"), wire_reason(tm("a3", 1, float("nan")))]   # the wire's reasons, counted
    assert {k: v for k, v in c.items() if k.startswith("tm_drop_")} == {
        "tm_drop_src_mismatch": 1, **{f"tm_drop_{r}": bad.count(r) for r in bad}}
    assert c["tm_p_over_rated"] == 1 and c["alive_bad_key"] == 1 and c["info_from_telemetry"] == 3
    assert it.view.live == {"a1", "a4"} and set(it.view.latest) == {"a1", "a2", "a3", "a4"}
    assert it.view.info["a1"] == {"P": 2.0, "d": 0.5, "fnat": 0.003}
    assert it.view.latest["a1"]["P"] == 2.0 and it.view.latest["a1"]["t"] == 2.0
    # eq. (2): the live agents that are ON — a1 (clamped to 2 kW); not a3 (not live), not a4 (OFF)
    assert it.p_agg() == 2.0
    smp = it.sample(ts=9.0)
    assert smp == {"ts": 9.0, "p_agg": 2.0, "n_live": 2, "n_reporting": 2}
    kinds = [k for k, _ in recs]
    assert kinds.count("membership") == 4 and kinds.count("telemetry") == 5
    assert recs[0] == ("membership", {"ts": 1.0, "agent": "a1", "event": "join"})
    tms = [r for k, r in recs if k == "telemetry"]
    assert [r["ts"] for r in tms] == [2.0, 2.1, 2.4, 2.5, 2.55] and tms[2]["frame"]["P"] == 2.0
    with pytest.raises(ValueError):
        it.handle(("cmd", b"", 0.0))


def test_a_failing_sink_is_counted_not_fatal():
    def sink(kind, rec):
        raise RuntimeError("disk full")
    it = Intake(FLEET, sink=sink)
    for ev in items()[:6]:
        it.handle(ev)
    assert it.view.counters["sink_errors"] == 4 and it.view.counters["tm_accepted"] == 1


def test_coordinator_and_observer_take_in_and_record_alike(tmp_path):
    """The same frames through the coordinator (its store sink) and the harness's observer (its
    write-behind history) end up as the same rows, counters and P_agg."""
    key = generate_key(kid="ik")
    with TelemetryStore(tmp_path / "coord.db") as st:
        run = st.begin_run("coordinator", "coordinator")
        co = Coordinator(CoordinatorConfig(fleet=FLEET, key=key), zenoh_config=lambda: None, sink=st.sink(run))
        assert co.view is co.intake.view and co.lock is co.intake.lock and co._q is co.intake.inbox
        hist = History(tmp_path / "history.sqlite", t0=0.0, flush_s=0.05)
        obs = Observer(FLEET, [], hist, key)
        for ev in items():
            co.intake.handle(ev)
            obs._handle(ev)
        # what only the observer does: verify the commands it sees with the fleet key
        signer = CommandSigner(key, "ik", FLEET)
        body = {"epoch": 0.0, "speedup": 1.0, "alpha": 0.5, "mode": "desync", "n": 2, "slots": {"a1": 0, "a4": 1}}
        good = signer.sign(body, ttl=30.0)
        forged = CommandSigner(generate_key(kid="ik"), "ik", FLEET).sign(body, ttl=30.0)
        now = time.time()
        obs._handle(("cmd", good, now))
        obs._handle(("cmd", forged, now + 0.1))
        obs._handle(("cmd", good, now + 0.2))                                 # a replay
        hist.close()
        assert co.view.counters == obs.counters and co.p_agg() == obs.intake.p_agg() == 2.0
        assert obs.live == co.view.live and obs.valid_alphas == {0.5} and obs.last_valid == good
        with TelemetryStore(tmp_path / "history.sqlite", readonly=True) as hs:
            hrun = hs.run()["id"]
            assert hs.run()["kind"] == "fleet"
            assert hs.telemetry(hrun) == st.telemetry(run) and len(st.telemetry(run)) == 5
            assert hs.membership(hrun) == st.membership(run) and len(st.membership(run)) == 4
            cmds = hs.commands(hrun)
            assert [(c["alpha"], c["mode"], c["detail"]["slots"]) for c in cmds] == [(0.5, "desync", body["slots"])]
            rejected = [e["detail"]["reason"] for e in hs.events(hrun, ["command_rejected"])]
            assert len(rejected) == 2 and "replayed" in rejected
