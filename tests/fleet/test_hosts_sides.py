"""Each side of the shipped host cut can agree on its own mean within the cut (issue 26).

The consensus checker demands that, during ``net_partition``, every side's agents come within ε
of their own side's live mean before the cut heals. Ratio consensus on a side converges at the
rate its own graph allows: the error falls by ``|λ₂|`` of the side's column-stochastic gossip
matrix per round. With one chord per agent, side {0, 1} of the 400-agent ring is nearly a path
(|λ₂| = 0.984, 63 rounds per e-fold: ~70 s from the natural spread to ε at 10 rounds/s, against
a 40-s cut — the run of fc00487 ended the cut at 2.6e-6 on that side, 1e-11 on the other). The
shipped graph must let every side converge, on paper, well inside the cut: here within 60 % of
it, the rest being margin for a loaded machine's late gossip rounds."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from tclbase import topology
from tclfleet.fleet.scenario import parse_fleet_scenario

pytestmark = pytest.mark.offline

ROOT = Path(__file__).resolve().parents[2]


def side_rounds_per_efold(edges: list[tuple[int, int]], members: list[int]) -> float:
    ix = {a: i for i, a in enumerate(members)}
    m = len(members)
    A = np.zeros((m, m))
    for a, b in edges:
        if a in ix and b in ix:
            A[ix[a], ix[b]] = A[ix[b], ix[a]] = 1.0
    deg = A.sum(axis=1)
    if np.any(deg == 0):
        return math.inf
    P = (A + np.eye(m)) / (deg + 1.0)[None, :]      # keep 1/(D+1), send 1/(D+1) to each neighbour
    lam2 = np.sort(np.abs(np.linalg.eigvals(P)))[::-1][1]
    return -1.0 / math.log(lam2)


def test_every_side_of_the_shipped_cut_converges_well_inside_the_cut():
    raw = tomllib.loads((ROOT / "tclfleet/scenarios/fleet_hosts.toml").read_text())
    sc = parse_fleet_scenario(raw)
    edges = topology.make(sc.topology, sc.n, seed=sc.seed, k=int(sc.topo_opts["k"]),
                          chords=int(sc.topo_opts["chords"]), p=sc.topo_opts["p"])
    cuts = [f for f in raw["nemesis"] if f["fault"] == "net_partition"]
    assert cuts
    fnat = raw["tcl"]["f"]
    spread = (fnat[1] - fnat[0]) / (0.5 * (fnat[0] + fnat[1]))      # a side restarts from its own f_nat
    eps = sc.checkers.consensus_eps
    for cut in cuts:
        for side in cut["groups"]:
            members = [i for i in range(sc.n) if sc.host_of(i) in side]
            rounds = side_rounds_per_efold(edges, members) * math.log(spread / eps)
            seconds = rounds * sc.gossip_period_s
            assert seconds <= 0.6 * cut["duration_s"], (side, round(rounds), round(seconds, 1))
