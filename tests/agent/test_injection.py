"""The law and the consensus of an Agent are given to it, not patched in afterwards: by default
both follow the config; a host may pass its own (the bridge: a law on a board) — offline, no Zenoh."""

from __future__ import annotations

import numpy as np
import pytest

from edge_agent.agent import Agent, make_consensus, make_law_runner
from edge_agent.config import AgentConfig
from edge_agent.gossip import LaplaceConsensus, RatioConsensus
from edge_agent.lawpath import LawRunner
from edge_agent.resilient import ResilientConsensus
from edge_agent.worker import Worker


class RecordingLaw:
    """A law whose ticks are recorded, counting into the agent's counters as the board's does."""

    cfg_key = ("test", "recording")

    def __init__(self, count, m: int) -> None:
        self.count, self.m = count, m
        self.calls: list[tuple] = []
        self.T, self.theta, self.s, self.guard, self.overrides = 21.0, 0.0, 0, 0, 0
        self.duty, self.lockouts, self.energy = 0.5, 0, 0.0

    def tick(self, mode, t, f, alpha, slot, dd=None):
        self.calls.append((mode, t, f, alpha, slot))
        self.count("recorded_ticks")
        self.overrides += 1
        return np.zeros(self.m, dtype=np.int8)


def agent(cfg: AgentConfig, **kw) -> Agent:
    return Agent(cfg, Worker(lambda: None), session=None, **kw)   # never started: no network


@pytest.mark.parametrize("algorithm, cls", [("ratio", RatioConsensus), ("laplace", LaplaceConsensus),
                                            ("wmsr", ResilientConsensus)])
def test_defaults_follow_the_config(algorithm, cls):
    cfg = AgentConfig(id="a", algorithm=algorithm)
    a = agent(cfg)
    assert type(a.cons) is cls and type(make_consensus(cfg)) is cls
    assert isinstance(a.law, LawRunner) and a.law.cfg_key == make_law_runner(cfg).cfg_key
    assert a.law.T == cfg.T0 and a.estimate == cfg.f
    if algorithm == "ratio":
        assert a.cons.band == a.f_band


def test_injected_law_is_ticked_and_counts_into_the_agent():
    cfg = AgentConfig(id="a", f=0.003)
    laws: list[RecordingLaw] = []

    def make_law(count):
        laws.append(RecordingLaw(count, cfg.law.samples_per_tick))
        return laws[-1]
    a = agent(cfg, make_law=make_law)
    assert len(laws) == 1 and a.law is laws[0]
    a.mode, a.alpha, a.slot = "desync", 0.25, 3
    a.control_step(40.0)
    a.control_step(50.0)
    assert laws[0].calls == [("desync", 40.0, 0.003, 0.25, 3), ("desync", 50.0, 0.003, 0.25, 3)]
    assert a.counters["recorded_ticks"] == 2 and a.counters["ticks"] == 2
    assert a.counters["guard_overrides"] == 2 and a.last_t == 50.0
    assert a.tick_group(60.0)[3] == RecordingLaw.cfg_key
    assert a.telemetry()["T"] == 21.0


def test_injected_consensus_is_used_as_given():
    cfg = AgentConfig(id="a", algorithm="laplace", f=0.003)
    cons = ResilientConsensus(cfg.f, F=1)
    a = agent(cfg, consensus=cons)
    assert a.cons is cons and a.cons.F == 1
    assert a.gossip_mode == 1          # Laplace-mode frames, as cfg.algorithm says
    a.live.update({"b", "c", "d", "e"})
    a._subs.update({"b": [], "c": [], "d": [], "e": []})
    for n, y in (("b", 0.0031), ("c", 0.0032), ("d", 0.0029), ("e", 0.1)):
        a._deliver(n, cons.round, 1, y, 1.0, 0.0)
    assert a.counters["drop_implausible"] == 1     # 0.1 Hz is outside the plausible band
    assert a.counters["gossip_accepted"] == 3
    seq, y, _ = cons.step(len(a.live))             # W-MSR, F = 1: 0.0032 and 0.0029 trimmed
    assert seq == 1 and cons.trimmed == 2 and y == pytest.approx(0.00305) and a.estimate == y
