"""What one hostile neighbour can do, with and without ``[consensus.defences]`` (issue: no single
participant can steer the fleet). Each attack is shown succeeding with the defences off — what
fc00487 did for every frame — and bounded with them on; the fleet-scale run is the shipped
``fleet_byzantine.toml`` (benchmarks/bench_byzantine.py)."""

from __future__ import annotations

import time
from types import SimpleNamespace

import pytest

from edge_agent.agent import Agent
from edge_agent.agent_regulation import REG_GRID
from edge_agent.byzantine import Hostile
from edge_agent.config import AgentConfig
from edge_agent.defences import Screen, next_round
from edge_agent.gossip import RatioConsensus
from tclbase.schema.configs import DefencesTable

F = 0.0031


def screened(n_cap: float | None = 300.0, **cfg) -> RatioConsensus:
    c = RatioConsensus(F)
    c.band = (0.5 * F, 2.0 * F)
    c.screen = Screen(DefencesTable(**cfg), 0.05)
    c.mass_cap = n_cap
    c.restart(next_round(0))
    return c


def test_one_frame_of_huge_mass_moves_an_unscreened_receiver_but_not_a_screened_one():
    z = 1e12
    plain = RatioConsensus(F)
    plain.band = (0.5 * F, 2.0 * F)
    assert plain.receive("evil", 0, 1, 1.99 * F * z, z) is None     # what fc00487 accepted
    plain.step(1)
    assert plain.estimate > 1.98 * F
    c = screened()
    assert c.receive("evil", c.round, 1, 1.99 * F * z, z) == "mass_bound"
    c.step(1)
    assert c.estimate == pytest.approx(F)


def test_a_round_far_ahead_is_refused_and_cannot_push_the_fleet_out_of_range():
    c = screened()
    r0 = c.round
    assert c.receive("evil", 2**62, 1, F, 1.0) == "round_future"
    assert c.round == r0
    ok = int(time.time() * 1000) + 1000          # a neighbour's clock a second ahead is fine
    assert c.receive("n", ok, 1, F, 1.0) is None and c.round == ok


def test_sequence_numbers_cannot_claim_more_steps_than_the_round_is_old():
    c = screened()
    r = next_round(c.round)
    assert c.receive("evil", r, 10**9, 10**9 * F * 0.3, 10**9 * 0.3) == "seq_future"


def test_a_stubborn_neighbour_is_not_absorbed_once_the_round_has_settled_and_is_quarantined():
    c = screened(settle_s=0.0, drift_tol=0.002)
    c.screen.settle_s = 0.0                       # judge at once (the settle time is tested by the fleet run)
    c.anchors = {-1: F}
    now = time.time()
    c.undisturbed_at = now - 1.0
    es = et = 0.0
    s = t = 0.0
    reasons = []
    for q in range(1, 8):
        s += F * 0.5
        t += 0.5                                  # an honest sender's increments, ratio F ...
        es += 1.3 * F
        et += 1.0                                 # ... plus a pump at 1.3 F (inside the band)
        reasons.append(c.receive("evil", c.round, q, s + es, t + et, now=now + q * 0.05))
        c.step(1)
    assert reasons[0] is None                     # the first frame of a sender sets its baseline
    assert set(reasons[1:]) == {"drift"}
    assert c.estimate == pytest.approx(F, rel=0.2)
    quarantined = [c.screen.violation("evil", now + i) for i in range(3)]
    assert quarantined == [False, False, True] and c.screen.quarantined("evil", now + 3)
    assert not c.screen.quarantined("evil", now + 3 + DefencesTable().quarantine_s)


def test_a_bump_of_a_settled_round_counts_against_the_budget_a_bring_up_does_not():
    sc = Screen(DefencesTable(round_budget=2, window_s=30.0), 0.05)
    now = 1000.0
    assert all(sc.adopt("n", now + i * 0.01, settled=False) for i in range(100))   # a storm of young rounds
    assert [sc.adopt("evil", now + i, settled=True) for i in range(3)] == [True, True, False]


def agent(defences: bool) -> Agent:
    cfg = AgentConfig(id="a1", neighbours=["a2"], totals=True, defences={"enabled": defences})
    a = Agent(cfg, SimpleNamespace(session_mode="shared", epoch=time.time()), None)
    a.n_signed = 300
    a._indicator_exact = True      # every agent has its own slot: 1 / indicator is N
    a.reg = {"r": 1.0, "cap": 30.0, "base": 300 * 1.66 * 0.452, "seq": 1, "expires": time.time() + 60}
    return a


@pytest.mark.parametrize("defences", [False, True])
def test_poisoned_totals_make_one_agent_try_to_deliver_the_whole_request_unless_checked(defences):
    """One frame whose slot-0 indicator sum is 1 makes the estimate of N one: each agent's share
    of r·cap becomes all of it. With the defences the allocation runs on the signed n (the
    poisoned indicator is counted, not believed), and the share is capped."""
    a = agent(defences)
    up = down = 0.1
    vals = a._fleet_totals(up, down)
    a.cons.yw = [1.0 * a.cons.z] + [v * a.cons.z for v in vals[1:]]   # the poisoned estimate: N = 1
    dd = a._regulation_offset(up, down)
    fair = 30.0 / (300 * 1.66)                   # the request spread evenly over the fleet
    if not defences:
        assert dd == pytest.approx(min(max(REG_GRID), up))   # every agent takes all it can: ~N-fold
        assert dd > 1.5 * fair
    else:
        assert a.counters["reg_n_mismatch"] == 1 and a.counters.get("reg_fallback", 0) == 0
        assert 0 < dd <= DefencesTable().share_cap * fair + 1e-12


