"""The lock-out's clip in the agents' regulation: a TCL whose own duty lies above d_max draws less
than its baseline even at Δd = 0 (``flexibility`` gives it ``up < 0``). The gossiped fill function
counts that shift, so the agents' offsets — each computed alone from the same fleet totals — add
up to the request relative to the **baseline** Σ P d, at r = 0 too, with the defences on (no
fallback, no share cap biting). What the 2,000-agent Miami afternoon lacked: at r = 0 it drew 3 %
of base under its baseline, and a shed of 0.2 of the capacity delivered 0.5."""

from __future__ import annotations

import time
from types import SimpleNamespace

import numpy as np
import pytest

from edge_agent.agent import Agent
from edge_agent.agent_regulation import REG_GRID
from edge_agent.config import AgentConfig
from edge_agent.law import flexibility

N, P, D = 300, 1.66, 0.605
D_MIN, D_MAX = 0.3, 0.66      # the lock-out's duty limits at the consensus frequency


def _fleet(seed: int = 4) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Own duties around a d_max of 0.66 (about a quarter of the fleet above it) and the signed
    intervals; the others can make the clip's shift up inside the defences' share cap."""
    rng = np.random.default_rng(seed)
    d = rng.uniform(0.5, 0.70, N)
    d *= D / d.mean()
    up_c, down_c = rng.uniform(0.06, 0.14, N), rng.uniform(0.02, 0.12, N)
    z = np.zeros(N)
    up, down = flexibility(d, z, z - down_c * P, z + up_c * P, np.full(N, P), np.ones(N), np.ones(N), 0.0, 0.0,
                           np.inf, np.full(N, D_MIN), np.full(N, D_MAX))
    return d, up, down


def _agent(r: float, cap: float, base: float) -> Agent:
    cfg = AgentConfig(id="a1", neighbours=["a2"], totals=True, defences={"enabled": True})
    a = Agent(cfg, SimpleNamespace(session_mode="shared", epoch=time.time()), None)
    a.n_signed = N
    a._indicator_exact = True
    a.reg = {"r": r, "cap": cap, "base": base, "rated": N * P, "seq": 1, "expires": time.time() + 60}
    return a


@pytest.mark.parametrize("r", [0.0, -0.2, -1.0, 0.3])
def test_agents_alone_meet_the_request_relative_to_the_baseline_with_clipped_tcls(r):
    d, up, down = _fleet()
    base = float(P * d.sum())
    cap = 0.1 * base
    assert (up < 0).sum() > N // 8                         # an eighth of the fleet or more is clipped
    shift = float(P * np.clip(0.0, -down, up).sum())
    assert shift < -0.05 * cap                             # unregulated, the fleet sits 5 % of the capacity low
    # the fleet's exact totals (what converged gossip gives every agent): per-agent means
    terms = []
    for di, u, w in zip(d, up, down):
        a = _agent(r, cap, base)
        a.d_totals = float(di)
        terms.append(a._fleet_totals(float(u), float(w)))
    est = list(np.mean(np.array(terms), axis=0))
    est[0] = 1.0 / N                                       # the slot-0 indicator's mean (one agent holds slot 0)
    dd = []
    for di, u, w in zip(d, up, down):
        a = _agent(r, cap, base)
        a.d_totals = float(di)
        a._fleet_totals(float(u), float(w))               # its own terms joined (the next inject adds nothing)
        a.cons.yw = [v * a.cons.z for v in est]
        dd.append(a._regulation_offset(float(u), float(w)))
        assert a.counters.get("reg_fallback", 0) == 0 and a.counters.get("reg_share_capped", 0) == 0
    dd = np.array(dd)
    assert np.all(dd <= up + 1e-15) and np.all(dd >= -down - 1e-15)
    # what the TCLs draw relative to the baseline Σ P d: set_duty clips d + Δd to the lock-out limits
    delivered = float(P * (np.clip(d + dd, D_MIN, D_MAX) - d).sum())
    # the grid interpolation lands within a small part of the capacity (one grid step of λ)
    assert abs(delivered - r * cap) < 0.03 * cap, (delivered, r * cap, shift)


def test_the_offer_is_relative_to_the_baseline_and_counts_the_clip():
    d, up, down = _fleet()
    base = float(P * d.sum())
    a = _agent(0.0, 0.1 * base, base)
    terms = []
    for di, u, w in zip(d, up, down):
        a.d_totals = float(di)
        terms.append(a._fleet_totals(float(u), float(w)))
    est = list(np.mean(np.array(terms), axis=0))
    est[0] = 1.0 / N
    a.cons.yw = [v * a.cons.z for v in est]
    off_up, off_down = a.offer()
    g = max(REG_GRID)
    assert off_up == pytest.approx(max(0.0, float(P * np.clip(g, -down, up).sum())), rel=1e-9)
    assert off_down == pytest.approx(float(-P * np.clip(-g, -down, up).sum()), rel=1e-9)
    assert off_down > float(P * np.minimum(g, np.maximum(down, 0)).sum())   # the clip's shed adds to it
