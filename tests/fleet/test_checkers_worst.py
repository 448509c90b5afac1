"""The consensus and comfort checkers judge what their docs promise (issue 26), on small
hand-written histories (the store the harness writes, through :class:`History`).

``consensus``: the truth is the mean natural frequency of the **live set from membership**, and
each live member is judged by its latest report within a staleness bound (``liveness_gap_s``) —
not the mean of whoever reported within the last second. A converged fleet whose slow reporters
lag is converged; a fleet that agrees while a live member has gone silent is not judged converged.
``comfort``: the limit holds for the worst agent as well as the mean: one TCL far out of its band
fails the run, however many others sit inside theirs."""

from __future__ import annotations

import tomllib

import numpy as np
import pytest

from tclfleet.fleet.consensuscheck import check_consensus
from tclfleet.fleet.history import History, load_history
from tclfleet.fleet.powercheck import check_comfort
from tclfleet.fleet.scenario import parse_fleet_scenario

pytestmark = pytest.mark.offline

T0 = 1_000_000.0
N = 10
AGENTS = [f"a{i}" for i in range(N)]
FNAT = {a: 0.0029 + 0.0004 * i / (N - 1) for i, a in enumerate(AGENTS)}
MEAN = float(np.mean(list(FNAT.values())))


def scenario(duration: float = 30.0, enabled: str = '["consensus"]', extra: str = ""):
    return parse_fleet_scenario(tomllib.loads(f"""
name = "hist"
duration_s = {duration}
[fleet]
n = {N}
[telemetry]
rate_hz = 4
[checkers]
enabled = {enabled}
{extra}
"""))


def frame(agent: str, f: float, T: float = 27.0, t_fleet: float = 0.0) -> dict:
    return {"k": "tm", "v": 1, "src": agent, "ts": T0, "t": t_fleet, "s": 0, "T": T, "f": f, "fnat": FNAT[agent],
            "P": 0.0, "mode": "desync", "alpha": 0.0, "slot": 0, "guard": 0, "ovr": 0,
            "cons": {"y": f, "z": 1.0, "r": 0, "D": 2, "est": f}, "cnt": {}, "E": 0.0, "duty": 0.45,
            "dnat": 0.45, "Prated": 1.66, "lock": 0, "offer": [0.0, 0.0]}


def write(tmp_path, reports, sc, joins=True, name="h.sqlite"):
    """``reports(agent) -> [(t_run, f, T), ...]``; every agent joins at -1 s (``joins``)."""
    h = History(tmp_path / name, t0=T0)
    h.meta("t0", T0)
    h.meta("agents", {a: {"neighbours": [b for b in AGENTS if b != a], "initial_mode": "free", "P": 1.66,
                          "d": 0.45, "Ts": 27.0, "delta": 3.0} for a in AGENTS})
    if joins:
        for a in AGENTS:
            h.membership(a, "join", ts=T0 - 1.0)
    rows = sorted((t, a, f, T) for a in AGENTS for t, f, T in reports(a))
    for t, a, f, T in rows:
        h.telemetry(frame(a, f, T, t_fleet=20.0 * t), T0 + t)
    h.close()
    return load_history(tmp_path / name, sc)


def every(period: float, until: float = 30.0, offset: float = 0.0) -> np.ndarray:
    return np.arange(offset, until, period)


# ------------------------------------------------------------------ consensus

def test_a_converged_fleet_whose_slow_reporters_lag_is_converged(tmp_path):
    """Every agent's f is the mean of all ten natural frequencies from the start; the two agents
    with the highest f_nat report every 2 s (well inside liveness_gap_s), and at the end of the run
    their last frames are 1.25 and 1.45 s old: the truth must not become the mean of the eight fast
    reporters (nor the time go unjudged) whenever the slow ones' last frame is > 1 s old."""
    sc = scenario()
    slow = {"a8": 0.5, "a9": 0.3}

    def reports(a):
        if a in slow:
            return [(t, MEAN, 27.0) for t in every(2.0, offset=slow[a])]
        return [(t, MEAN, 27.0) for t in every(0.25, offset=0.01 * AGENTS.index(a))]
    v = check_consensus(write(tmp_path, reports, sc), sc)
    assert v.passed, v.summary
    assert v.details["final_error"] < 1e-12
    st = v.details["staleness"]
    assert st["bound_s"] == sc.checkers.liveness_gap_s and 1.0 < st["oldest_report_s"] <= 2.0 + 1e-9
    assert st["final_live"] == N and st["final_stale"] == 0


def test_a_live_member_gone_silent_is_not_left_out_of_the_truth(tmp_path):
    """a9 stays a member (its token never left) but stops reporting at 10 s; the other nine agree on
    the mean of their own nine f_nat. Judged on the reporters only this looks converged; judged on
    the live set it is not (a9 is stale beyond the bound, and the nine are off the live mean)."""
    sc = scenario()
    mean9 = float(np.mean([FNAT[a] for a in AGENTS[:-1]]))

    def reports(a):
        if a == "a9":
            return [(t, MEAN, 27.0) for t in every(0.25, until=10.0, offset=0.2)]
        return [(t, MEAN if t < 10.0 else mean9, 27.0) for t in every(0.25, offset=0.01 * AGENTS.index(a))]
    v = check_consensus(write(tmp_path, reports, sc), sc)
    assert not v.passed, v.summary
    assert v.details["final_error"] == float("inf")
    assert v.details["staleness"]["final_stale"] == 1
    assert v.details["staleness"]["grid_times_with_stale_member"] > 0