def test_a_poisoned_baseline_falls_back_to_the_proportional_share():
    """Gossiped Σ P d far from the signed base (a pump on the totals): the agent takes the
    share d·r·cap/base that needs no gossip."""
    a = agent(True)
    up = down = 0.1
    vals = a._fleet_totals(up, down)
    est = [1 / 300, vals[1], 3.0 * vals[2]] + list(vals[3:])    # Σ P d three times the signed base
    a.cons.yw = [v * a.cons.z for v in est]
    dd = a._regulation_offset(up, down)
    assert a.counters["reg_fallback"] == 1
    assert dd == pytest.approx(a.cfg.d * 30.0 / a.reg["base"])


def test_a_diluted_denominator_is_scaled_back_to_the_signed_base():
    """Mass pumped into the shared denominator (a stubborn neighbour, the shares of agents that just
    died) shrinks every gossiped mean alike. The allocation keeps the totals' shape and takes the
    scale from the signed base: the same offset as undiluted, no fallback."""
    clean, diluted = agent(True), agent(True)
    up = down = 0.1
    for a, k in ((clean, 1.0), (diluted, 0.7)):       # 30 % too much denominator mass
        a._fleet_totals(up, down)
        est = [1 / 300, 1.66, 1.66 * 0.452] + [1.66 * min(g, 0.05) for g in REG_GRID] * 2
        a.cons.yw = [k * v * a.cons.z for v in est]
    dd_clean, dd_diluted = clean._regulation_offset(up, down), diluted._regulation_offset(up, down)
    assert dd_diluted == pytest.approx(dd_clean) and dd_clean > 0
    assert diluted.counters.get("reg_fallback", 0) == 0 and diluted.counters["reg_base_diluted"] == 1
    assert clean.counters.get("reg_base_diluted", 0) == 0


@pytest.mark.parametrize("bad", ["duty", "flex", "nan"])
def test_totals_whose_shape_the_signed_frame_rules_out_fall_back(bad):
    """A pump on one entry of the totals changes their shape: a mean duty far from the signed
    base / rated, more flexibility than the fleet physically has, or a non-finite sum."""
    a = agent(True)
    a.reg["rated"] = 300 * 1.66
    up = down = 0.1
    a._fleet_totals(up, down)
    est = [1 / 300, 1.66, 1.66 * 0.452] + [1.66 * min(g, 0.05) for g in REG_GRID] * 2
    if bad == "duty":
        est[2] *= 1.3                        # Σ P d 30 % high against the same Σ P
    elif bad == "flex":
        est[3 + len(REG_GRID) - 1] = 0.5 * 1.66   # half of every TCL's power added at λ = 0.1
    else:
        est[5] = float("nan")
    a.cons.yw = [v * a.cons.z for v in est]
    dd = a._regulation_offset(up, down)
    assert a.counters["reg_fallback"] == 1
    assert dd == pytest.approx(a.cfg.d * 30.0 / a.reg["base"])


def test_the_law_never_runs_farther_than_anchor_tol_from_the_signed_reference():
    a = agent(True)
    a.fref = F
    a.cons.y, a.cons.z = 1.9 * F, 1.0            # a consensus dragged to 1.9 F
    f = a.law_frequency()
    assert f == pytest.approx(F * (1 + DefencesTable().anchor_tol))
    assert a.counters["f_anchored"] == 1


@pytest.mark.parametrize("attack", ["inflate", "totals", "rounds", "silent"])
def test_every_attack_forges_what_it_says(attack):
    h = Hostile(attack)
    out = [h.forge(F, 5, q, F * q * 0.5, q * 0.5, [0.0, 1.0, 0.5]) for q in range(1, 4)]
    if attack == "silent":
        assert out == [None] * 3
    elif attack == "inflate":
        assert out[2][3] == pytest.approx(1.5 + 3.0) and out[2][2] / out[2][3] > F
    elif attack == "totals":
        assert out[2][4][0] == 3.0
    else:
        assert out[0][0] > time.time() * 1000 + 5 * 60_000 and out[1][0] >= 6


def test_a_drained_agent_reports_no_offer_rather_than_an_out_of_range_one():
    """An agent whose shares go out and little comes back drains its denominator; its totals do
    not drain alike, and the offer (a ratio of them) grew past 6.4e12 kW to beyond the telemetry
    schema's 1e15: 17 s of one agent's telemetry were dropped in a fleet_byzantine run. The offer is then
    unknown ([-1, -1], counted) and the frame stays valid; the drained sums themselves are kept
    (under a partition they are recovered when the frames come through again)."""
    from edge_agent import wire

    a = agent(True)
    a.worker = SimpleNamespace(call_at=lambda *x, **k: None, overload=0)
    vals = a._fleet_totals(0.1, 0.1)
    z = 4.8e-17
    a.cons.z, a.cons.y = z, a.cons.y * z
    a.cons.yw = [v * z for v in vals]
    # as seen: the denominator drained while totals mass kept coming (the down offer's sum 1e10
    # times the denominator) and the indicator estimate stayed small but defined (1e-6)
    a.cons.yw[0] = 1e-6 * z
    a.cons.yw[-1] = 1e10 * z
    assert a.offer() == [-1.0, -1.0] and a.counters["offer_unknown"] == 1
    tm = a.telemetry()
    assert wire.decode_telemetry(wire.encode_telemetry(tm))["offer"] == [-1.0, -1.0]
