"""The checkers are as strict as their docs (issue 12), judged on small hand-written histories.

``command_safety``: an (α, mode) pair no valid command carried fails it, even with a valid α;
an agent that did not reject a replayed (or a forged) command fails it; so does a run that sent
no replay to judge. ``accounting``: the frames sent (tx × listeners) must match what the
receivers counted in every undisturbed window, whatever the per-agent identity says.
Each violation passes the checkers of the previous version."""

from __future__ import annotations

import tomllib

import pytest

from tclfleet.fleet.framecheck import check_accounting, check_command_safety
from tclfleet.fleet.history import History, load_history
from tclfleet.fleet.scenario import parse_fleet_scenario

pytestmark = pytest.mark.offline

T0 = 1_000_000.0
HZ = 2.0
SC = parse_fleet_scenario(tomllib.loads("""
name = "hist"
duration_s = 30
[fleet]
n = 3
[telemetry]
rate_hz = 2
[checkers]
enabled = ["command_safety", "accounting"]
"""))
AGENTS = ["a0", "a1", "a2"]
RING = {"a0": ["a1", "a2"], "a1": ["a0", "a2"], "a2": ["a0", "a1"]}


def tm(agent: str, alpha: float, mode: str, cnt: dict) -> dict:
    """A telemetry frame as the wire carries it (the history stores only what the wire's validator accepts)."""
    return {"k": "tm", "v": 1, "src": agent, "ts": T0, "t": 0.0, "s": 0, "T": 27.0, "f": 0.003, "fnat": 0.003,
            "P": 0.0, "mode": mode, "alpha": alpha, "slot": 0, "guard": 0, "ovr": 0,
            "cons": {"y": 0.003, "z": 1.0, "r": 0, "D": 2, "est": 0.003}, "cnt": cnt, "E": 0.0, "duty": 0.45,
            "dnat": 0.45, "Prated": 1.66, "lock": 0, "offer": [0.0, 0.0]}


def write(tmp_path, state, counters, events=(), name="h.sqlite"):
    """A history of 3 agents reporting at 2 Hz for 30 s: ``state(agent, t) -> (α, mode)``,
    ``counters(agent, t) -> dict``; ``events``: (t, kind, agent, detail)."""
    h = History(tmp_path / name, t0=T0)
    h.meta("t0", T0)
    h.meta("agents", {a: {"neighbours": RING[a], "initial_mode": "free", "P": 1.66, "d": 0.45} for a in AGENTS})
    for t, kind, agent, detail in events:
        if kind == "command":    # a valid command the observer verified
            h.command(ts=T0 + t, **detail)
        else:
            h.event(kind, agent, ts=T0 + t, **detail)
    for k in range(int(30 * HZ) + 1):
        t = k / HZ
        for a in AGENTS:
            al, mode = state(a, t)
            h.telemetry(tm(a, al, mode, counters(a, t)), T0 + t + 0.01 * AGENTS.index(a))
    h.close()
    return load_history(tmp_path / name, SC)


CMD = (1.0, "command", None, {"seq": 1, "alpha": 0.5, "mode": "desync", "n": 3, "expires": T0 + 99, "slots": {}})
FORGE = (10.0, "forged", None, {"sent": 2, "forged": 1, "replayed": 1, "alpha": 1.234567, "mode": "sync"})


def obeys(a, t):
    return (0.0, "free") if t < 1.5 else (0.5, "desync")


def rejects(skip_replay=()):
    def cnt(a, t):
        c = {"cmd_rx": 1 if t >= 1.5 else 0, "cmd_applied": 1 if t >= 1.5 else 0}
        if t >= 10.5:
            c["cmd_rx"] += 2
            c["cmd_rejected_bad_signature"] = 1
            if a not in skip_replay:
                c["cmd_rejected_replayed"] = 1
        return c
    return cnt


def test_command_safety_passes_a_clean_history(tmp_path):
    v = check_command_safety(write(tmp_path, obeys, rejects(), [CMD, FORGE]), SC, [0.5])
    assert v.passed, v.summary
    assert v.details["judged"] == 3 and v.details["forged"] == 1 and v.details["replayed"] == 1


def test_command_safety_fails_on_a_mode_no_command_carried(tmp_path):
    def state(a, t):   # the valid α, but in "sync": no command ever said sync
        return (0.5, "sync") if (a == "a1" and t > 20) else obeys(a, t)
    v = check_command_safety(write(tmp_path, state, rejects(), [CMD, FORGE]), SC, [0.5])
    assert not v.passed
    assert v.details["violations"] == [{"agent": "a1", "t": pytest.approx(20.5, abs=0.02), "alpha": 0.5, "mode": "sync"}]


def test_command_safety_fails_when_one_agent_did_not_reject_the_replay(tmp_path):
    v = check_command_safety(write(tmp_path, obeys, rejects(skip_replay={"a2"}), [CMD, FORGE]), SC, [0.5])
    assert not v.passed and [m["agent"] for m in v.details["missed"]] == ["a2"]


def test_command_safety_fails_when_no_replay_was_sent(tmp_path):
    forged_only = (10.0, "forged", None, {"sent": 1, "forged": 1, "replayed": 0, "alpha": 1.234567})
    v = check_command_safety(write(tmp_path, obeys, rejects(), [CMD, forged_only]), SC, [0.5])
    assert not v.passed and "no forged and replayed" in v.summary


def gossip(rx_rate: float, tx_rate: float = 10.0):
    """Counters of agents that each send tx_rate frames/s to 2 listeners and count rx_rate·2 received/s,
    all accepted (so every per-agent identity holds whatever the rates)."""
    def cnt(a, t):
        rx = int(round(2 * rx_rate * t))
        return {"tx_gossip": int(round(tx_rate * t)), "rx_gossip": rx, "gossip_accepted": rx}
    return cnt


def test_accounting_reconciles_sent_with_received(tmp_path):
    v = check_accounting(write(tmp_path, obeys, gossip(10.0)), SC)
    assert v.passed, v.summary
    w = v.details["windows"]
    assert len(w) == 1 and w[0]["sent"] == w[0]["received"] > 0


def test_accounting_fails_when_receivers_got_less_than_was_sent(tmp_path):
    # half the frames vanish between sender and receiver without any counter saying so
    v = check_accounting(write(tmp_path, obeys, gossip(5.0)), SC)
    assert not v.passed and not v.details["bad"], v.summary   # each agent's own identity still holds
    assert v.details["windows"][0]["missing"] > 0


def test_accounting_fails_when_receivers_counted_more_than_was_sent(tmp_path):
    v = check_accounting(write(tmp_path, obeys, gossip(10.0, tx_rate=8.0)), SC)
    assert not v.passed and v.details["windows"][0]["missing"] < 0


def test_accounting_skips_windows_broken_by_a_kill(tmp_path):
    # a killed worker's in-flight frames are lost: that window is not reconciled, the rest is
    def cnt(a, t):
        c = gossip(10.0)(a, t)
        if 14.0 <= t < 16.0:           # frames lost around the kill and restart of a process
            c["rx_gossip"] = c["gossip_accepted"] = int(round(20 * 14.0))
        elif t >= 16.0:
            c["rx_gossip"] = c["gossip_accepted"] = c["rx_gossip"] - 40
        return c
    ev = [(14.0, "process_kill", None, {"process": "w9", "agents": []}),
          (15.0, "process_start", None, {"process": "w9", "agents": []})]
    v = check_accounting(write(tmp_path, obeys, cnt, ev), SC)
    assert v.passed, v.summary
    assert [(round(w["from"]), round(w["to"])) for w in v.details["windows"]] == [(6, 14), (21, 29)]