def test_a_leave_takes_the_agent_out_of_the_live_set(tmp_path):
    """The same silence with a ``leave`` recorded: the nine agreeing on their own mean pass."""
    sc = scenario()
    mean9 = float(np.mean([FNAT[a] for a in AGENTS[:-1]]))

    def reports(a):
        if a == "a9":
            return [(t, MEAN, 27.0) for t in every(0.25, until=10.0, offset=0.2)]
        return [(t, MEAN if t < 10.5 else mean9, 27.0) for t in every(0.25, offset=0.01 * AGENTS.index(a))]
    h = History(tmp_path / "l.sqlite", t0=T0)
    h.meta("t0", T0)
    h.meta("agents", {a: {"neighbours": [b for b in AGENTS if b != a]} for a in AGENTS})
    for a in AGENTS:
        h.membership(a, "join", ts=T0 - 1.0)
    h.membership("a9", "leave", ts=T0 + 10.0)
    rows = sorted((t, a, f, T) for a in AGENTS for t, f, T in reports(a))
    for t, a, f, T in rows:
        h.telemetry(frame(a, f, T), T0 + t)
    h.close()
    v = check_consensus(load_history(tmp_path / "l.sqlite", sc), sc)
    assert v.passed, v.summary
    assert v.details["staleness"]["final_live"] == N - 1


# ------------------------------------------------------------------ comfort

def comfort_reports(hot: str | None, excess: float):
    """Every agent inside its band (27 ± 1.5 °C); ``hot`` sits ``excess`` °C above it all run."""
    def reports(a):
        T = 28.5 + excess if a == hot else 27.0
        return [(t, MEAN, T) for t in every(0.25, until=60.0, offset=0.01 * AGENTS.index(a))]
    return reports


def test_comfort_passes_a_fleet_inside_its_band(tmp_path):
    sc = scenario(60.0, '["comfort"]')
    v = check_comfort(write(tmp_path, comfort_reports(None, 0.0), sc), sc)
    assert v.passed, v.summary
    assert v.details["worst_dm_per_h"] == 0.0


def test_comfort_fails_when_one_tcl_is_5_C_out_of_band_all_run(tmp_path):
    """One TCL of ten 5 °C above its band: 300 °C·min per agent-hour for it, 30 for the fleet mean
    (inside the limit of 31, so the mean alone passes) — the worst agent is beyond the limit ten times over."""
    sc = scenario(60.0, '["comfort"]', "comfort_dm_per_h_max = 31")
    v = check_comfort(write(tmp_path, comfort_reports("a3", 5.0), sc), sc)
    assert v.details["mean_dm_per_h"] < 31.0
    assert not v.passed, v.summary
    assert v.details["worst_agent"] == "a3" and abs(v.details["worst_dm_per_h"] - 300.0) < 1.0


# ------------------------------------------------------------------ the observer hears every command once

class _Sink:
    def __init__(self):
        self.records = []

    def record(self, kind, rec):
        self.records.append((kind, rec))
        return True

    def sink(self):
        return lambda kind, rec: self.record(kind, rec)


def test_observer_takes_each_command_once_from_any_hosts_session_and_a_replay_again():
    """With emulated hosts the observer hears commands on every host's session (kinds ``cmd``,
    ``cmd@1``…). A command that reached only host 1's session is recorded; its copy through
    host 0's session is not recorded twice; the same bytes sent again (a replay) are judged again
    (rejected as replayed), once."""
    import time

    from edge_agent.envelope import CommandSigner
    from edge_agent.fleetkeys import generate_key
    from tclfleet.fleet.observer import Observer

    key = generate_key()
    obs = Observer("f", [], _Sink(), key, host_endpoints=[["a"], ["b"]], host_of={})
    now = time.time()
    cmd = CommandSigner(key, key.kid, "f").sign({"epoch": now, "speedup": 1.0, "alpha": 0.5, "mode": "desync", "n": 3, "slots": {}}, ttl=60.0, now=now)
    obs._handle(("cmd@1", cmd, now))          # only host 1's router delivered it
    obs._handle(("cmd", cmd, now + 0.01))     # host 0's copy of the same frame
    obs._handle(("cmd@1", cmd, now + 5.0))    # sent again: a replay
    obs._handle(("cmd", cmd, now + 5.01))     # its copy
    recs = obs.history.records
    assert [k for k, _ in recs] == ["command", "event"], recs
    assert recs[0][1]["alpha"] == 0.5 and 0.5 in obs.valid_alphas
    assert recs[1][1]["kind"] == "command_rejected" and recs[1][1]["detail"]["reason"] == "replayed"
